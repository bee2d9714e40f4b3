"""A multi-node Ray cluster on one machine: a head and two more nodes, separate `ray start`
processes with one CPU each. The dataset build is submitted with `ray job submit`; it does not
fit one node, so its tasks and actors run on several. Once its first part is written, the third
node's raylet is killed (the node is lost with its workers): the build must finish on the two
nodes left, and its windows must equal the single-node build's (the session's `built_dataset`,
same recordings and preset). Stage I then runs on the two nodes left, on both, and ends with the
weights of the same run on one node."""

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import STAGE1_ARGS, _free_port, job_logs, job_status, ray_cluster, ray_list, submit
from empire.data.schema import load_windows


def _ray(ray_cli, *args, env=None, timeout=180, check=True):
    return subprocess.run([ray_cli, *args], capture_output=True, text=True, timeout=timeout, env=env, check=check)


@pytest.fixture(scope="module")
def three_nodes():
    """(ray CLI, address, env, the doomed node's raylet port) of a three-node cluster; the third
    node carries a `doomed` resource so that the test can find it."""
    port = _free_port()
    # The head declares a node dead after 3 missed health checks 1 s apart (Ray's defaults: 5, 3 s
    # apart, after a 10 s timeout each): the same failure path, sooner.
    health = json.dumps({"health_check_period_ms": 1000, "health_check_timeout_ms": 1000,
                         "health_check_failure_threshold": 3})
    with ray_cluster([1, 1, 1], {0: ["--system-config", health],
                                 2: ["--node-manager-port", str(port), "--resources", '{"doomed": 1}']}) as \
            (ray_cli, address, env):
        nodes = ray_list(address, "nodes")
        assert len([n for n in nodes if n["state"] == "ALIVE"]) == 3, nodes
        yield ray_cli, address, env, port


def _weights(bundle: Path) -> dict:
    from safetensors.numpy import load_file

    return {f"{f.relative_to(bundle)}:{k}": v for f in sorted(bundle.rglob("*.safetensors"))
            for k, v in load_file(f).items()}


def _submit(ray_cli, address, env, script, *args, wait: bool = True):
    """`ray job submit` of a job script; returns the submission id (waiting: once it succeeded)."""
    # No --working-dir: nodes on one machine share Ray's runtime-resources folder, and another
    # node's agent deletes a working_dir package its tasks no longer use, under the driver's
    # feet. Each node has the checkout installed instead, as on a real cluster.
    done = submit((ray_cli, address), script, *args, wait=wait, working_dir=False, env=env, timeout=1200)
    log = done.stdout + done.stderr
    assert done.returncode == 0 and (not wait or "succeeded" in log.lower()), log[-4000:]
    return re.search(r"raysubmit_\w+", log).group(0)


def _job_id(address: str, submission: str) -> str:
    """The Ray job id of a submission (set once its driver runs; its tasks carry it)."""
    return next(j for j in ray_list(address, "jobs") if j.get("submission_id") == submission)["job_id"]


def _nodes_used(address: str, job_id: str) -> set[str]:
    """The nodes on which the job's tasks and actors ran."""
    return {t["node_id"] for t in ray_list(address, "tasks", f"job_id={job_id}") if t.get("node_id")}


def _raylet_pid(node_manager_port: int) -> int:
    """The raylet process of the node started with --node-manager-port (this machine's /proc)."""
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            args = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if args and args[0].endswith(b"raylet") and f"--node_manager_port={node_manager_port}".encode() in args:
            return int(proc.name)
    raise AssertionError(f"no raylet with --node_manager_port={node_manager_port}")


