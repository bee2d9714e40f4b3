"""A user's first hour: each mistake ends within seconds, exit 2, one line on stderr naming the
input or resource and the fix, no traceback; resources the cluster lacks are refused before any
work instead of waiting forever."""

import subprocess
import sys
import time

import pytest

from conftest import REPO, STAGE1_ARGS


def _job(script: str, *args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    started = time.monotonic()
    done = subprocess.run([sys.executable, str(REPO / "jobs" / script), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)
    done.seconds = time.monotonic() - started
    return done


def _refused(done: subprocess.CompletedProcess, script: str, *needles: str) -> str:
    assert done.returncode == 2, done.stdout[-2000:] + done.stderr[-3000:]
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    lines = [line for line in done.stderr.splitlines() if line.startswith(f"jobs/{script}:")]
    assert len(lines) == 1, done.stderr[-3000:]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def test_an_empty_data_root_is_an_error_naming_the_layout(tmp_path):
    (tmp_path / "empty").mkdir()
    for script in ("build_dataset.py", "demo.py"):
        args = ["--data-root", str(tmp_path / "empty"), "--out", str(tmp_path / script)]
        if script == "build_dataset.py":
            args += ["--mano-dir", str(tmp_path), "--depth-model", str(tmp_path)]
        done = _job(script, *args)
        _refused(done, script, str(tmp_path / "empty"), "holds no recordings", "<index>.hdf5")
        assert done.seconds < 60
    done = _job("build_dataset.py", "--data-root", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o"),
                "--mano-dir", str(tmp_path), "--depth-model", str(tmp_path))
    _refused(done, "build_dataset.py", "does not exist")


def test_the_dataset_build_refuses_pools_the_machine_cannot_hold(tmp_path, synthetic_root, mano_dir, depth_model):
    """The paper's pools (2 fit + 1 depth actors + reads, 1 CPU each) on this 2-core machine:
    refused at once with the numbers and overrides that fit, not `pending: 1 CPU` forever."""
    done = _job("build_dataset.py", "--config", "paper", "--data-root", str(synthetic_root), "--out", str(tmp_path),
                "--mano-dir", str(mano_dir), "--depth-model", str(depth_model))
    line = _refused(done, "build_dataset.py", "the MANO fit pool 2 x (1 CPU)", "the cluster has 2 CPU",
                    "data.cpus_per_actor=0.5")
    assert "EMPIRE_WAIT_FOR_RESOURCES=1" in line
    assert not (tmp_path / "windows").exists()  # nothing was built


def test_training_refuses_gpus_the_cluster_lacks(tmp_path, annotated_dataset):
    done = _job("stage1.py", "--dataset", str(annotated_dataset), "--out", str(tmp_path),
                "stage1.resources.workers=8", "stage1.resources.gpus=1")
    _refused(done, "stage1.py", "stage1.resources asks 1 GPU per worker", "stage1.resources.gpus=0")
    done = _job("stage1.py", "--dataset", str(annotated_dataset), "--out", str(tmp_path / "b"),
                "stage1.resources.workers=4", "stage1.resources.cpus=1")
    _refused(done, "stage1.py", "4 x (1 CPU)", "stage1.resources.workers=2")  # tiny: no data stream (cache_shard)


def test_stage1_names_an_unannotated_dataset_and_the_splits_it_found(tmp_path, built_dataset, annotated_dataset):
    done = _job("stage1.py", "--dataset", str(built_dataset), "--out", str(tmp_path / "a"))
    _refused(done, "stage1.py", "have no plans (not annotated)", "jobs/annotate.py")
    done = _job("stage1.py", "--dataset", str(annotated_dataset), "--out", str(tmp_path / "b"), "data.train_splits=[part9]")
    _refused(done, "stage1.py", "splits found: ['part1']", "data.train_splits=[part1]")


@pytest.mark.parametrize("script", ["stage1.py", "plan_cache.py", "build_dataset.py", "demo.py"])
def test_a_config_mistake_is_one_line(tmp_path, script):
    args = {"stage1.py": ["--dataset", str(tmp_path), "--out", str(tmp_path / "o")],
            "plan_cache.py": ["--dataset", str(tmp_path), "--planner", str(tmp_path), "--out", str(tmp_path / "o")],
            "build_dataset.py": ["--data-root", str(tmp_path), "--out", str(tmp_path / "o"), "--mano-dir", "m",
                                 "--depth-model", "d"],
            "demo.py": ["--out", str(tmp_path / "o")]}[script]
    _refused(_job(script, "--config", "papr", *args), script, "unknown preset 'papr'", "did you mean 'paper'")
    _refused(_job(script, *args, "stage1.lr=fast"), script, "stage1.lr", "expected a number")


def test_a_finished_run_rerun_with_other_settings_says_so(annotated_dataset, stage1_run):
    """A finished Stage I is not trained again; asked for more steps it says so instead of
    "already finished" and exit 0, and leaves the run's files as they were."""
    args = ["--dataset", str(annotated_dataset), "--out", str(stage1_run), *STAGE1_ARGS]
    files = {p: p.stat().st_mtime_ns for p in stage1_run.rglob("*") if p.is_file()}
    again = _job("stage1.py", *args, timeout=300)
    assert again.returncode == 0 and "Stage I already finished" in again.stderr
    _refused(_job("stage1.py", *args, "stage1.max_steps=5"), "stage1.py", "stage1.max_steps=4 -> 5", "use a new --out")
    assert {p: p.stat().st_mtime_ns for p in stage1_run.rglob("*") if p.is_file()} == files


def test_missing_model_paths_are_named_before_any_work(tmp_path, synthetic_root, mano_dir, depth_model):
    done = _job("build_dataset.py", "--data-root", str(synthetic_root), "--out", str(tmp_path / "a"),
                "--mano-dir", str(mano_dir), "--depth-model", str(tmp_path / "no-such-encoder"))
    _refused(done, "build_dataset.py", "--depth-model", "no-such-encoder does not exist", "hub id")
    assert done.seconds < 60
    done = _job("build_dataset.py", "--data-root", str(synthetic_root), "--out", str(tmp_path / "b"),
                "--mano-dir", str(tmp_path), "--depth-model", str(depth_model))
    _refused(done, "build_dataset.py", "--mano-dir", "MANO_")


def test_load_plans_says_which_splits_it_holds(plan_cache):
    from empire.data.plan_cache import load_plans

    rows = list(load_plans(plan_cache, hidden=False))
    assert rows and all(r["hidden"] is None for r in rows)  # the key is there, as docs/PLAN_CACHE.md says
    assert all(r["hidden"] is not None for r in load_plans(plan_cache, split="part1"))
    with pytest.raises(FileNotFoundError, match=r"no cached plans of split 'part9' .*splits cached: \['part1'"):
        list(load_plans(plan_cache, split="part9"))


def test_fingerprints_follow_the_content_not_the_name(tmp_path, mano_dir):
    import shutil

    from empire.provenance import asset, fingerprint, mano_asset

    folder = tmp_path / "encoder"
    folder.mkdir()
    (folder / "config.json").write_text("{}")
    (folder / "model.safetensors").write_bytes(b"\0" * 100)
    before = fingerprint(folder)
    assert len(before) == 16 and asset(folder) == {"path": str(folder.resolve()), "fingerprint": before}
    (folder / "model.safetensors").write_bytes(b"\0" * 99 + b"\1")  # same size, other weights
    assert fingerprint(folder) != before
    # A hub id that is not in the local cache keeps its id and has no fingerprint (no network).
    assert asset("no-such-org/no-such-model") == {"path": "no-such-org/no-such-model", "fingerprint": None}
    # MANO: only the two hand files count, wherever the folder lives.
    copy = tmp_path / "mano"
    shutil.copytree(mano_dir, copy)
    (copy / "README.txt").write_text("licence")
    assert mano_asset(copy)["fingerprint"] == mano_asset(mano_dir)["fingerprint"]


def test_audit_names_a_missing_input(tmp_path):
    missing = tmp_path / "nothing"
    done = _job("audit.py", "sample", "--annotated", str(missing), "--data-root", str(tmp_path), "--out",
                str(tmp_path / "audit"), "data.train_splits=[part1]")
    _refused(done, "audit.py", f"--annotated {missing} does not exist", "jobs/annotate.py")
    done = _job("audit.py", "score", "--sheet", str(missing / "sheet.csv"))
    _refused(done, "audit.py", "does not exist", "jobs/audit.py sample")
