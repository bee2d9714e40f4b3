"""Stage II: the task's parts (a frozen planner, the flip, the state masking) without Ray, the
job's refusals before any work, and the job by `ray job submit` against a real `ray start
--head`: 2 CPU workers, one killed after the first checkpoint and replaced by Ray Train, the
job then stopped, resubmitted, resumed to the same step count in the same MLflow run, with an
actor bundle that loads alone."""

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from conftest import run_job
from empire.config import load_config
from empire.models.bundle import planner_fingerprint
from empire.data.schema import write_table
from empire.train.engine import WorkerContext
from empire.data.augment import flip_row, swap_sides
from empire.data.plan_join import EVAL_COLUMNS, joined_rows, shard_pairs
from empire.train.stage2 import Stage2Task
from empire.jobs.stage2 import Refused, stage2

CPU = WorkerContext(rank=0, world=1, local_rank=0, device=torch.device("cpu"), dtype=None)


def _task(cfg, tmp_path, planner_bundle, rows, cached_hidden=False):
    from empire.hands.representation import representation

    rep = representation(cfg.actor.representation)
    statistics = rep.statistics([(np.stack([r["states"] for r in rows]), np.stack([r["valid"] for r in rows]))])
    plan_dim = json.loads((planner_bundle / "planner.json").read_text())["planner"]["text_hidden_size"]
    return Stage2Task(cfg, tmp_path, str(planner_bundle), planner_fingerprint(planner_bundle), statistics,
                      cached_hidden, [], None, plan_dim)


def test_the_frozen_planner_gets_no_gradient_and_keeps_its_weights(tmp_path, planner_bundle, annotated_dataset):
    """Re-encoding annotated plans (the ground-truth-plan row) through the frozen planner while
    the actor trains: the planner's weights are bit-identical after the steps, and no gradient
    reaches it; the actor's weights move."""
    cfg = load_config("tiny", ["stage2.plan_source=annotated", "stage2.flip_prob=0.5", "stage2.repeats=2"])
    rows = joined_rows(shard_pairs(annotated_dataset, None, ["part1"]), EVAL_COLUMNS, False, limit=4)
    task = _task(cfg, tmp_path, planner_bundle, rows)
    module, groups = task.build(CPU)
    task.setup(CPU, None)
    before = {k: v.clone() for k, v in task.planner.state_dict().items()}
    actor_before = module.actor.out.weight.clone()
    optimizer = torch.optim.AdamW(groups, lr=1e-2)
    for _ in range(3):
        batch = task.batch(rows, CPU)
        loss = module(**batch, repeats=cfg.stage2.repeats, weighting=cfg.stage2.loss_weighting)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert all(p.grad is None for p in task.planner.parameters())
    assert all(not p.requires_grad for p in task.planner.parameters())
    after = task.planner.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert not torch.equal(actor_before, module.actor.out.weight)
    assert batch["plan_mask"].any(1).all()  # every window had plan tokens to condition on


def test_flip_mirrors_every_part_of_a_window(annotated_dataset):
    from empire.images import decode_jpeg

    row = joined_rows(shard_pairs(annotated_dataset, None, ["part1"]), EVAL_COLUMNS, False, limit=1)[0]
    flipped = flip_row(row)
    np.testing.assert_array_equal(flipped["image_jpeg"], decode_jpeg(row["image_jpeg"])[:, ::-1])
    grid = int(np.sqrt(row["depth_features"].shape[0]))
    depth = row["depth_features"].reshape(grid, grid, -1)
    np.testing.assert_array_equal(flipped["depth_features"].reshape(grid, grid, -1)[:, 0], depth[:, -1])
    np.testing.assert_array_equal(flipped["states"][:, 0, 0], -row["states"][:, 1, 0])  # right -> left, x mirrored
    np.testing.assert_array_equal(flipped["valid"], row["valid"][:, ::-1])
    assert flipped["caption"] == swap_sides(row["caption"]) and flip_row(flipped)["caption"] == row["caption"]
    assert swap_sides("Left hand: lift the leftover cup upright; right hand: hold.") == \
        "Right hand: lift the leftover cup upright; left hand: hold."


def test_state_masking_hides_the_whole_state(tmp_path, planner_bundle, annotated_dataset):
    cfg = load_config("tiny", ["stage2.plan_source=annotated", "stage2.state_mask_prob=1.0"])
    rows = joined_rows(shard_pairs(annotated_dataset, None, ["part1"]), EVAL_COLUMNS, False, limit=2)
    task = _task(cfg, tmp_path, planner_bundle, rows)
    task.build(CPU)
    task.setup(CPU, None)
    assert float(task.batch(rows, CPU)["state_mask"].abs().sum()) == 0.0  # training: hidden
    held_out = task.batch(rows, CPU, train=False)["state_mask"]  # evaluation: the tracked hands
    expected = np.repeat(np.stack([r["valid"][0] for r in rows]), 51, axis=-1)
    np.testing.assert_array_equal(held_out.numpy(), expected.astype(np.float32))


