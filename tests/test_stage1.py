"""Stage I: the DeepSpeed config, each rank's windows, and the session's finished Stage I (its
bundle and its tracking). The interrupted runs are elsewhere: the driver killed and the run
resumed from the bucket (ZeRO-3, test_storage), a training worker killed and the job stopped
(the same engine, Stage II: test_stage2); the job under `ray job submit` on two nodes
(test_multinode)."""

import json

import pytest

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


def test_a_training_worker_imports_deepspeed_without_mlflow():
    """What a rank other than 0 imports (a fresh process, as a Ray Train worker is): DeepSpeed and
    its engine, without the MLflow that DeepSpeed's autotuner would import; MLflow still imports
    after, and a process that has MLflow keeps it."""
    import subprocess
    import sys

    code = ("import sys; from empire.train.deepspeed import import_deepspeed; ds = import_deepspeed(); "
            "assert callable(ds.initialize) and 'mlflow' not in sys.modules, sorted(m for m in sys.modules if 'mlflow' in m); "
            "import deepspeed.runtime.engine; assert 'mlflow' not in sys.modules; "
            "import mlflow; assert import_deepspeed() is ds and sys.modules['mlflow'] is mlflow; print('ok')")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.split()[-1:] == ["ok"], done.stdout + done.stderr[-3000:]


MUON_DEFERRED = """
import sys, torch
from empire.train.deepspeed import MUON, import_deepspeed, import_muon_uncompiled
import_deepspeed()
compile_now = torch.compile
import_muon_uncompiled()
import deepspeed.runtime.engine
assert MUON in sys.modules and torch.compile is compile_now
assert 'torch._inductor.compile_fx' not in sys.modules  # nothing imported torch's inductor
for name in [m for m in sys.modules if m.startswith('deepspeed.runtime.zero.muon')]:
    del sys.modules[name]
calls = []
def recording(model, **options):  # what a kernel is compiled with, once it is called
    calls.append(options)
    return model
torch.compile = recording
import_muon_uncompiled()
from deepspeed.runtime.zero.muon import original_muon
assert calls == [] and torch.compile is recording
G = torch.randn(4, 3)
out = original_muon.zeropower_via_newtonschulz5(G, 2)
assert calls == [{}] and torch.equal(out, original_muon.zeropower_via_newtonschulz5.__wrapped__(G, 2))
original_muon.zeropower_via_newtonschulz5(G, 2)
assert calls == [{}]  # compiled once
print('ok')
"""


def test_a_training_worker_starts_deepspeed_without_compiling_muon():
    """DeepSpeed's ZeRO start-up imports its Muon optimizer module, whose kernels `torch.compile`
    decorates at import (torch's inductor: 1.4 s of a core per worker start). After
    `import_muon_uncompiled` nothing has imported the inductor, `torch.compile` is itself again,
    and a kernel is compiled at its first call, once, with the decorator's options."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", MUON_DEFERRED], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.split()[-1:] == ["ok"], done.stdout + done.stderr[-3000:]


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


def test_a_finished_stage1_exports_a_bundle_that_loads_alone_and_tracks_beside_the_run(stage1_run, annotated_dataset):
    """The session's Stage I (conftest.stage1_run, jobs/stage1.py run directly). Stage I under
    `ray job submit` is test_multinode's; the driver killed and the run resumed elsewhere from its
    checkpoints (ZeRO-3), test_storage's."""
    from empire.models.planner import Planner
    from empire.provenance import dataset_provenance

    out = stage1_run
    planner, processor, statistics = Planner.from_pretrained(out / "planner")
    meta = json.loads((out / "planner" / "planner.json").read_text())
    assert "state" in statistics and meta["stage"] == "stage1"
    # The bundle names the depth encoder its features came from (through the annotated dataset).
    provenance = dataset_provenance(annotated_dataset)
    assert meta["provenance"] == provenance and provenance["depth_encoder"]["fingerprint"]
    assert meta["planner"]["depth_encoder"] == provenance["depth_encoder"]["path"]
    evaluation = json.loads((out / "eval.json").read_text())
    assert evaluation["planner"]["windows"] > 0 and "template" in evaluation["chance"]
    targets = json.loads((out / "targets.json").read_text())
    assert targets["plans"] > 0 and targets["generation_limit"] == 96 and 0 <= targets["over_limit"] <= targets["plans"]
    assert targets["max_tokens"] >= targets["mean_tokens"] > 0

    # Its MLflow run, in the default store: a SQLite file beside the run, artifacts beside it.
    import mlflow

    tracking = json.loads((out / "mlflow_run.json").read_text())
    assert tracking["tracking_uri"] == f"sqlite:///{out.resolve() / 'mlflow.db'}"
    client = mlflow.MlflowClient(tracking_uri=tracking["tracking_uri"])
    run = client.get_run(tracking["run_id"])
    assert [m.value for m in client.get_metric_history(tracking["run_id"], "resumed_at_step")] == [0]  # uninterrupted
    assert "eval.planner.template" in run.data.metrics
    assert any(a.path.startswith("plans") for a in client.list_artifacts(tracking["run_id"]))
    assert run.info.artifact_uri.startswith((out / "mlartifacts").resolve().as_uri())