def test_a_build_that_loses_a_node_finishes_and_stage1_runs_on_the_nodes_left(
        tmp_path, stage1_run, three_nodes, synthetic_root, mano_dir, depth_model, built_dataset, annotated_dataset):
    ray_cli, address, env, port = three_nodes
    nodes = ray_list(address, "nodes")
    doomed = next(n["node_id"] for n in nodes if "doomed" in (n.get("resources_total") or {}))
    left = {n["node_id"] for n in nodes} - {doomed}

    # read 0.5 + fit 0.5 + depth 0.5 CPU at once: more than a node's CPU; small parts, so that
    # the first is written while most windows are still to build.
    out = tmp_path / "dataset"
    submission = _submit(ray_cli, address, env, "jobs/build_dataset.py", "--config", "tiny", "--data-root",
                         str(synthetic_root), "--out", str(out), "--mano-dir", str(mano_dir), "--depth-model",
                         str(depth_model), "data.part_windows=2", "data.fit_batch_windows=2",
                         "data.depth_batch_windows=2", wait=False)
    deadline, polls = time.time() + 600, 0
    while not list((out / "parts").glob("*.json")) and time.time() < deadline:
        polls += 1
        if polls % 25 == 0:  # every 5 s: a job that failed is not waited for
            assert job_status(ray_cli, address, submission, 0, env) not in ("FAILED", "STOPPED"), \
                _ray(ray_cli, "job", "logs", "--address", address, submission, env=env, check=False).stdout[-4000:]
        time.sleep(0.2)
    job = next(j for j in ray_list(address, "jobs") if j.get("submission_id") == submission)
    assert job["status"] == "RUNNING", job  # mid-run: windows still to build
    lost_work = [a for a in ray_list(address, "actors", f"job_id={job['job_id']}", "state=ALIVE")
                 if a.get("node_id") == doomed]
    os.kill(_raylet_pid(port), signal.SIGKILL)
    status = job_status(ray_cli, address, submission, max(deadline - time.time(), 60), env)
    logs = job_logs(ray_cli, address, submission)
    assert status == "SUCCEEDED", (status, logs[-4000:])
    used = _nodes_used(address, job["job_id"])
    assert left <= used and (lost_work or doomed in used), "the build did not run on every node"
    state = ""
    for _ in range(60):  # the head marks the node dead after its missed health checks
        state = {n["node_id"]: n["state"] for n in ray_list(address, "nodes")}[doomed]
        if state == "DEAD":
            break
        time.sleep(1)
    assert state == "DEAD"

    columns = ["window_id", "states", "valid", "depth_features", "depth_shape"]
    here = {w["window_id"]: w for w in load_windows(out, columns=columns)}
    single = {w["window_id"]: w for w in load_windows(built_dataset, columns=columns)}
    assert set(here) == set(single) and len(here) > 0
    for window_id, w in here.items():
        np.testing.assert_array_equal(w["valid"], single[window_id]["valid"])
        # The MANO fit runs per batch of windows, and which windows share a batch differs with
        # the placement; a window's fit does not depend on it (tests/test_hands.py).
        np.testing.assert_array_equal(w["states"], single[window_id]["states"])
        np.testing.assert_array_equal(w["depth_features"], single[window_id]["depth_features"])
    counts = json.loads((out / "manifest.json").read_text())["counts"]
    assert counts == json.loads((built_dataset / "manifest.json").read_text())["counts"]

    # Stage I: 2 workers x 1 CPU (STAGE1_ARGS): one on each of the two nodes left. It trains on the
    # session's annotation of the single-node build (`annotated_dataset`), whose windows the build
    # above was just shown to equal bit for bit: annotating them again would run on the session's
    # cluster and show nothing about this one.
    stage1 = tmp_path / "stage1"
    submission = _submit(ray_cli, address, env, "jobs/stage1.py", "--dataset", str(annotated_dataset), "--out",
                         str(stage1), *STAGE1_ARGS)
    assert _nodes_used(address, _job_id(address, submission)) == left
    snapshot = json.loads((stage1 / "ray" / "stage1" / "checkpoint_manager_snapshot.json").read_text())
    assert snapshot["latest_checkpoint_result"]["metrics"]["step"] == 4

    # The single-node run's result: the same weights, bit for bit (each worker's windows follow
    # from the window ids, not from the placement), the same loss and held-out plans.
    single = json.loads((stage1_run / "ray" / "stage1" / "checkpoint_manager_snapshot.json").read_text())
    assert snapshot["latest_checkpoint_result"]["metrics"] == single["latest_checkpoint_result"]["metrics"]
    here, there = _weights(stage1 / "planner"), _weights(stage1_run / "planner")
    assert set(here) == set(there) and len(here) > 10
    for name, value in here.items():
        np.testing.assert_array_equal(value, there[name], err_msg=name)
    assert json.loads((stage1 / "eval.json").read_text())["planner"] == \
        json.loads((stage1_run / "eval.json").read_text())["planner"]