# --------------------------------------------------------------------------- refusals, before any work
def test_refusals_name_the_input_and_the_fix(tmp_path, annotated_dataset, plan_cache, planner_bundle, tiny_base,
                                             tiny_config):
    cfg = load_config("tiny")
    # A plan cache made by another planner.
    from empire.models.planner import Planner

    planner, processor = Planner.from_base(str(tiny_base), tiny_config.planner)
    with torch.no_grad():
        planner.fov_encoder.mlp[0].weight.add_(1.0)
    other = planner.save_pretrained(tmp_path / "other", processor, {})
    with pytest.raises(Refused, match="was made by planner .* not by --planner"):
        stage2(cfg, annotated_dataset, other, tmp_path / "a", plan_cache)
    # The flip with a cached H_plan.
    with pytest.raises(Refused, match="flip_prob=0.5 .* cached H_plan .* stage2.condition=reencode"):
        stage2(load_config("tiny", ["stage2.flip_prob=0.5"]), annotated_dataset, planner_bundle, tmp_path / "b",
               plan_cache)
    # Too few windows with a plan: drop one window's plan from a copy of the cache.
    partial = tmp_path / "partial"
    shutil.copytree(plan_cache, partial)
    shard = sorted((partial / "plans" / "part1").glob("*/*.parquet"))[0]
    table = pq.read_table(shard)
    dropped = table.column("window_id")[0].as_py()
    write_table(table.slice(1), shard)
    with pytest.raises(Refused, match=r"only \d+ of \d+ training windows .* have a plan") as refused:
        stage2(load_config("tiny", ["stage2.min_plan_coverage=1.0"]), annotated_dataset, planner_bundle,
               tmp_path / "c", partial)
    listing = re.search(r"missing ones in (\S+\.json)", str(refused.value)).group(1)  # beside, not in OUT
    assert json.loads(Path(listing).read_text())["missing"] == [dropped]
    assert not (tmp_path / "c").exists()  # a refused run writes nothing into OUT
    with pytest.raises(Refused, match="needs --plans"):
        stage2(cfg, annotated_dataset, planner_bundle, tmp_path / "d")
    # From the command line: one line naming the problem, exit 2, no traceback.
    done = run_job("stage2.py", "--dataset", str(annotated_dataset), "--planner", str(tmp_path / "missing"),
                   "--out", str(tmp_path / "e"))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "is not a planner bundle" in done.stderr and done.stderr.strip().count("\n") == 0, done.stderr


# --------------------------------------------------------------------------- the job
def test_stage2_survives_a_killed_worker_and_a_stopped_job(stage2_run, planner_bundle, mano_dir):
    """The session's Stage II job (conftest.stage2_run): a training worker killed after the first
    checkpoint (Ray Train restarts the group from it), then the job stopped once the group has
    resumed, and resubmitted: it ends at stage2.max_steps (60)."""
    out, killed_after, interrupted, log = (stage2_run[k] for k in ("out", "killed_after", "interrupted", "log"))
    snapshot = out / "ray" / "stage2" / "checkpoint_manager_snapshot.json"
    assert 10 <= killed_after <= interrupted < 60
    assert f"at step {interrupted}" in log  # the workers loaded the checkpoint, not step 0
    final = json.loads(snapshot.read_text())["latest_checkpoint_result"]["metrics"]
    assert final["step"] == 60 and final["final"]

    # The actor bundle loads with nothing else and names the planner it was trained against.
    from empire.models.actor import load_actor

    actor, normaliser = load_actor(out / "actor")
    meta = json.loads((out / "actor" / "actor.json").read_text())
    assert meta["planner_fingerprint"] == planner_fingerprint(planner_bundle) and meta["stage"] == "stage2"
    assert meta["representation"] == "absolute" and normaliser.per_hand == 51
    assert meta["provenance"]["mano"]["path"] == str(mano_dir.resolve()) and meta["provenance"]["source"] == "synthetic"
    assert meta["config"]["hands"]["mano_dir"] == str(mano_dir.resolve())
    assert json.loads((out / "actor" / "statistics.json").read_text())["representation"] == "absolute"
    evaluation = json.loads((out / "eval.json").read_text())
    assert evaluation["flow_loss"]["trained"] < evaluation["flow_loss"]["untrained"]
    motion = evaluation["motion"]  # the evaluation's scores, in metrics.json's words
    assert motion["plan"]["num_windows"] + motion["plan"]["windows_without_valid_frames"] == evaluation["windows"] > 0
    assert motion["plan"]["mpjpe_mm"] <= motion["plan"]["deployable"]["mpjpe_mm"]
    assert motion["plan"]["constant_pose"] == motion["null_condition"]["constant_pose"]  # the windows' own
    coverage = json.loads((out / "coverage.json").read_text())
    assert coverage["share"] == 1.0 and coverage["missing"] == []

    # One MLflow run across both submissions: losses from both sides of the interruption.
    import mlflow

    tracking = json.loads((out / "mlflow_run.json").read_text())
    client = mlflow.MlflowClient(tracking_uri=tracking["tracking_uri"])
    run_id = tracking["run_id"]
    steps = [m.step for m in client.get_metric_history(run_id, "loss")]
    assert min(steps) < interrupted < max(steps) == 60
    resumed = [m.value for m in client.get_metric_history(run_id, "resumed_at_step")]
    assert resumed[0] == 0 and resumed[-1] == interrupted and killed_after <= resumed[1] <= interrupted
    held_out = client.get_metric_history(run_id, "heldout.flow_loss")
    assert {m.step for m in held_out} >= {10, 60}
    run = client.get_run(run_id)
    assert run.data.params["planner_fingerprint"] == planner_fingerprint(planner_bundle)
    assert "eval.motion.plan.deployable.mpjpe_mm" in run.data.metrics and "windows_per_s" in run.data.metrics
    assert {f"loss.{side}_{part}" for side in ("left", "right") for part in ("wrist", "fingers")} <= set(run.data.metrics)
    # (A rerun of a finished Stage II trains nothing: the demo's rerun, tests/test_demo.py.)
