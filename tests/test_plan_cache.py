"""The plan cache by `ray job submit` against a real `ray start --head`: every training window
gets the frozen planner's own plan (equal to decoding it directly), a corrupt window is
quarantined with its reason, a rerun is a no-op, and another planner is refused."""

import json
import subprocess

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from conftest import REPO, kill_after_first_part, run_job, submit, windows_in_parts
from empire.data.plan_cache import INPUT_COLUMNS, load_plans
from empire.data.plan_cache import PlanStage
from empire.data.schema import load_windows


SMALL = ["plan_cache.part_windows=2", "plan_cache.batch_size=1"]  # parts one by one, shard after shard


def _submit(cluster, dataset, bundle, out):
    return submit(cluster, "jobs/plan_cache.py", "--config", "tiny", "--dataset", str(dataset), "--planner",
                  str(bundle), "--out", str(out), *SMALL)


def test_a_killed_plan_cache_resumes_under_ray_job_submit_with_the_planners_own_plans(
        tmp_path, ray_head, planner_bundle, plan_cache, dataset_with_a_corrupt_window):
    """Killed after its first part (a driver on the session's cluster), then resumed by `ray job
    submit`: the rerun plans exactly the windows no finished part holds, every window once, each
    with the frozen planner's own plan; the corrupt window is quarantined with its reason."""
    import re
    import sys

    dataset, corrupt_id = dataset_with_a_corrupt_window
    out = tmp_path / "plans"
    before = kill_after_first_part([sys.executable, str(REPO / "jobs" / "plan_cache.py"), "--config", "tiny",
                                    "--dataset", str(dataset), "--planner", str(planner_bundle), "--out", str(out),
                                    *SMALL], out, "manifest.json")
    done_before = windows_in_parts(before, quarantined=True)
    done = _submit(ray_head, dataset, planner_bundle, out)
    log = done.stdout + done.stderr
    assert done.returncode == 0 and "succeeded" in log.lower(), log[-4000:]
    # The rerun plans exactly the windows that no finished part holds, and keeps those parts.
    planned = sum(int(n) + int(q) for n, q in re.findall(r"written: (\d+) plans, (\d+) quarantined", log))
    manifest = json.loads((out / "manifest.json").read_text())
    assert planned + done_before == manifest["counts"]["windows_in"] and planned > 0
    assert {p: p.stat().st_mtime_ns for p in before} == before
    ids = [p["window_id"] for p in load_plans(out, hidden=False)]
    assert len(ids) == len(set(ids)) == manifest["counts"]["plans_written"]
    # Every window once, with the plan an uninterrupted run (8 windows a batch) cached for it.
    whole = {p["window_id"]: p["plan"] for p in load_plans(plan_cache, hidden=False)}
    assert {p["window_id"]: p["plan"] for p in load_plans(out, hidden=False)} == \
        {w: plan for w, plan in whole.items() if w != corrupt_id}

    counts = manifest["counts"]
    windows = list(load_windows(dataset, split="part1", columns=INPUT_COLUMNS))
    assert counts["windows_in"] == len(windows) == counts["plans_written"] + counts["windows_quarantined"]
    assert [q["window_id"] for q in manifest["quarantined"]] == [corrupt_id]
    assert "image" in manifest["quarantined"][0]["reason"].lower()
    assert set(counts["plans_by_split"]) == {"part1"}  # the training split only (data.train_splits)

    # Each cached plan is what the frozen planner decodes for that window, with its H_plan.
    cached = {p["window_id"]: p for p in load_plans(out)}
    assert corrupt_id not in cached and len(cached) == counts["plans_written"]
    stage = PlanStage(str(planner_bundle), keep_hidden=True)
    good = [w for w in windows if w["window_id"] != corrupt_id]
    for start in range(0, len(good), 8):
        for expected in stage.predict(good[start:start + 8]):
            plan = cached[expected["window_id"]]
            assert plan["plan"] == expected["plan"] and plan["closed"] == expected["closed"]
            np.testing.assert_array_equal(plan["token_ids"], expected["token_ids"])
            assert plan["hidden"].shape == (len(plan["token_ids"]), stage.planner.cfg.text_hidden_size)
            np.testing.assert_allclose(plan["hidden"].astype(np.float32), expected["hidden"].astype(np.float32),
                                       rtol=1e-2, atol=1e-2)

    # A rerun finds every shard cached and rewrites nothing. (In this process: with nothing to
    # plan the job starts no Ray, conftest.run_job; the resumption above was `ray job submit`.)
    files = {p: p.stat().st_mtime_ns for p in (out / "plans").rglob("*.parquet")}
    again = run_job("plan_cache.py", "--config", "tiny", "--dataset", str(dataset), "--planner", str(planner_bundle),
                    "--out", str(out), *SMALL)
    assert again.returncode == 0 and not again.ray, again.stderr[-3000:]
    assert re.search(r"0 window shards to cache, (\d+) already cached \(of \1\)", again.stderr), again.stderr[-3000:]
    assert {p: p.stat().st_mtime_ns for p in (out / "plans").rglob("*.parquet")} == files

    # Plans of another planner are never mixed into this cache.
    from empire.models.planner import Planner

    planner, processor, statistics = Planner.from_pretrained(planner_bundle)
    with torch.no_grad():
        planner.fov_encoder.mlp[0].weight.add_(1.0)
    other = planner.save_pretrained(tmp_path / "other", processor, statistics)
    # (In this process: a refusal at the job's checks starts no work, conftest.run_job.)
    refused = run_job("plan_cache.py", "--config", "tiny", "--dataset", str(dataset), "--planner", str(other),
                      "--out", str(out))
    assert refused.returncode == 2 and "use a new --out" in refused.stderr and "Traceback" not in refused.stderr


