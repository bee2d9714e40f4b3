"""A user's first hour: each mistake ends within seconds, exit 2, one line on stderr naming the
input or resource and the fix, no traceback; resources the cluster lacks are refused before any
work instead of waiting forever."""

import os
import subprocess
import sys
import time

import pytest

from conftest import REPO, STAGE1_ARGS, jobs_in_one_process, run_job


def _job(script: str, *args: str, process: bool = False) -> subprocess.CompletedProcess:
    """The job as a user runs it: a subprocess where `process` is set, else its `main` in this
    process (`conftest.run_job`: the same stderr and exit status, seconds sooner). (The jobs
    that need an environment variable read at import run in the `offline` fixture's process.)"""
    if not process:
        return run_job(script, *args)
    started = time.monotonic()
    done = subprocess.run([sys.executable, str(REPO / "jobs" / script), *args], capture_output=True, text=True,
                          timeout=180, cwd=REPO)
    done.seconds = time.monotonic() - started
    return done


def _refused(done: subprocess.CompletedProcess, script: str, *needles: str, count: int = 1) -> str:
    """Refused at its checks: exit 2, no traceback, `count` lines (one per shortfall: every input
    a test leaves wrong is named at once), the first holding the needles."""
    assert done.returncode == 2, done.stdout[-2000:] + done.stderr[-3000:]
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    lines = [line for line in done.stderr.splitlines() if line.startswith(f"jobs/{script}:")]
    assert len(lines) == count, done.stderr[-3000:]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def test_an_empty_data_root_is_an_error_naming_the_layout(tmp_path, mano_dir, depth_model):
    (tmp_path / "empty").mkdir()
    for script in ("build_dataset.py", "demo.py"):
        args = ["--data-root", str(tmp_path / "empty"), "--out", str(tmp_path / script)]
        if script == "build_dataset.py":
            args += ["--mano-dir", str(mano_dir), "--depth-model", str(depth_model)]
        done = _job(script, *args)
        _refused(done, script, str(tmp_path / "empty"), "holds no recordings", "<index>.hdf5")
        assert done.seconds < 60
        assert not (tmp_path / script).exists()  # refused at its checks: no folder left behind
    done = _job("build_dataset.py", "--data-root", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o"),
                "--mano-dir", str(mano_dir), "--depth-model", str(depth_model))
    _refused(done, "build_dataset.py", "does not exist")
    # Every input that is wrong, at once: one line each.
    done = _job("build_dataset.py", "--data-root", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o"),
                "--mano-dir", str(tmp_path / "empty"), "--depth-model", str(tmp_path / "no-encoder"))
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr[-3000:]
    lines = [line for line in done.stderr.splitlines() if line.startswith("jobs/build_dataset.py:")]
    assert len(lines) == 3 and "nowhere does not exist" in lines[0], lines
    assert "--depth-model" in lines[1] and "--mano-dir" in lines[2], lines
    assert not (tmp_path / "o").exists()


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
    """Every shortfall at once, one line each, then one command line that fits (not one per rerun);
    nothing is written into --out, not even its folder."""
    done = _job("stage1.py", "--dataset", str(annotated_dataset), "--out", str(tmp_path / "a"),
                "stage1.resources.workers=8", "stage1.resources.gpus=1")
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr[-3000:]
    lines = [line for line in done.stderr.splitlines() if line.startswith("jobs/stage1.py:")]
    assert len(lines) == 3, done.stderr[-3000:]
    assert "stage1.resources asks 1 GPU per worker" in lines[0] and "stage1.resources.gpus=0" in lines[0]
    assert "with that, it asks stage1.resources 8 x (0.5 CPU)" in lines[1] and "stage1.resources.workers=4" in lines[1]
    assert lines[2].endswith("(or set EMPIRE_WAIT_FOR_RESOURCES=1 where the cluster autoscales)")
    command = lines[2].split("all of these at once: ", 1)[1].split(" (or set")[0]
    assert command.startswith("python ") and command.endswith("stage1.resources.gpus=0 stage1.resources.workers=4")
    assert "stage1.resources.workers=8" not in command and str(annotated_dataset) in command
    assert not (tmp_path / "a").exists()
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
    if script == "stage1.py":  # and as a process: one line, exit 2, whatever its imports do
        _refused(_job(script, "--config", "papr", *args, process=True), script, "unknown preset 'papr'")
    _refused(_job(script, *args, "stage1.lr=fast"), script, "stage1.lr", "expected a number")


