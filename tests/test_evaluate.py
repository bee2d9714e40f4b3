"""The evaluation: PlanThenAct on a batch, and jobs/evaluate.py by `ray job submit` against a real
`ray start --head` on the annotated windows (a corrupt one quarantined), every metric recomputed
from predictions.parquet, a rerun that redoes nothing, refusals; and on real EgoDex windows."""

import csv
import json
import shutil
import sys

import numpy as np
import pytest
import torch

from conftest import REPO, kill_after_first_part, run_job, submit, windows_in_parts
from empire.errors import UserError
from empire.config import load_config
from empire.data.schema import load_windows
from empire.jobs.evaluate import Refused, evaluate


def test_plan_then_act_on_a_batch(planner_bundle, actor_bundle, mano_dir, annotated_dataset):
    from empire.inference import PlanThenAct

    model = PlanThenAct.load(planner_bundle, actor_bundle, mano_dir)
    rows = list(load_windows(annotated_dataset, split="part1"))[:3]
    forecast = model(rows, k=4, seed=1)
    assert forecast.states.shape == (3, 4, 60, 2, 51) and forecast.joints.shape == (3, 4, 60, 2, 21, 3)
    assert len(forecast.plans) == len(forecast.hidden) == 3
    assert set(forecast.seconds) == {"preprocess", "depth", "plan", "actor", "joints"}
    assert all(0 <= d < 4 for d in forecast.deployable)
    again = model(rows, k=4, seed=1, also={"public": (10, 5.0)})
    np.testing.assert_array_equal(again.joints, forecast.joints)  # seeded: the same trajectories
    # Another sampler on the same plans and noise (the evaluation's protocols): the same as asking for it.
    public = model(rows, k=4, seed=1, steps=10, cfg_scale=5.0)
    np.testing.assert_allclose(again.also["public"][0], public.joints, atol=1e-5)
    np.testing.assert_array_equal(again.also["public"][1], public.deployable)
    assert not np.allclose(public.joints, forecast.joints)
    # The first frame continues from the current hands: joints of sample states = MANO of those states.
    from empire.hands.state import load_two_hands, state_to_joints

    hands = load_two_hands(str(mano_dir))
    with torch.no_grad():
        direct = state_to_joints(hands, torch.from_numpy(forecast.states[0, 0]).float()).numpy()
    np.testing.assert_allclose(direct, forecast.joints[0, 0], atol=1e-5)
    # An actor trained against another planner is refused.
    meta = json.loads((actor_bundle / "actor.json").read_text())
    other = actor_bundle.parent / "other_actor"
    shutil.copytree(actor_bundle, other, dirs_exist_ok=True)
    (other / "actor.json").write_text(json.dumps({**meta, "planner_fingerprint": "0123456789abcdef"}))
    from empire.inference import BundleMismatch

    with pytest.raises(BundleMismatch, match="was trained against planner 0123456789abcdef"):
        PlanThenAct.load(planner_bundle, other, mano_dir)


SMALL = ["eval.batch_size=1", "eval.part_windows=2"]  # parts one by one


def _args(dataset, planner, actor, mano_dir, out, *extra):
    return ["--config", "tiny", "--dataset", str(dataset), "--planner", str(planner), "--actor", str(actor),
            "--mano-dir", str(mano_dir), "--out", str(out), "eval.splits=[part1]", *SMALL, *extra]


def _submit(cluster, dataset, planner, actor, mano_dir, out, *extra):
    return submit(cluster, "jobs/evaluate.py", *_args(dataset, planner, actor, mano_dir, out, *extra))


