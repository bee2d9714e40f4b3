"""A cluster's storage and tracking, on loopback: an S3-compatible object store (a real moto
server, reached through pyarrow's S3 filesystem as Ray Data and Ray Train reach it) and a real
`mlflow server` that MLFLOW_TRACKING_URI names. The dataset build reads the recordings from the
bucket and writes its windows there (equal to the local build's), the annotation reads them
from it and writes the annotated dataset there, the plan cache reads that and writes its plans
there (equal to the local cache's), and Stage I trains on the dataset with its checkpoints in
the bucket, is killed after the first, and a rerun resumes from the checkpoint in the bucket.
Every job's run (params, metrics, artifacts) is on the tracking server, none in a local SQLite
file."""

import json
import os
import re
import subprocess
import sys

import pytest

from conftest import REPO, _free_port

BUCKET = "empire"
CREDENTIALS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
               "AWS_EC2_METADATA_DISABLED": "true"}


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


def _run(cmd: list[str], env: dict) -> str:
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=900, check=False)
    log = done.stdout + done.stderr
    assert done.returncode == 0, log[-4000:]
    return log


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    """(URL, folder) of a real `mlflow server` on loopback (SQLite backend, local artifact store)."""
    import time
    import urllib.request

    folder = tmp_path_factory.mktemp("mlflow_server")
    port = _free_port()
    cmd = [str(REPO / ".venv" / "bin" / "mlflow") if (REPO / ".venv" / "bin" / "mlflow").exists() else "mlflow",
           "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
           "--backend-store-uri", f"sqlite:///{folder / 'server.db'}", "--artifacts-destination", str(folder / "artifacts")]
    server = subprocess.Popen(cmd, stdout=open(folder / "server.log", "w"), stderr=subprocess.STDOUT,
                              start_new_session=True)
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


