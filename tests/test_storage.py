"""A cluster's storage and tracking, on loopback: an S3-compatible object store (a real moto
server, reached through pyarrow's S3 filesystem as Ray Data and Ray Train reach it) and a real
`mlflow server` that MLFLOW_TRACKING_URI names. Every path of every job below is in the bucket:
the dataset build reads the recordings, the MANO folder and the depth encoder from it and writes
its windows there (equal to the local build's), the annotation reads them from it and writes the
annotated dataset there, the plan cache loads the planner bundle from it and writes its plans
there (equal to the local cache's), Stage I (ZeRO-3) trains into an --out in the bucket (its
checkpoints under it; each worker fed by Ray Data from the bucket, as the paper preset's
`cache_shard: false` does), loses its driver after the first, and a rerun with no local trace of the first (another node)
resumes from the bucket, ends at the step count and leaves its bundle there; Stage II trains on the planner and
plans in the bucket into an --out there (Ray Data-fed too); the evaluation loads that actor, the planner it names
and the MANO folder from the bucket and writes its report there. Every job's run
(params, metrics, artifacts) is on the tracking server, none in a local SQLite file. The jobs
that run to their end run one after the other in the test's process, with the cluster's
environment, as a user's script (or the demo) runs several jobs (conftest.run_job); the Stage I
whose driver is killed is a process of its own."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO, STORE_CREDENTIALS as CREDENTIALS, _free_port, run_job

BUCKET = "empire"


@pytest.fixture(scope="module")
def s3():
    """(endpoint host:port, a pyarrow S3 filesystem on it) with the bucket created."""
    import pyarrow.fs as pafs
    from moto.server import ThreadedMotoServer

    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    try:
        endpoint = f"127.0.0.1:{port}"
        fs = pafs.S3FileSystem(access_key="testing", secret_key="testing", region="us-east-1", scheme="http",
                               endpoint_override=endpoint, allow_bucket_creation=True)
        fs.create_dir(BUCKET)
        yield endpoint, fs
    finally:
        server.stop()


def _uri(endpoint: str, key: str) -> str:
    return f"s3://{BUCKET}/{key}?endpoint_override={endpoint}&scheme=http"


def _jobs(monkeypatch, env: dict, calls: list[tuple[str, list[str]]]) -> list[str]:
    """Each (script, arguments) of `calls` in turn, its `main` in this process with `env` (as the
    process of a user's script that runs several jobs: conftest.run_job, each a driver on the
    session's cluster), each to exit 0; -> their logs (stdout and stderr)."""
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    logs = []
    for script, args in calls:
        done = run_job(script, *args)
        logs.append(done.stdout + done.stderr)
        assert done.returncode == 0, f"{script}: {logs[-1][-4000:]}"
    return logs


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    """(URL, folder) of a real `mlflow server` on loopback (SQLite backend, local artifact store)."""
    import time
    import urllib.request

    folder = tmp_path_factory.mktemp("mlflow_server")
    port = _free_port()
    beside = Path(sys.executable).parent / "mlflow"  # this interpreter's environment's
    cmd = [str(beside) if beside.exists() else "mlflow",
           "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
           "--backend-store-uri", f"sqlite:///{folder / 'server.db'}", "--artifacts-destination", str(folder / "artifacts")]
    # A tracking server for training runs: without MLflow's GenAI job execution, whose job runner
    # and eight huey consumers (~40 s of a core to start on 2 cores) serve no tracking request.
    server = subprocess.Popen(cmd, stdout=open(folder / "server.log", "w"), stderr=subprocess.STDOUT,
                              start_new_session=True, env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"})
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            if urllib.request.urlopen(f"{url}/health", timeout=2).status == 200:
                break
        except OSError:
            time.sleep(0.5)
    else:
        server.kill()
        raise RuntimeError(f"mlflow server did not start: {(folder / 'server.log').read_text()[-2000:]}")
    yield url, folder
    os.killpg(server.pid, 15)
    server.wait(timeout=30)


def test_models_are_copied_to_a_node_once_and_folders_sync(tmp_path, monkeypatch, s3):
    import pyarrow.fs as pafs

    from empire.storage import RunFolder, local_copy

    endpoint, fs = s3
    for key, value in CREDENTIALS.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setenv("EMPIRE_MODEL_CACHE", str(tmp_path / "models"))
    monkeypatch.setenv("EMPIRE_RUN_CACHE", str(tmp_path / "runs"))
    with fs.open_output_stream(f"{BUCKET}/unit/bundle/weights.bin") as f:
        f.write(b"\1" * 10)
    with fs.open_output_stream(f"{BUCKET}/unit/bundle/sub/meta.json") as f:
        f.write(b"{}")
    copy = local_copy(_uri(endpoint, "unit/bundle"))
    assert (copy / "weights.bin").read_bytes() == b"\1" * 10 and (copy / "sub" / "meta.json").read_text() == "{}"
    stamp = (copy / "weights.bin").stat().st_mtime_ns
    assert local_copy(_uri(endpoint, "unit/bundle")) == copy and (copy / "weights.bin").stat().st_mtime_ns == stamp
    with fs.open_output_stream(f"{BUCKET}/unit/bundle/weights.bin") as f:  # a new bundle at the same URI
        f.write(b"\2" * 11)
    assert (local_copy(_uri(endpoint, "unit/bundle")) / "weights.bin").read_bytes() == b"\2" * 11
    single = local_copy(_uri(endpoint, "unit/bundle/sub/meta.json"))
    assert single.name == "meta.json" and single.read_text() == "{}"
    with pytest.raises(FileNotFoundError, match="s3://empire/unit/nothing does not exist"):
        local_copy(_uri(endpoint, "unit/nothing"))
    assert local_copy(tmp_path) == tmp_path  # a local path is used in place

    out = RunFolder(_uri(endpoint, "unit/run"))  # an --out in the bucket: a local copy, pushed and pulled
    (out.path / "ray").mkdir()
    (out.path / "ray" / "checkpoint").write_text("kept on the store by Ray Train itself")
    (out.path / "planner").mkdir()
    (out.path / "planner" / "planner.json").write_text('{"a": 1}')
    (out.path / "config.yaml").write_text("x: 1")
    out.push()
    assert fs.get_file_info(f"{BUCKET}/unit/run/planner/planner.json").type == pafs.FileType.File
    assert fs.get_file_info(f"{BUCKET}/unit/run/ray").type == pafs.FileType.NotFound
    (out.path / "config.yaml").write_text("x: 2")  # the same size: small files are copied every time
    out.push()
    monkeypatch.setenv("EMPIRE_RUN_CACHE", str(tmp_path / "another_node"))
    elsewhere = RunFolder(_uri(endpoint, "unit/run"))
    assert elsewhere.path != out.path and not list(elsewhere.path.iterdir())
    elsewhere.pull()
    assert (elsewhere.path / "config.yaml").read_text() == "x: 2"
    assert (elsewhere.path / "planner" / "planner.json").read_text() == '{"a": 1}'
    assert not (elsewhere.path / "ray").exists()


def test_the_jobs_use_the_bucket_and_the_tracking_server(tmp_path, monkeypatch, s3, mlflow_server, synthetic_root,
                                                         mano_dir, depth_model, built_dataset, planner_bundle,
                                                         plan_cache, ray_session):
    """On the session's cluster, whose nodes carry the store's credentials and their caches (as a
    cluster's nodes carry theirs); each job joins it as a driver with the tracking server's URI."""
    url, _ = mlflow_server
    cluster_env = ray_session[2]
    _bucket_pipeline(tmp_path, monkeypatch, s3, mlflow_server, synthetic_root, mano_dir, depth_model,
                     built_dataset, planner_bundle, plan_cache, {**cluster_env, "MLFLOW_TRACKING_URI": url})


def _bucket_pipeline(tmp_path, monkeypatch, s3, mlflow_server, synthetic_root, mano_dir, depth_model, built_dataset,
                     planner_bundle, plan_cache, env):
    import shutil
    import signal
    import time

    import numpy as np
    import pyarrow.fs as pafs

    from empire.data.plan_cache import load_plans
    from empire.data.schema import load_windows
    from empire.storage import Store

    endpoint, fs = s3
    url, server_folder = mlflow_server
    # The recordings (the read tasks copy each, HDF5 and MP4, to local scratch to decode it) and the
    # models (each process that loads one copies it to its node once: empire.storage.local_copy).
    for local, key in ((synthetic_root, "egodex"), (mano_dir, "models/mano"), (depth_model, "models/depth"),
                       (planner_bundle, "models/planner")):
        pafs.copy_files(str(local), f"{BUCKET}/{key}", source_filesystem=pafs.LocalFileSystem(),
                        destination_filesystem=fs)
    egodex, dataset, annotated = _uri(endpoint, "egodex"), _uri(endpoint, "dataset"), _uri(endpoint, "annotated")
    mano, planner, plans = _uri(endpoint, "models/mano"), _uri(endpoint, "models/planner"), _uri(endpoint, "plans")
    # The three data jobs one after the other in this process (as a user's script, or the demo,
    # runs them): each reads its inputs from the bucket and writes its output there.
    _jobs(monkeypatch, env, [
        ("build_dataset.py", ["--config", "tiny", "--data-root", egodex, "--out", dataset, "--mano-dir", mano,
                              "--depth-model", _uri(endpoint, "models/depth")]),
        ("annotate.py", ["--config", "tiny", "--dataset", dataset, "--out", annotated,
                         f"annotate.sidecar_path={synthetic_root}"]),
        ("plan_cache.py", ["--config", "tiny", "--dataset", annotated, "--planner", planner, "--out", plans])])
    assert fs.get_file_info(f"{BUCKET}/dataset/manifest.json").type == pafs.FileType.File
    # (_jobs set the cluster's environment here, its store credentials too: this process reads the bucket.)
    remote = {w["window_id"]: w for w in load_windows(Store(dataset), columns=["window_id", "states"])}
    local_windows = {w["window_id"]: w for w in load_windows(built_dataset, columns=["window_id", "states"])}
    assert remote.keys() == local_windows.keys() and remote
    for window_id, w in local_windows.items():  # the same windows, to the bit, wherever they were written
        np.testing.assert_array_equal(remote[window_id]["states"], w["states"])
    built = Store(dataset).read_json("manifest.json")
    local_manifest = json.loads((built_dataset / "manifest.json").read_text())
    assert built["counts"] == local_manifest["counts"] and built["data_root"] == egodex
    assert built["provenance"]["source"] == "synthetic" and built["source_files"] == local_manifest["source_files"]
    for name in ("mano", "depth_encoder"):  # named by their URIs, fingerprinted by their content
        assert built["provenance"][name]["path"].startswith(f"s3://{BUCKET}/models/")
        assert built["provenance"][name]["fingerprint"] == local_manifest["provenance"][name]["fingerprint"]

    manifest = Store(annotated).read_json("manifest.json")
    assert manifest["dataset"] == dataset and manifest["counts"]["windows_in"] == len(local_windows)
    assert manifest["counts"]["windows_written"] > 0 and Store(annotated).is_file("statistics.json")

    remote = {p["window_id"]: p for p in load_plans(Store(plans))}
    local = {p["window_id"]: p for p in load_plans(plan_cache)}
    assert remote.keys() == local.keys() and remote
    assert all(remote[w]["plan"] == p["plan"] for w, p in local.items())
    assert Store(plans).read_json("manifest.json")["counts"]["plans_written"] == len(local)
    assert Store(plans).read_json("manifest.json")["planner_fingerprint"] == \
        json.loads((plan_cache / "manifest.json").read_text())["planner_fingerprint"]

    # Stage I (ZeRO-3, each worker fed by Ray Data as at paper scale) into the bucket, its driver
    # killed after the first checkpoint (the cluster ends its workers); a rerun with no local trace
    # of the first (another node) resumes from the bucket and ends at the uninterrupted run's step
    # count. (A training worker killed within a job, Ray Train restarting the group from its newest
    # checkpoint, is the same engine code in both stages: conftest.stage2_run.)
    stage1_out = _uri(endpoint, "stage1")
    cmd = [sys.executable, str(REPO / "jobs" / "stage1.py"), "--config", "tiny", "--dataset", annotated,
           "--out", stage1_out, "train.zero_stage=3", "stage1.max_steps=8", "stage1.global_batch_size=4",
           "stage1.micro_batch=1",  # 1 x 2 accumulation x 2 workers: two steps an epoch (Ray Data reads again each)
           # The held-out plans decoded once, after the last step (the rerun's: plans/ of the run below);
           # a decode under ZeRO-3 gathers every layer's weights per token, about 8 s here each time.
           "stage1.checkpoint_every_steps=4", "stage1.eval_every_steps=0", "stage1.log_every_steps=2",
           "stage1.final_eval_windows=2", "data.test_splits=[part1]", "stage1.cache_shard=false"]
    snapshot = f"{BUCKET}/stage1/ray/stage1/checkpoint_manager_snapshot.json"  # the checkpoints under OUT

    def step_of_snapshot() -> int:
        for _ in range(50):  # Ray Train rewrites it in place
            try:
                with fs.open_input_stream(snapshot) as f:
                    return json.loads(f.read())["latest_checkpoint_result"]["metrics"]["step"]
            except (OSError, ValueError, KeyError, TypeError):
                time.sleep(0.1)
        raise AssertionError(f"{snapshot} did not parse")

    first_log = tmp_path / "stage1_first.log"
    with open(first_log, "w") as log_file:
        started = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log_file, stderr=subprocess.STDOUT,
                                   start_new_session=True)
    deadline = time.monotonic() + 600
    while fs.get_file_info(snapshot).type != pafs.FileType.File and started.poll() is None \
            and time.monotonic() < deadline:
        time.sleep(0.5)
    assert started.poll() is None, first_log.read_text()[-4000:]
    os.killpg(started.pid, signal.SIGKILL)  # the job's driver: the cluster ends its workers
    started.wait()
    interrupted = step_of_snapshot()
    assert 4 <= interrupted < 8 and fs.get_file_info(f"{BUCKET}/stage1/planner").type == pafs.FileType.NotFound
    assert fs.get_file_info(f"{BUCKET}/stage1/config.yaml").type == pafs.FileType.File  # pushed before training
    runs, models = Path(env["EMPIRE_RUN_CACHE"]), Path(env["EMPIRE_MODEL_CACHE"])  # this node's caches
    working = next(runs.iterdir())  # OUT's working copy on this node
    assert not (working / "ray").exists()  # nothing of Ray Train's on the local disk

    shutil.rmtree(runs)  # the rerun as on another node: only the bucket knows the first run
    log, = _jobs(monkeypatch, env, [("stage1.py", cmd[2:])])
    resumed = re.findall(r"resumed from \S+ at step (\d+)", log)
    assert resumed and int(resumed[0]) >= interrupted, log[-4000:]
    with fs.open_input_stream(snapshot) as f:
        final = json.loads(f.read())["latest_checkpoint_result"]
    assert final["metrics"]["step"] == 8 and final["metrics"]["final"]  # the uninterrupted run's step count
    files = fs.get_file_info(pafs.FileSelector(f"{BUCKET}/stage1/ray/stage1/{final['checkpoint_dir_name']}",
                                               recursive=True))
    assert any(f.path.endswith("trainer_state.json") for f in files) and any(f.path.endswith(".pt") for f in files)
    trained = Store(stage1_out)
    assert trained.read_json("planner/planner.json")["dataset"] == annotated and trained.is_file("eval.json")
    assert trained.is_file("planner/vlm/model.safetensors") and trained.is_file("targets.json")
    assert f"planner: {trained.file_uri('planner')}" in log
    # The exported bundle loads with nothing else and names the depth encoder its features came
    # from (through the annotated dataset and the build).
    from empire.models.planner import Planner
    from empire.provenance import dataset_provenance

    bundle = tmp_path / "planner_from_the_bucket"
    pafs.copy_files(f"{BUCKET}/stage1/planner", str(bundle), source_filesystem=fs,
                    destination_filesystem=pafs.LocalFileSystem())
    _, _, statistics = Planner.from_pretrained(bundle)
    meta = trained.read_json("planner/planner.json")
    assert "state" in statistics and meta["stage"] == "stage1"
    provenance = dataset_provenance(annotated)
    assert meta["provenance"] == provenance and provenance["depth_encoder"]["fingerprint"]
    assert meta["planner"]["depth_encoder"] == provenance["depth_encoder"]["path"]
    held_out = trained.read_json("eval.json")
    assert held_out["planner"]["windows"] > 0 and "template" in held_out["chance"]
    targets = trained.read_json("targets.json")
    assert targets["plans"] > 0 and targets["generation_limit"] == 96 and 0 <= targets["over_limit"] <= targets["plans"]
    assert targets["max_tokens"] >= targets["mean_tokens"] > 0

    # Stage II into the bucket, on the planner, its plan cache and MANO there; then the evaluation
    # of that actor (and of the planner its bundle names) from the bucket, its report into it: in
    # this process, as above.
    stage2_out, evaluation = _uri(endpoint, "stage2"), _uri(endpoint, "evaluation")
    _jobs(monkeypatch, env, [
        ("stage2.py", ["--config", "tiny", "--dataset", annotated, "--plans", plans, "--planner", planner,
                       "--mano-dir", mano, "--out", stage2_out, "stage2.max_steps=4", "stage2.checkpoint_every_steps=2",
                       "stage2.eval_every_steps=0", "stage2.log_every_steps=2", "data.test_splits=[part1]",
                       "stage2.cache_shard=false"]),
        ("evaluate.py", ["--config", "tiny", "--dataset", annotated, "--actor", _uri(endpoint, "stage2/actor"),
                         "--mano-dir", mano, "--out", evaluation, "eval.splits=[part1]", "eval.num_samples=2",
                         "eval.renders=1"])])
    acted = Store(stage2_out)
    assert acted.read_json("actor/actor.json")["planner"] == planner and acted.is_file("actor/actor.safetensors")
    assert all(acted.is_file(f) for f in ("eval.json", "statistics.json", "coverage.json", "config.yaml"))
    assert acted.is_file("ray/stage2/checkpoint_manager_snapshot.json")  # its checkpoints under OUT
    # Fed by Ray Data (stage2.cache_shard=false), it took the steps the cached path takes on these
    # windows: each of the 2 workers an equal share of the train set (windows_of_rank's; the stream
    # is split equally), micro-batches of 2 with the last short one dropped, one step each.
    latest = acted.read_json("ray/stage2/checkpoint_manager_snapshot.json")["latest_checkpoint_result"]
    state = acted.read_json(f"ray/stage2/{latest['checkpoint_dir_name']}/trainer_state.json")
    steps_per_epoch = len(local_windows) // 2 // 2
    assert latest["metrics"]["final"] and state == {
        "global_step": 4, "windows_seen": 4 * 2 * 2, "epoch": (4 - 1) // steps_per_epoch,
        "micro_batches_in_epoch": 4 - (4 - 1) // steps_per_epoch * steps_per_epoch}, state

    report = Store(evaluation)
    metrics = report.read_json("metrics.json")
    assert metrics["num_windows"] > 0 and metrics["windows_in"] == metrics["num_windows"] + len(metrics["quarantined"])
    assert report.list("predictions.parquet", ".parquet") and report.list("parts", ".json")
    assert report.is_file("per_task.csv") and report.is_file("plots/per_task.png") and report.list("renders", ".png")
    copies = sorted(p.name for p in models.iterdir() if p.is_dir())
    assert len(copies) == 5, copies  # mano, depth, the planner, the tiny base, the actor: each copied once

    # Every job's run is on the tracking server, with its metrics and artifacts.
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=url)
    experiment = client.get_experiment_by_name("empire")
    found = {r.info.run_name: r for r in client.search_runs([experiment.experiment_id])}
    assert {"build_dataset", "annotate", "plan_cache", "stage1", "stage2", "evaluate"} <= set(found)
    runs = client.search_runs([experiment.experiment_id])
    assert sum(r.info.run_name == "stage1" for r in runs) == 1  # the rerun elsewhere continued the same run
    assert found["build_dataset"].data.metrics["windows_written"] == len(local_windows)
    assert found["annotate"].data.metrics["consistent"] > 0 and found["annotate"].data.params["preset"] == "tiny"
    assert found["plan_cache"].data.metrics["plans_written"] == len(local)
    stage1_run = found["stage1"].info.run_id  # one run across the killed driver and the rerun
    steps = [m.step for m in client.get_metric_history(stage1_run, "loss")]
    assert min(steps) < int(resumed[0]) < max(steps) == 8
    assert [m.value for m in client.get_metric_history(stage1_run, "resumed_at_step")] == [0, int(resumed[0])]
    assert found["stage1"].data.params["train.zero_stage"] == "3" and "eval.planner.template" in found["stage1"].data.metrics
    assert any(a.path.startswith("plans") for a in client.list_artifacts(stage1_run))
    assert found["stage1"].data.params["stage1.cache_shard"] == found["stage2"].data.params["stage2.cache_shard"] \
        == "False"  # the runs above were Ray Data-fed
    artifacts = {a.path for a in client.list_artifacts(found["build_dataset"].info.run_id)}
    assert {"manifest.json", "config.yaml"} <= artifacts
    assert any((server_folder / "artifacts").rglob("manifest.json"))  # uploaded to the server's store
    assert not list(tmp_path.rglob("mlflow.db"))  # nothing went to a local store


def test_a_model_missing_from_the_bucket_is_named(tmp_path, monkeypatch, s3, annotated_dataset):
    """Refused at the job's checks, before any work (in this process: conftest.run_job)."""
    endpoint, _ = s3
    for key, value in {**CREDENTIALS, "EMPIRE_MODEL_CACHE": str(tmp_path / "models")}.items():
        monkeypatch.setenv(key, value)
    done = run_job("plan_cache.py", "--dataset", str(annotated_dataset), "--planner", _uri(endpoint, "no/planner"),
                   "--out", str(tmp_path / "plans"))
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr[-3000:]
    assert "--planner s3://empire/no/planner" in done.stderr and "does not exist" in done.stderr
    assert not (tmp_path / "plans").exists()
