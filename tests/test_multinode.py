"""A multi-node Ray cluster on one machine: a head and a second node, separate `ray start`
processes with one CPU each. The dataset build and Stage I are submitted with `ray job submit`;
neither fits one node, so their tasks and actors run on both, and the build's windows equal
the single-node build's (the session's `built_dataset`, same recordings and preset)."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO, ray_cluster
from empire.data.schema import load_windows


def _ray(ray_cli, *args, env=None, timeout=180, check=True):
    return subprocess.run([ray_cli, *args], capture_output=True, text=True, timeout=timeout, env=env, check=check)


@pytest.fixture(scope="module")
def two_nodes():
    with ray_cluster([1, 1]) as (ray_cli, address, env):
        nodes = json.loads(_ray(ray_cli, "list", "nodes", "--address", address, "--format", "json", env=env).stdout)
        assert len([n for n in nodes if n["state"] == "ALIVE"]) == 2, nodes
        yield ray_cli, address, env, {n["node_id"] for n in nodes}


def _submit(ray_cli, address, env, script, *args) -> str:
    """Submits and waits; returns the job's Ray job id (its tasks carry it)."""
    # No --working-dir: two nodes on one machine share Ray's runtime-resources folder, and the
    # second node's agent deletes a working_dir package its tasks no longer use, under the
    # driver's feet. Each node has the checkout installed instead, as on a real cluster.
    done = _ray(ray_cli, "job", "submit", "--address", address, "--", "python", str(REPO / script), *args,
                env=env, timeout=1200, check=False)
    assert done.returncode == 0 and "succeeded" in (done.stdout + done.stderr).lower(), done.stdout[-4000:]
    submission = re.search(r"raysubmit_\w+", done.stdout + done.stderr).group(0)
    jobs = json.loads(_ray(ray_cli, "list", "jobs", "--address", address, "--format", "json", "--detail",
                           env=env).stdout)
    return next(j["job_id"] for j in jobs if j.get("submission_id") == submission)


def _nodes_used(ray_cli, address, env, job_id: str) -> set[str]:
    """The nodes on which the job's tasks and actors ran."""
    tasks = json.loads(_ray(ray_cli, "list", "tasks", "--address", address, "--format", "json", "--detail",
                            "--limit", "10000", "--filter", f"job_id={job_id}", env=env).stdout)
    return {t["node_id"] for t in tasks if t.get("node_id")}


def test_the_build_and_stage1_run_on_both_nodes(tmp_path, two_nodes, synthetic_root, mano_dir, depth_model,
                                                built_dataset):
    ray_cli, address, env, node_ids = two_nodes
    out = tmp_path / "dataset"
    # read 0.5 + fit 0.5 + depth 0.5 CPU at once: more than one node's CPU.
    job = _submit(ray_cli, address, env, "jobs/build_dataset.py", "--config", "tiny", "--data-root", str(synthetic_root),
            "--out", str(out), "--mano-dir", str(mano_dir), "--depth-model", str(depth_model))
    assert _nodes_used(ray_cli, address, env, job) == node_ids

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

    # Stage I: 2 workers x 0.5 CPU and the 1-CPU Parquet stream: the whole two-node cluster.
    annotated = tmp_path / "annotated"
    done = subprocess.run([sys.executable, str(REPO / "jobs" / "annotate.py"), "--dataset", str(out), "--out",
                           str(annotated), f"annotate.sidecar_path={synthetic_root}"], capture_output=True, text=True,
                          timeout=600, cwd=REPO, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    stage1 = tmp_path / "stage1"
    job = _submit(ray_cli, address, env, "jobs/stage1.py", "--config", "tiny", "--dataset", str(annotated), "--out",
            str(stage1), "stage1.max_steps=4", "stage1.checkpoint_every_steps=4", "stage1.eval_every_steps=0",
            "stage1.final_eval_windows=2")
    assert _nodes_used(ray_cli, address, env, job) == node_ids
    snapshot = json.loads((stage1 / "ray" / "stage1" / "checkpoint_manager_snapshot.json").read_text())
    assert snapshot["latest_checkpoint_result"]["metrics"]["step"] == 4
    assert (stage1 / "planner" / "planner.json").exists()