def test_a_killed_evaluation_resumes_under_ray_job_submit_and_every_metric_comes_from_its_predictions(
        tmp_path, ray_head, planner_bundle, actor_bundle, mano_dir, dataset_with_a_corrupt_window):
    """Killed after its first part (a driver on the session's cluster), then resumed by `ray job
    submit`: the rerun scores exactly the windows no finished part holds, every window once; the
    corrupt window is quarantined; every number of metrics.json comes back from predictions.parquet."""
    import re

    from empire.eval.predictions import load_predictions, score_predictions

    dataset, corrupt_id = dataset_with_a_corrupt_window
    out = tmp_path / "eval"
    before = kill_after_first_part([sys.executable, str(REPO / "jobs" / "evaluate.py"),
                                    *_args(dataset, planner_bundle, actor_bundle, mano_dir, out)], out, "metrics.json")
    done_before = windows_in_parts(before, quarantined=True)
    done = _submit(ray_head, dataset, planner_bundle, actor_bundle, mano_dir, out)
    log = done.stdout + done.stderr
    assert done.returncode == 0 and "succeeded" in log.lower(), log[-4000:]
    assert "MPJPE best-of-K (oracle)" in log
    metrics = json.loads((out / "metrics.json").read_text())
    scored = sum(int(n) + int(q) for n, q in re.findall(r"written: (\d+) windows scored, (\d+) quarantined", log))
    assert scored + done_before == metrics["windows_in"] and scored > 0
    assert {p: p.stat().st_mtime_ns for p in before} == before  # finished parts are not redone
    ids = [r["window_id"] for r in load_predictions(out / "predictions.parquet")]
    assert len(ids) == len(set(ids)) == metrics["num_windows"]

    metrics = json.loads((out / "metrics.json").read_text())
    windows = list(load_windows(dataset, split="part1", columns=["window_id", "task"]))
    assert metrics["windows_in"] == len(windows) == metrics["num_windows"] + len(metrics["quarantined"])
    assert [q["window_id"] for q in metrics["quarantined"]] == [corrupt_id]
    assert (metrics["k"], metrics["euler_steps"], metrics["cfg_scale"]) == (8, 4, 0.0)
    assert metrics["mpjpe_mm"] <= metrics["deployable"]["mpjpe_mm"] and metrics["mpjpe_mm"] <= metrics["sample_mean"]["mpjpe_mm"]
    assert metrics["s_per_window"] > 0 and set(metrics["seconds_per_window"]) == {"preprocess", "depth", "plan", "actor",
                                                                                    "joints"}

    # Every number of metrics.json comes back from predictions.parquet alone.
    rows = list(load_predictions(out / "predictions.parquet"))
    assert sorted(r["window_id"] for r in rows) == sorted(w["window_id"] for w in windows if w["window_id"] != corrupt_id)
    assert rows[0]["pred_joints"].shape == (60, 2, 21, 3) and rows[0]["valid"].shape == (60, 2)
    recomputed = json.loads(json.dumps(score_predictions(rows)))
    for key, value in recomputed.items():
        if key not in ("seconds_per_window", "s_per_window"):
            assert metrics[key] == pytest.approx(value, nan_ok=True) if not isinstance(value, dict) else \
                json.dumps(metrics[key], sort_keys=True) == json.dumps(value, sort_keys=True), key
    for row in rows:  # the oracle is the sample with the lowest MPJPE, and its joints are that sample's
        assert row["oracle"] == int(np.argmin(row["sample_mpjpe"]))
    # Both samplers side by side (empire.eval.protocols): the paper's, which is the top level, and
    # the public script's, scored from its own predictions of the same windows, plans and seeds.
    from empire.eval.predictions import with_protocol

    blocks = metrics["protocols"]
    assert list(blocks) == ["paper", "public"]
    assert (blocks["paper"]["euler_steps"], blocks["paper"]["cfg_scale"]) == (4, 0.0)
    assert (blocks["public"]["euler_steps"], blocks["public"]["cfg_scale"]) == (10, 5.0)
    assert "eval_mse.py" in blocks["public"]["source"]
    for key in ("mpjpe_mm", "fde_mm", "deployable", "constant_pose", "num_windows"):
        assert blocks["paper"][key] == metrics[key], key
    public = json.loads(json.dumps(score_predictions(with_protocol(rows, out / "protocols" / "public" /
                                                                   "predictions.parquet"))))
    for key in ("mpjpe_mm", "wrist_mpjpe_mm", "fde_mm", "deployable", "sample_mean", "per_task"):
        assert json.dumps(blocks["public"][key], sort_keys=True) == json.dumps(public[key], sort_keys=True), key
    assert blocks["public"]["constant_pose"] == metrics["constant_pose"]  # the same windows
    assert blocks["public"]["num_windows"] == metrics["num_windows"]
    assert blocks["public"]["mpjpe_mm"] != metrics["mpjpe_mm"]  # another sampler: other samples
    assert blocks["public"]["seconds_per_window"]["plan"] == pytest.approx(metrics["seconds_per_window"]["plan"])
    assert "public sampler (10 Euler steps, guidance 5.0)" in log
    with open(out / "per_task.csv") as f:
        table = list(csv.DictReader(f))
    assert {r["task"] for r in table} == {w["task"] for w in windows if w["window_id"] != corrupt_id}
    assert (out / "plots" / "per_task.png").exists() and (out / "plots" / "horizon.png").exists()
    assert len(list((out / "renders").glob("*.png"))) >= 1
    windows_drawn = [p for p in (out / "renders").glob("*.png") if not p.stem.endswith("_video")]
    assert windows_drawn and all(p.with_suffix(".mp4").stat().st_size > 0 for p in windows_drawn)  # an MP4 each

    # A rerun redoes nothing, the report included; another setting of the report draws it again;
    # another protocol in the same folder is refused.
    files = {p: p.stat().st_mtime_ns for p in (out / "predictions.parquet").glob("*.parquet")}
    drawn = {p: p.stat().st_mtime_ns for p in [out / "metrics.json", out / "per_task.csv", *(out / "plots").glob("*")]}
    # (In this process: with nothing to predict the job starts no Ray, conftest.run_job; the
    # resumption above was `ray job submit`.)
    again = run_job("evaluate.py", *_args(dataset, planner_bundle, actor_bundle, mano_dir, out))
    assert again.returncode == 0 and not again.ray and "already evaluated" in again.stdout + again.stderr, \
        again.stderr[-3000:]
    assert f"report already written from these predictions and settings ({out / 'report.json'}" in \
        again.stdout + again.stderr
    assert {p: p.stat().st_mtime_ns for p in (out / "predictions.parquet").glob("*.parquet")} == files
    assert {p: p.stat().st_mtime_ns for p in drawn} == drawn
    redrawn = run_job("evaluate.py", *_args(dataset, planner_bundle, actor_bundle, mano_dir, out, "eval.renders=1"))
    assert redrawn.returncode == 0, redrawn.stderr[-3000:]
    assert all(p.stat().st_mtime_ns != t for p, t in drawn.items() if p.suffix in (".json", ".csv"))
    assert json.loads((out / "report.json").read_text())["inputs"]["config"]["eval"]["renders"] == 1
    assert json.loads((out / "metrics.json").read_text())["mpjpe_mm"] == metrics["mpjpe_mm"]  # from the same predictions
    # (In this process: a refusal at the job's checks starts no work, conftest.run_job.)
    refused = run_job("evaluate.py", *_args(dataset, planner_bundle, actor_bundle, mano_dir, out, "eval.euler_steps=10"))
    assert refused.returncode == 2 and "use a new --out" in refused.stderr and "Traceback" not in refused.stderr
    import mlflow

    run_id = json.loads((out / "mlflow_run.json").read_text())["run_id"]
    run = mlflow.MlflowClient(tracking_uri=f"sqlite:///{out / 'mlflow.db'}").get_run(run_id)
    assert run.data.metrics["mpjpe_mm"] == pytest.approx(metrics["mpjpe_mm"])
    assert run.data.metrics["protocols.public.deployable.mpjpe_mm"] == \
        pytest.approx(metrics["protocols"]["public"]["deployable"]["mpjpe_mm"])
    assert not [k for k in run.data.metrics if "per_task" in k]  # per_task.csv holds those