def test_a_finished_run_rerun_with_other_settings_says_so(annotated_dataset, stage1_run):
    """A finished Stage I is not trained again; asked for more steps it says so instead of
    "already finished" and exit 0, and leaves the run's files as they were."""
    import ray

    args = ["--dataset", str(annotated_dataset), "--out", str(stage1_run), *STAGE1_ARGS]
    files = {p: p.stat().st_mtime_ns for p in stage1_run.rglob("*") if p.is_file()}
    again = _job("stage1.py", *args)  # in this process: a finished run joins no cluster
    assert again.returncode == 0 and "Stage I already finished" in again.stderr, again.stderr[-3000:]
    assert not again.ray and not ray.is_initialized()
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


def test_audit_score_names_the_unfilled_cells(tmp_path):
    """A sheet as `jobs/audit.py sample` writes it, scored before it is filled (and half filled):
    one line naming each case, its window and the empty or invalid columns, no traceback."""
    import csv

    from empire.annotate.audit import CRITERIA, write_sheet

    sheet = tmp_path / "sheet.csv"
    write_sheet(sheet, [("001", {"window_id": "part1/t/0:0", "split": "part1"}),
                        ("002", {"window_id": "part1/t/1:150", "split": "part1"})])
    done = _job("audit.py", "score", "--sheet", str(sheet))
    _refused(done, "audit.py", "2 of 2 cases are not scored (12 cells)",
             "every criterion empty in case 001 (window part1/t/0:0), case 002 (window part1/t/1:150)",
             "with an integer 1-5")
    assert done.seconds < 60
    rows = list(csv.DictReader(open(sheet)))
    rows[0].update({c: "4" for c in CRITERIA})
    rows[1].update({c: "5" for c in CRITERIA}, plan_coverage="", caption_grounding="6")
    with open(sheet, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    line = _refused(_job("audit.py", "score", "--sheet", str(sheet)), "audit.py", "1 of 2 cases are not scored (2 cells)",
                    "case 002 has caption_grounding='6', plan_coverage='' (window part1/t/1:150)")
    assert "case 001" not in line
    assert not (tmp_path / "report.json").exists()


def test_device_check_refuses_a_paper_scale_cpu_run(tmp_path):
    """Without an accelerator the paper-scale check is refused in seconds (it was OOM-killed at
    23.5 GB after minutes), naming `--config tiny` and `--allow-cpu`."""
    started = time.monotonic()
    done = subprocess.run([sys.executable, str(REPO / "benchmarks" / "device_check.py")], capture_output=True,
                          text=True, timeout=120, cwd=REPO, env={**os.environ, "CUDA_VISIBLE_DEVICES": ""})
    assert time.monotonic() - started < 30
    assert done.returncode == 2, done.stdout[-2000:] + done.stderr[-3000:]
    assert "Traceback" not in done.stderr and done.stdout == ""
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("benchmarks/device_check.py: no GPU"), done.stderr
    for needle in ("preset paper is paper-scale", "--config tiny", "--allow-cpu"):
        assert needle in lines[0], lines[0]


# --------------------------------------------------------------------------- models that are not here
PAPER_DEPTH, PAPER_BASE = "depth-anything/DA3METRIC-LARGE", "google/paligemma2-3b-mix-224"


def _offline(tmp_path) -> dict:
    """No hub, and an empty Hugging Face cache (a model cached on this machine changes nothing)."""
    return {"HF_HUB_OFFLINE": "1", "HF_HUB_CACHE": str(tmp_path / "hf-cache")}


@pytest.fixture(scope="module")
def offline(tmp_path_factory, sample_root, mano_dir):
    """The jobs below as a user runs them with no hub: one process started with HF_HUB_OFFLINE
    (huggingface_hub reads it at import) runs each job's `main` in turn
    (conftest.jobs_in_one_process). -> {name: (folder, result)}."""
    tmp_path = tmp_path_factory.mktemp("offline")
    missing = str(tmp_path / "nothing")
    stage1 = ["--config", "tiny", "--dataset", str(tmp_path / "annotated"), "--out", str(tmp_path / "run")]
    calls = {
        "build": ("build_dataset.py", ["--config", "tiny", "--data-root", str(sample_root), "--out",
                                       str(tmp_path / "x"), "--mano-dir", str(mano_dir), "--depth-model", PAPER_DEPTH]),
        "stage1 planner.pretrained": ("stage1.py", [*stage1, f"planner.pretrained={PAPER_BASE}"]),
        "stage1 --base": ("stage1.py", [*stage1, "--base", PAPER_BASE]),
        "annotate": ("annotate.py", ["--config", "tiny", "--dataset", missing, "--out", str(tmp_path / "a"),
                                     "annotate.backend=transformers"]),
        "evaluate": ("evaluate.py", ["--config", "tiny", "--dataset", missing, "--planner", missing, "--actor", missing,
                                     "--mano-dir", missing, "--out", str(tmp_path / "e"), "--depth-model", PAPER_DEPTH]),
    }
    jobs = jobs_in_one_process(calls, env={**os.environ, **_offline(tmp_path)}, timeout=300, stop_at_failure=False)
    return {name: (tmp_path, done) for name, done in jobs.items()}


def test_the_readme_build_with_a_hub_depth_model_offline_is_one_line(offline):
    """The README's build command with the paper's depth encoder, not cached and no hub: one line
    naming --depth-model, the id and the download command, before Ray starts."""
    from empire.hub import download_command

    tmp_path, done = offline["build"]
    _refused(done, "build_dataset.py", f"--depth-model {PAPER_DEPTH} is not a local folder nor in the local Hugging "
             "Face cache", "HF_HUB_OFFLINE is set", download_command(PAPER_DEPTH), "pass DIR, or pass a local folder")
    assert done.seconds < 60 and not done.ray and "Started a local Ray instance" not in done.process_log
    assert not (tmp_path / "x" / "windows").exists()


def test_stage1_names_a_paper_base_that_is_not_here(offline):
    """The paper preset's PaliGemma-2 base, from the config or --base, offline: one line naming
    the argument and the id, beside the line for the dataset that is not there either."""
    from empire.hub import download_command

    for name, argument in (("stage1 planner.pretrained", "planner.pretrained"), ("stage1 --base", "--base")):
        tmp_path, done = offline[name]
        _refused(done, "stage1.py", f"{argument} {PAPER_BASE} is not a local folder nor in the local Hugging Face cache",
                 download_command(PAPER_BASE), count=2)
        assert done.seconds < 60 and not done.ray
    assert not (tmp_path / "run" / "config.yaml").exists()


def test_annotation_and_evaluation_models_that_are_not_here_are_one_line(offline):
    """The transformers annotation backend's paper models and the evaluation's --depth-model,
    offline: one line each, before any dataset is read or Ray starts."""
    _, done = offline["annotate"]
    _refused(done, "annotate.py", "annotate.caption_model Qwen/Qwen2.5-VL-7B-Instruct is not a local folder nor in "
             "the local Hugging Face cache", "download Qwen/Qwen2.5-VL-7B-Instruct --local-dir DIR")
    assert not done.ray
    _, done = offline["evaluate"]
    # ... beside the bundles, the MANO folder and the windows, none of which is there: 5 lines.
    _refused(done, "evaluate.py", f"--depth-model {PAPER_DEPTH} is not a local folder", f"download {PAPER_DEPTH}",
             count=5)
    assert not done.ray


def test_a_folder_that_is_not_a_model_is_named(tmp_path, sample_root, mano_dir):
    """An empty folder as the depth encoder, the Stage I base or the single-stage baseline's base."""
    empty = tmp_path / "empty"
    empty.mkdir()
    done = _job("build_dataset.py", "--config", "tiny", "--data-root", str(sample_root), "--out", str(tmp_path / "x"),
                "--mano-dir", str(mano_dir), "--depth-model", str(empty))
    _refused(done, "build_dataset.py", f"--depth-model {empty} is not a model folder (no config.json)",
             f"download {PAPER_DEPTH} --local-dir DIR")
    assert done.seconds < 60
    done = _job("stage1.py", "--config", "tiny", "--dataset", str(tmp_path), "--out", str(tmp_path / "s1"),
                "--base", str(empty))
    _refused(done, "stage1.py", f"--base {empty} is not a model folder (no config.json)", count=2)  # + no windows
    done = _job("stage2.py", "--config", "tiny", "--dataset", str(tmp_path), "--out", str(tmp_path / "s2"),
                "--base", str(empty), "stage2.condition=prefix", "stage2.planner=trainable")
    _refused(done, "stage2.py", f"--base {empty} is not a model folder (no config.json)", count=2)  # + no windows


def test_hub_errors_become_one_user_error(tmp_path, monkeypatch):
    """empire.hub's translation of what huggingface_hub and transformers raise, as they raise it
    (transformers re-raises the hub's error as an OSError `from` it)."""
    from types import SimpleNamespace

    from huggingface_hub.errors import (
        GatedRepoError,
        LocalEntryNotFoundError,
        OfflineModeIsEnabled,
        RepositoryNotFoundError,
    )

    from empire.errors import UserError
    from empire.hub import download_command, load_error, model_load

    def response(status):
        return SimpleNamespace(status_code=status, headers={}, request=None)

    def wrapped(error):  # transformers: `raise OSError(...) from e`
        try:
            raise OSError("We couldn't connect to 'https://huggingface.co' to load the files") from error
        except OSError as e:
            return e

    repo = "org/model"
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    cases = {
        "gated": (GatedRepoError("401 Client Error. Cannot access gated repo", response=response(401)),
                  ["is a gated repository", "https://huggingface.co/org/model", "HF_TOKEN"]),
        "missing": (RepositoryNotFoundError("404 Client Error. Repository Not Found", response=response(404)),
                    ["is not a local folder nor a repository on the Hugging Face hub", "check the id"]),
        "offline": (OfflineModeIsEnabled("offline mode is enabled"), ["the hub cannot be reached", "HF_HUB_OFFLINE is set"]),
        "not cached": (LocalEntryNotFoundError("cannot find the requested files in the local cache"),
                       ["not a local folder nor in the local Hugging Face cache", "the hub cannot be reached"]),
    }
    for name, (error, needles) in cases.items():
        for raised in (error, wrapped(error)):
            translated = load_error("--base", repo, raised)
            assert isinstance(translated, UserError), name
            message = str(translated)
            assert message.startswith(f"--base {repo} ") and "\n" not in message, message
            for needle in needles + ([download_command(repo)] if name != "missing" else []):
                assert needle in message, (name, message)
    with pytest.raises(UserError, match=r"^annotate\.caption_model org/model is a gated repository"):
        with model_load("annotate.caption_model", repo):
            raise wrapped(cases["gated"][0])
    # A local folder without config.json: "not a model folder", whatever the loader raised.
    for raised in (OSError("Error no file named model.safetensors found in directory"),
                   ValueError("Unrecognized model in the folder")):
        with pytest.raises(UserError, match="is not a model folder \\(no config.json\\)"):
            with model_load("--depth-model", tmp_path):
                raise raised
    # Anything else is not about the model being here: it keeps its type (and traceback).
    (tmp_path / "config.json").write_text("{}")
    for raised in (RuntimeError("a bug"), ValueError("takes 224 px images")):
        with pytest.raises(type(raised)) as info:
            with model_load("--base", tmp_path):
                raise raised
        assert info.value is raised
    assert load_error("--base", repo, KeyError("x")) is None


@pytest.mark.parametrize("script,args", [
    ("stage1.py", ["--dataset", "{empty}"]),
    ("annotate.py", ["--dataset", "{empty}"]),
    ("plan_cache.py", ["--dataset", "{empty}", "--planner", "{empty}/planner"]),
    ("stage2.py", ["--dataset", "{empty}", "--planner", "{empty}/planner", "--plans", "{empty}"]),
    ("evaluate.py", ["--dataset", "{empty}", "--planner", "{empty}/planner", "--actor", "{empty}/actor",
                     "--mano-dir", "{empty}"]),
])
def test_a_job_refused_at_its_checks_leaves_no_folder(tmp_path, script, args):
    """Before any work means before any write: a refused job leaves no --out behind, and names
    every input it found wanting (one line each)."""
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "out"
    done = _job(script, *[a.format(empty=empty) for a in args], "--out", str(out))
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr[-3000:]
    lines = [line for line in done.stderr.splitlines() if line.startswith(f"jobs/{script}:")]
    assert lines and str(empty) in lines[0], done.stderr[-3000:]
    assert not out.exists()
    if script in ("plan_cache.py", "evaluate.py"):  # more than one input is wrong: each named
        assert len(lines) >= 2, lines


def test_what_readme_commands_write_is_ignored_by_git():
    """The folders README commands create at the repository's root (the human audit, the MLflow
    server's store, the demo's runs) are git-ignored, so `ray job submit --working-dir .` does not
    upload them and `git status` stays clean."""
    paths = ["audit/sheet.csv", "mlflow/server.db", "mlflow/artifacts/1/a.png", "mlartifacts/1/x", "runs/demo/x.json"]
    done = subprocess.run(["git", "check-ignore", *paths], capture_output=True, text=True, cwd=REPO)
    assert done.stdout.split() == paths, done.stdout + done.stderr
