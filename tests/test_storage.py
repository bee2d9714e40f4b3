"""Storage beyond the local disk: Ray Train's checkpoints in an S3-compatible object store (a
real moto server on loopback, reached through pyarrow's S3 filesystem as Ray Train reaches
it). Stage I writes its checkpoints to the bucket, is killed after the first, and a rerun
resumes from the checkpoint in the bucket."""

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


def test_stage1_checkpoints_live_in_the_bucket_and_a_killed_run_resumes_from_it(tmp_path, s3, annotated_dataset):
    import signal
    import time

    import pyarrow.fs as pafs

    endpoint, fs = s3
    storage = f"s3://{BUCKET}/runs?endpoint_override={endpoint}&scheme=http"
    out = tmp_path / "stage1"
    cmd = [sys.executable, str(REPO / "jobs" / "stage1.py"), "--config", "tiny", "--dataset", str(annotated_dataset),
           "--out", str(out), f"train.storage_path={storage}", "stage1.max_steps=8", "stage1.checkpoint_every_steps=2",
           "stage1.eval_every_steps=0", "stage1.final_eval_windows=2", "data.test_splits=[part1]"]
    env = {**os.environ, **CREDENTIALS}
    env.pop("MLFLOW_TRACKING_URI", None)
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

    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=900, check=False)
    log = done.stdout + done.stderr
    assert done.returncode == 0, log[-4000:]
    resumed = re.findall(r"resumed from \S+ at step (\d+)", log)
    assert resumed and int(resumed[0]) >= interrupted, log[-4000:]
    with fs.open_input_stream(snapshot) as f:
        final = json.loads(f.read())["latest_checkpoint_result"]
    assert final["metrics"]["step"] == 8 and final["metrics"]["final"]
    files = fs.get_file_info(pafs.FileSelector(f"{BUCKET}/runs/stage1/{final['checkpoint_dir_name']}", recursive=True))
    assert any(f.path.endswith("trainer_state.json") for f in files) and any(f.path.endswith(".pt") for f in files)
    assert (out / "planner" / "planner.json").exists() and not (out / "ray").exists()