def test_plan_stage_quarantines_only_the_bad_rows(planner_bundle, annotated_dataset):
    from empire.data.plan_cache import STAGE_SCHEMA

    table = pq.read_table(sorted((annotated_dataset / "windows" / "part1").glob("*.parquet"))[0], columns=INPUT_COLUMNS)
    depth = table.column("depth_features").to_pylist()
    depth[1] = depth[1][:-3]  # depth tokens of the wrong size
    table = table.set_column(table.schema.get_field_index("depth_features"), "depth_features",
                             pa.array(depth, table.schema.field("depth_features").type))
    out = PlanStage(str(planner_bundle))(table)
    assert out.schema.equals(STAGE_SCHEMA, check_metadata=False) and out.num_rows == table.num_rows
    errors = out.column("error").to_pylist()
    assert errors[1] and all(not e for i, e in enumerate(errors) if i != 1)
    assert out.column("window_id").to_pylist() == table.column("window_id").to_pylist()


def test_a_relative_path_under_ray_job_submit_is_refused(tmp_path, ray_head, planner_bundle, annotated_dataset):
    """Under `ray job submit --working-dir .` a job runs in Ray's temporary copy of the checkout:
    a relative --out would be written there and lost, a relative input looked for there. Every
    relative path is named in one line before any work; nothing is written (the absolute paths of
    the test above work)."""
    import os

    ray_cli, address = ray_head
    relative_dataset = os.path.relpath(annotated_dataset, REPO)
    cmd = [ray_cli, "job", "submit", "--address", address, "--working-dir", str(REPO), "--",
           "python", "jobs/plan_cache.py", "--config", "tiny", "--dataset", relative_dataset,
           "--planner", str(planner_bundle), "--out", "runs/plan-cache-rel"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO, check=False)
    log = done.stdout + done.stderr
    assert done.returncode != 0, log[-3000:]
    lines = {line for line in log.splitlines() if line.startswith("jobs/plan_cache.py:")}  # streamed, then in the status
    assert len(lines) == 1 and "Traceback" not in log, log[-3000:]
    lines = sorted(lines)
    assert f"--out runs/plan-cache-rel, --dataset {relative_dataset} are relative" in lines[0]
    assert "Ray's uploaded copy of the working directory" in lines[0] and "_ray_pkg_" in lines[0]
    assert "absolute paths on storage every node sees" in lines[0] and "s3://" in lines[0]
    assert not (REPO / "runs" / "plan-cache-rel").exists()
