"""One scoring path: Stage II's held-out eval.json and the evaluation job's metrics.json score
one trained actor on the same windows, K, steps, guidance and seeds through the same code
(empire.inference.Acting, empire.eval.predictions), so they give the same numbers."""

import json

import pytest

# Every held-out window (part1, cached by the plan cache fixture) scored by both: Stage II's own
# held-out scores at the end of the session's Stage II job (conftest.stage2_run: the frozen planner
# re-encodes the cached plan, stage2.condition=reencode, in float32 as the evaluation's planner
# computes H_plan while decoding), and the evaluation job's of the actor that job exported
# (conftest.stage2_evaluation, eval.splits=[part1]).
BLOCKS = ("deployable", "sample_mean", "constant_pose")
METRICS = ("mpjpe_mm", "wrist_mpjpe_mm", "finger_relative_mpjpe_mm", "fde_mm")


def test_stage2_heldout_scores_are_the_evaluations(annotated_dataset, stage2_run, stage2_evaluation):
    from empire.data.schema import load_windows

    stage2_out, eval_out = stage2_run["out"], stage2_evaluation["out"]
    held_out = json.loads((stage2_out / "eval.json").read_text())["motion"]
    metrics = json.loads((eval_out / "metrics.json").read_text())
    plan = held_out["plan"]
    print(f"\nStage II eval.json vs metrics.json, MPJPE mm: best-of-K {plan['mpjpe_mm']!r} vs {metrics['mpjpe_mm']!r}, "
          f"deployable {plan['deployable']['mpjpe_mm']!r} vs {metrics['deployable']['mpjpe_mm']!r}, "
          f"sample mean {plan['sample_mean']['mpjpe_mm']!r} vs {metrics['sample_mean']['mpjpe_mm']!r}, "
          f"constant pose {plan['constant_pose']['mpjpe_mm']!r} vs {metrics['constant_pose']['mpjpe_mm']!r}")

    # The same windows, protocol and seeds.
    windows = list(load_windows(annotated_dataset, split="part1", columns=["window_id", "task"]))
    assert plan["num_windows"] == metrics["num_windows"] == len(windows) and not metrics["quarantined"]
    assert plan["windows_without_valid_frames"] == metrics["windows_without_valid_frames"]
    assert [held_out[k] for k in ("k", "euler_steps", "cfg_scale", "seed")] == \
        [metrics[k] for k in ("k", "euler_steps", "cfg_scale", "seed")]
    # The constant pose depends on the windows and the frames scored only (the means' order aside).
    for metric in METRICS:
        assert plan["constant_pose"][metric] == pytest.approx(metrics["constant_pose"][metric], rel=1e-12), metric
    # The actor's samples: equal up to the float32 numerics of H_plan re-encoded vs kept while decoding
    # (measured: ~1e-10 relative).
    for metric in METRICS:
        assert plan[metric] == pytest.approx(metrics[metric], rel=1e-6), metric
        for block in BLOCKS:
            assert plan[block][metric] == pytest.approx(metrics[block][metric], rel=1e-6), (block, metric)
        for choice in ("oracle", "deployable"):
            assert plan["against_arkit"][choice][metric] == \
                pytest.approx(metrics["against_arkit"][choice][metric], rel=1e-6), (choice, metric)
    assert set(plan["per_task"]) == set(metrics["per_task"]) == {w["task"] for w in windows}
    for task, scores in plan["per_task"].items():
        assert scores["num_windows"] == metrics["per_task"][task]["num_windows"]
        assert scores["deployable"]["mpjpe_mm"] == pytest.approx(metrics["per_task"][task]["deployable"]["mpjpe_mm"],
                                                                 rel=1e-6), task
    # Sampled at all: the null condition (the same noise without the plan) differs.
    assert held_out["null_condition"]["deployable"]["mpjpe_mm"] != plan["deployable"]["mpjpe_mm"]
