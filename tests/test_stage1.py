"""Stage I by `ray job submit` against a real `ray start --head`: DeepSpeed ZeRO-3 on 2 CPU
workers; a training worker killed after the first checkpoint, replaced by Ray Train from it
within the job; the job then stopped with `ray job stop`, resubmitted, resumed from its newest
checkpoint, and ended at its step count."""

import json

import pytest

from conftest import job_logs, job_status, kill_a_worker, submit
from empire.config import load_config
from empire.train.deepspeed import deepspeed_config, gradient_accumulation


def test_deepspeed_config_follows_the_train_config():
    paper = load_config("paper")
    stage = paper.stage1
    config = deepspeed_config(paper.train, stage.global_batch_size, stage.micro_batch, stage.resources.workers,
                              on_gpu=True)
    assert config["gradient_accumulation_steps"] == 4  # 2 x 4 x 8 = 64, the appendix table
    assert config["bf16"]["enabled"] and config["gradient_clipping"] == 1.0
    assert config["zero_optimization"]["stage"] == 2
    assert not deepspeed_config(paper.train, 64, 2, 8, on_gpu=False)["bf16"]["enabled"]  # fp32 on CPU
    stage2 = paper.stage2  # 4 x 2 x 8 = 64
    assert deepspeed_config(paper.train, 64, stage2.micro_batch, 8, on_gpu=True)["gradient_accumulation_steps"] == 2
    with pytest.raises(ValueError, match="not a multiple"):
        gradient_accumulation(64, 3, 8)


def test_each_rank_trains_on_windows_fixed_by_their_ids():
    """cache_shard: every worker reads the whole train set; its share does not depend on the
    order in which the rows arrive (the placement, the part layout), and ranks get equal counts."""
    import random

    import pyarrow as pa

    from empire.train.engine import windows_of_rank

    ids = [f"task/{i:03d}:{j}" for i in range(11) for j in range(2)]  # 22 windows: 7 each on 3 ranks, 1 left out

    def batches(seed):
        shuffled = random.Random(seed).sample(ids, len(ids))
        return [pa.table({"window_id": shuffled[i:i + 5]}) for i in range(0, len(shuffled), 5)]

    shares = [[r["window_id"] for r in windows_of_rank(batches(rank), rank, 3)] for rank in range(3)]
    assert [len(s) for s in shares] == [7, 7, 7] and len(set().union(*shares)) == 21
    assert shares == [[r["window_id"] for r in windows_of_rank(batches(9), rank, 3)] for rank in range(3)]
    assert shares[0] == sorted(ids)[0:21:3]
    assert windows_of_rank([], 0, 2) == []


def _submit(cluster, out, dataset, *extra, wait=True):
    return submit(cluster, "jobs/stage1.py", "--config", "tiny", "--dataset", str(dataset), "--out", str(out),
                  "train.zero_stage=3", "train.max_failures=1", "stage1.max_steps=16", "stage1.checkpoint_every_steps=4",
                  "stage1.eval_every_steps=8", "stage1.final_eval_windows=4", "stage1.log_every_steps=2",
                  "data.test_splits=[part1]", *extra, wait=wait)


def test_stage1_survives_a_killed_worker(tmp_path, annotated_dataset, ray_head):
    """A training worker killed after the first checkpoint: Ray Train restarts the group from it
    within the job, which ends at the uninterrupted run's step count. (A stopped or killed job
    resubmitted resumes from its checkpoint: test_storage does it for Stage I, test_stage2 for
    Stage II, through the same engine.)"""
    ray_cli, address = ray_head
    out = tmp_path / "stage1"
    started = _submit(ray_head, out, annotated_dataset, wait=False)
    snapshot = out / "ray" / "stage1" / "checkpoint_manager_snapshot.json"
    job_id, killed_after, resumed_at = kill_a_worker(ray_cli, address, started, snapshot)
    assert 4 <= killed_after <= resumed_at < 16
    status = job_status(ray_cli, address, job_id)
    assert status == "SUCCEEDED", (status, job_logs(ray_cli, address, job_id)[-4000:])
    final = json.loads(snapshot.read_text())["latest_checkpoint_result"]["metrics"]
    assert final["step"] == 16 and final["final"]  # the uninterrupted run's step count

    # The exported bundle loads with nothing else and decodes plans.
    from empire.models.planner import Planner

    planner, processor, statistics = Planner.from_pretrained(out / "planner")
    meta = json.loads((out / "planner" / "planner.json").read_text())
    assert "state" in statistics and meta["stage"] == "stage1"
    # The bundle names the depth encoder its features came from (through the annotated dataset).
    from empire.provenance import dataset_provenance

    provenance = dataset_provenance(annotated_dataset)
    assert meta["provenance"] == provenance and provenance["depth_encoder"]["fingerprint"]
    assert meta["planner"]["depth_encoder"] == provenance["depth_encoder"]["path"]
    evaluation = json.loads((out / "eval.json").read_text())
    assert evaluation["planner"]["windows"] > 0 and "template" in evaluation["chance"]
    targets = json.loads((out / "targets.json").read_text())
    assert targets["plans"] > 0 and targets["generation_limit"] == 96 and 0 <= targets["over_limit"] <= targets["plans"]
    assert targets["max_tokens"] >= targets["mean_tokens"] > 0

    # One MLflow run across the restart: losses from both sides of the interruption.
    import mlflow

    tracking = json.loads((out / "mlflow_run.json").read_text())
    assert tracking["tracking_uri"] == f"sqlite:///{out.resolve() / 'mlflow.db'}"  # the default: beside the run
    run_id = tracking["run_id"]
    client = mlflow.MlflowClient(tracking_uri=tracking["tracking_uri"])
    steps = [m.step for m in client.get_metric_history(run_id, "loss")]
    assert min(steps) < resumed_at < max(steps) == 16
    resumed = [m.value for m in client.get_metric_history(run_id, "resumed_at_step")]
    assert resumed == [0, resumed_at]
    run = client.get_run(run_id)
    assert run.data.params["train.zero_stage"] == "3" and "eval.planner.template" in run.data.metrics
    assert any(a.path.startswith("plans") for a in client.list_artifacts(run_id))
    assert run.info.artifact_uri.startswith((out / "mlartifacts").resolve().as_uri())  # beside its database