def _final_state(out) -> dict:
    """The trainer state (step, epoch, windows seen) of a finished run's last checkpoint."""
    from pathlib import Path

    snapshot = json.loads((Path(out) / "ray" / "stage1" / "checkpoint_manager_snapshot.json").read_text())
    latest = snapshot["latest_checkpoint_result"]
    assert latest["metrics"]["final"]
    return json.loads((Path(out) / "ray" / "stage1" / latest["checkpoint_dir_name"] / "trainer_state.json").read_text())


def test_a_ray_data_fed_stage1_trains_as_the_cached_path_on_the_same_windows(tmp_path, annotated_dataset):
    """`stage1.cache_shard=false` (each worker fed its shard of a Ray Data stream, the paper
    preset's path) against `true` (each worker reads the train set itself, the tiny preset's), on
    the same windows with the same config. One worker and one micro-batch of every training
    window a step make a step's gradient independent of the order the rows arrive in (the
    stream's local shuffle, the cached path's permutation), so the two runs must take the same
    steps over the same windows and give the same losses and the same held-out numbers, up to the
    order of float sums. (A worker's share of a stream split between several is Ray Data's:
    test_storage trains so on two workers, ZeRO-3.)"""
    import mlflow
    import pyarrow.parquet as pq
    from conftest import run_job

    from empire.tracking import flatten

    n = sum(pq.ParquetFile(f).metadata.num_rows for f in (annotated_dataset / "windows" / "part1").glob("*.parquet"))
    args = ["stage1.max_steps=3",
            "stage1.checkpoint_every_steps=3", "stage1.eval_every_steps=0", "stage1.log_every_steps=1",
            "stage1.final_eval_windows=2", "data.test_splits=[part1]", "stage1.resources.workers=1",
            f"stage1.global_batch_size={n}", f"stage1.micro_batch={n}"]
    runs = {}
    for cached in ("true", "false"):
        out = tmp_path / f"cache_shard_{cached}"
        done = run_job("stage1.py", "--config", "tiny", "--dataset", str(annotated_dataset), "--out", str(out), *args,
                       f"stage1.cache_shard={cached}")
        assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
        tracking = json.loads((out / "mlflow_run.json").read_text())
        client = mlflow.MlflowClient(tracking_uri=tracking["tracking_uri"])
        run = client.get_run(tracking["run_id"])
        assert run.data.params["stage1.cache_shard"] == cached.capitalize()
        runs[cached] = {"state": _final_state(out), "eval": json.loads((out / "eval.json").read_text()),
                        "loss": [(m.step, m.value) for m in client.get_metric_history(run.info.run_id, "loss")],
                        "heldout": {k: v for k, v in run.data.metrics.items() if k.startswith("heldout.")}}
    cached, streamed = runs["true"], runs["false"]
    # The same steps over the same windows: three steps, one epoch each, every window once a step.
    assert cached["state"] == streamed["state"]
    assert cached["state"]["global_step"] == 3 and cached["state"]["windows_seen"] == 3 * n
    assert [s for s, _ in cached["loss"]] == [s for s, _ in streamed["loss"]] == [1, 2, 3]
    assert [v for _, v in streamed["loss"]] == pytest.approx([v for _, v in cached["loss"]], rel=1e-4)
    assert cached["loss"][-1][1] < cached["loss"][0][1]  # it trained
    # The same held-out numbers: during training (heldout.*) and the final evaluation (eval.json).
    assert cached["heldout"] and streamed["heldout"] == pytest.approx(cached["heldout"], rel=1e-4)
    assert cached["eval"]["planner"]["windows"] == 2
    numbers = {k: v for k, v in flatten(cached["eval"]).items() if isinstance(v, (int, float))}
    assert numbers and {k: v for k, v in flatten(streamed["eval"]).items() if k in numbers} == \
        pytest.approx(numbers, rel=1e-4)
    assert {k: v for k, v in flatten(streamed["eval"]).items() if k not in numbers} == \
        {k: v for k, v in flatten(cached["eval"]).items() if k not in numbers}