def test_refusals(tmp_path, planner_bundle, actor_bundle, mano_dir, annotated_dataset):
    cfg = load_config("tiny", ["eval.splits=[part1]"])
    with pytest.raises(Refused, match="is not an actor bundle"):
        evaluate(cfg, annotated_dataset, planner_bundle, tmp_path, str(mano_dir), tmp_path / "a")
    with pytest.raises(Refused, match="no windows of splits \\['test'\\].*found: \\['part1'\\].*eval.splits"):
        evaluate(load_config("tiny"), annotated_dataset, planner_bundle, actor_bundle, str(mano_dir), tmp_path / "b")
    with pytest.raises(UserError, match="--mano-dir"):  # empire.hands.mano.check_mano_dir, as every job's
        evaluate(cfg, annotated_dataset, planner_bundle, actor_bundle, str(tmp_path), tmp_path / "c")
    assert not any((tmp_path / d).exists() for d in "abc")  # refused before any write


def test_another_methods_predictions_are_scored_with_the_same_code(tmp_path, annotated_dataset):
    """Being-H0-style predictions from a file: the ground truth itself scores 0; shifted by 5 cm it
    scores 50 mm unless its wrists are anchored; joints in another order are remapped."""
    from empire.jobs.evaluate import score_external

    windows = list(load_windows(annotated_dataset, split="part1", columns=["window_id", "joints", "valid"]))
    ids = np.array([w["window_id"] for w in windows])
    truth = np.stack([w["joints"][1:] for w in windows])  # (n, 60, 2, 21, 3)
    shifted = truth + np.array([0.05, 0.0, 0.0])
    file = tmp_path / "theirs.npz"
    np.savez(file, window_ids=ids, joints=np.stack([shifted, truth], axis=1))  # K = 2: the truth is sample 1
    cfg = load_config("tiny", ["eval.splits=[part1]"])
    metrics = score_external(cfg, annotated_dataset, file, tmp_path / "a")
    assert metrics["num_windows"] == len(windows) and metrics["k"] == 2
    assert metrics["mpjpe_mm"] == pytest.approx(0.0, abs=1e-3)  # best-of-K finds the truth
    assert metrics["sample_mean"]["mpjpe_mm"] == pytest.approx(25.0, abs=1e-2)
    assert metrics["analysis"]["seen_unseen"]["oracle"]["unseen"]["windows"] == 0  # part1 is the training split
    np.savez(file, window_ids=ids, joints=shifted[:, None])
    assert score_external(cfg, annotated_dataset, file, tmp_path / "b")["mpjpe_mm"] == pytest.approx(50.0, abs=1e-2)
    anchored = score_external(load_config("tiny", ["eval.splits=[part1]", "eval.anchor_wrist=true"]),
                              annotated_dataset, file, tmp_path / "c")
    assert anchored["mpjpe_mm"] == pytest.approx(0.0, abs=1e-3)
    order = list(range(21))[::-1]  # their joint j is our joint 20 - j
    theirs = np.empty_like(truth)
    theirs[..., :, :] = truth[..., order, :]
    np.savez(file, window_ids=ids, joints=theirs[:, None])
    remapped = score_external(load_config("tiny", ["eval.splits=[part1]", f"eval.joint_order={order}"]),
                              annotated_dataset, file, tmp_path / "d")
    assert remapped["mpjpe_mm"] == pytest.approx(0.0, abs=1e-3)
    np.savez(file, window_ids=np.array(["part1/nope/0.hdf5:0"]), joints=truth[:1, None])
    with pytest.raises(Refused, match="not in"):
        score_external(cfg, annotated_dataset, file, tmp_path / "e")


def test_difficulty_buckets_by_hand():
    from empire.eval.analysis import difficulty

    reference = {"a": 80.0, "b": 90.0, "c": 150.0, "d": 200.0}
    ours = {"a": 85.0, "b": 80.0, "c": 120.0, "d": 150.0}  # deltas +5, -10, -30, -50
    result = difficulty(ours, reference)
    assert (result["easy"]["tasks"], result["easy"]["plan_helps"], result["easy"]["mean_delta_mm"]) == (2, 1, -2.5)
    assert (result["medium"]["tasks"], result["medium"]["mean_delta_mm"]) == (1, -30.0)
    assert (result["hard"]["tasks"], result["hard"]["plan_helps"]) == (1, 1)
    assert result["all"] == {"tasks": 4, "mean_delta_mm": -21.25, "plan_helps": 3}
    assert result["pearson_reference_vs_delta"] == pytest.approx(np.corrcoef([80, 90, 150, 200], [5, -10, -30, -50])[0, 1])