def test_the_jobs_use_the_bucket_and_the_tracking_server(tmp_path, monkeypatch, s3, mlflow_server, synthetic_root,
                                                         mano_dir, depth_model, built_dataset, planner_bundle,
                                                         plan_cache):
    import signal
    import time

    import numpy as np
    import pyarrow.fs as pafs

    from empire.data.plan_cache import load_plans
    from empire.data.schema import load_windows
    from empire.storage import Store

    endpoint, fs = s3
    url, server_folder = mlflow_server
    env = {**os.environ, **CREDENTIALS, "EMPIRE_RUN_CACHE": str(tmp_path / "runs"), "MLFLOW_TRACKING_URI": url}
    # The recordings too: the read tasks copy each (HDF5 and MP4) to local scratch to decode it.
    pafs.copy_files(str(synthetic_root), f"{BUCKET}/egodex", source_filesystem=pafs.LocalFileSystem(),
                    destination_filesystem=fs)
    egodex, dataset, annotated = _uri(endpoint, "egodex"), _uri(endpoint, "dataset"), _uri(endpoint, "annotated")
    _run([sys.executable, str(REPO / "jobs" / "build_dataset.py"), "--config", "tiny", "--data-root",
          egodex, "--out", dataset, "--mano-dir", str(mano_dir), "--depth-model", str(depth_model)], env)
    assert fs.get_file_info(f"{BUCKET}/dataset/manifest.json").type == pafs.FileType.File
    for key, value in CREDENTIALS.items():  # for this process's reads of the bucket
        monkeypatch.setenv(key, value)
    remote = {w["window_id"]: w for w in load_windows(Store(dataset), columns=["window_id", "states"])}
    local_windows = {w["window_id"]: w for w in load_windows(built_dataset, columns=["window_id", "states"])}
    assert remote.keys() == local_windows.keys() and remote
    for window_id, w in local_windows.items():  # the same windows, to the bit, wherever they were written
        np.testing.assert_array_equal(remote[window_id]["states"], w["states"])
    built = Store(dataset).read_json("manifest.json")
    local_manifest = json.loads((built_dataset / "manifest.json").read_text())
    assert built["counts"] == local_manifest["counts"] and built["data_root"] == egodex
    assert built["provenance"]["source"] == "synthetic" and built["source_files"] == local_manifest["source_files"]

    _run([sys.executable, str(REPO / "jobs" / "annotate.py"), "--config", "tiny", "--dataset", dataset, "--out",
          annotated, f"annotate.sidecar_path={synthetic_root}"], env)
    manifest = Store(annotated).read_json("manifest.json")
    assert manifest["dataset"] == dataset and manifest["counts"]["windows_in"] == len(local_windows)
    assert manifest["counts"]["windows_written"] > 0 and Store(annotated).is_file("statistics.json")

    plans = _uri(endpoint, "plans")
    _run([sys.executable, str(REPO / "jobs" / "plan_cache.py"), "--config", "tiny", "--dataset", annotated,
          "--planner", str(planner_bundle), "--out", plans], env)
    remote = {p["window_id"]: p for p in load_plans(Store(plans))}
    local = {p["window_id"]: p for p in load_plans(plan_cache)}
    assert remote.keys() == local.keys() and remote
    assert all(remote[w]["plan"] == p["plan"] for w, p in local.items())
    assert Store(plans).read_json("manifest.json")["counts"]["plans_written"] == len(local)

    storage = _uri(endpoint, "runs")
    out = tmp_path / "stage1"
    cmd = [sys.executable, str(REPO / "jobs" / "stage1.py"), "--config", "tiny", "--dataset", annotated,
           "--out", str(out), f"train.storage_path={storage}", "stage1.max_steps=8", "stage1.checkpoint_every_steps=2",
           "stage1.eval_every_steps=0", "stage1.log_every_steps=2", "stage1.final_eval_windows=2",
           "data.test_splits=[part1]"]
    snapshot = f"{BUCKET}/runs/stage1/checkpoint_manager_snapshot.json"
    started = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    deadline = time.monotonic() + 600
    while fs.get_file_info(snapshot).type != pafs.FileType.File and started.poll() is None \
            and time.monotonic() < deadline:
        time.sleep(0.5)
    os.killpg(started.pid, signal.SIGKILL)  # the job and the local Ray it started
    started.wait()
    with fs.open_input_stream(snapshot) as f:
        interrupted = json.loads(f.read())["latest_checkpoint_result"]["metrics"]["step"]
    assert 2 <= interrupted < 8 and not (out / "planner").exists()
    assert not (out / "ray").exists()  # nothing of Ray Train's on the local disk

    log = _run(cmd, env)
    resumed = re.findall(r"resumed from \S+ at step (\d+)", log)
    assert resumed and int(resumed[0]) >= interrupted, log[-4000:]
    with fs.open_input_stream(snapshot) as f:
        final = json.loads(f.read())["latest_checkpoint_result"]
    assert final["metrics"]["step"] == 8 and final["metrics"]["final"]
    files = fs.get_file_info(pafs.FileSelector(f"{BUCKET}/runs/stage1/{final['checkpoint_dir_name']}", recursive=True))
    assert any(f.path.endswith("trainer_state.json") for f in files) and any(f.path.endswith(".pt") for f in files)
    assert (out / "planner" / "planner.json").exists() and not (out / "ray").exists()
    assert json.loads((out / "planner" / "planner.json").read_text())["dataset"] == annotated

    # Every job's run is on the tracking server, with its metrics and artifacts.
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=url)
    experiment = client.get_experiment_by_name("empire")
    found = {r.info.run_name: r for r in client.search_runs([experiment.experiment_id])}
    assert {"build_dataset", "annotate", "plan_cache", "stage1"} <= set(found)
    assert found["build_dataset"].data.metrics["windows_written"] == len(local_windows)
    assert found["annotate"].data.metrics["consistent"] > 0 and found["annotate"].data.params["preset"] == "tiny"
    assert found["plan_cache"].data.metrics["plans_written"] == len(local)
    assert max(m.step for m in client.get_metric_history(found["stage1"].info.run_id, "loss")) == 8
    artifacts = {a.path for a in client.list_artifacts(found["build_dataset"].info.run_id)}
    assert {"manifest.json", "config.yaml"} <= artifacts
    assert any((server_folder / "artifacts").rglob("manifest.json"))  # uploaded to the server's store
    assert not list(tmp_path.rglob("mlflow.db"))  # nothing went to a local store


def test_a_uri_where_a_job_needs_a_folder_is_refused_by_name(tmp_path):
    done = subprocess.run([sys.executable, str(REPO / "jobs" / "stage2.py"), "--dataset", str(tmp_path), "--out",
                           "s3://bucket/runs"], capture_output=True, text=True, timeout=120, cwd=REPO, check=False)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "argument --out: s3://bucket/runs is a URI; this path must be a local or mounted folder" in done.stderr
