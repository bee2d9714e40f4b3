"""MLflow with a tracking server: `MLFLOW_TRACKING_URI` names a real `mlflow server` started
here, and the jobs' runs (params, metrics, artifacts) appear in it, not in a local SQLite file."""

import os
import socket
import subprocess
import sys
import time
import urllib.request

import pytest

from conftest import REPO


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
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


def test_jobs_log_to_the_tracking_server(tmp_path, mlflow_server, built_dataset, synthetic_root, mano_dir,
                                         depth_model):
    import mlflow

    url, folder = mlflow_server
    env = {**os.environ, "MLFLOW_TRACKING_URI": url}
    runs = {
        "annotate": [REPO / "jobs" / "annotate.py", "--dataset", built_dataset, "--out", tmp_path / "annotated",
                     f"annotate.sidecar_path={synthetic_root}"],
        "build_dataset": [REPO / "jobs" / "build_dataset.py", "--data-root", synthetic_root, "--out",
                          tmp_path / "dataset", "--mano-dir", mano_dir, "--depth-model", depth_model],
    }
    for name, cmd in runs.items():
        done = subprocess.run([sys.executable, *map(str, cmd)], capture_output=True, text=True, timeout=900, cwd=REPO,
                              env=env, check=False)
        assert done.returncode == 0, done.stderr[-3000:]
    client = mlflow.MlflowClient(tracking_uri=url)
    experiment = client.get_experiment_by_name("empire")
    found = {r.info.run_name: r for r in client.search_runs([experiment.experiment_id])}
    assert set(runs) <= set(found)
    assert found["annotate"].data.metrics["consistent"] > 0 and found["annotate"].data.params["preset"] == "tiny"
    assert found["build_dataset"].data.metrics["windows_written"] > 0
    artifacts = {a.path for a in client.list_artifacts(found["build_dataset"].info.run_id)}
    assert {"manifest.json", "config.yaml"} <= artifacts
    assert any((folder / "artifacts").rglob("manifest.json"))  # uploaded to the server's store
    for out in ("annotated", "dataset"):
        assert not (tmp_path / out / "mlflow.db").exists()  # nothing went to a local store
