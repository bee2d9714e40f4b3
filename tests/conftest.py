"""Shared fixtures: the real EgoDex sample (read in place, never copied into the repo) and a
small synthetic EgoDex-format dataset generated once per test session."""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path

import pytest

from empire.config import SyntheticConfig, load_config

REPO = Path(__file__).resolve().parents[1]
SAMPLE_ROOT = Path(os.environ.get("EMPIRE_EGODEX_SAMPLE", REPO.parent / "shared" / "egodex-sample"))

# What the sample holds (its README): frames per recording and whether the video is there.
SAMPLE_RECORDINGS = {
    "add_remove_lid/0.hdf5": (94, True),
    "add_remove_lid/1.hdf5": (266, False),
    "basic_pick_and_place/0.hdf5": (126, True),
    "basic_pick_and_place/1.hdf5": (160, True),
    "open_close/1.hdf5": (171, True),
    "insert_remove/1.hdf5": (666, False),
}


# What makes a test `slow` (pyproject.toml's marker; `make test-fast` runs the others): the
# session's built artefacts (a dataset, trained models, a Ray cluster, model servers), and the
# modules whose every test runs a job, a cluster or a served app as a user would.
EXPENSIVE_FIXTURES = {"synthetic_root", "built_dataset", "annotated_dataset", "dataset_with_a_corrupt_window",
                      "tiny_base", "planner_bundle", "stage1_run", "plan_cache", "actor_bundle", "ray_head", "stage2_run",
                      "stage2_evaluation",
                      "tiny_qwen", "openai_server", "scripted_chat"}
SLOW_MODULES = {"test_demo", "test_first_hour", "test_multinode", "test_storage", "test_serve", "test_device_check",
                "test_stage2", "test_evaluate", "test_plan_cache", "test_build_dataset"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        if module in SLOW_MODULES or EXPENSIVE_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


NEEDS_RAY = pytest.StashKey[bool]()


def pytest_configure(config):
    """Ray 2.61 turns token authentication on by default: `ray start --head` refuses to start
    without a token, and every driver, `ray job submit` and job client must send one. Where the
    machine has none (RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH, ~/.ray/auth_token), the session makes
    its own, in a file its processes name through RAY_AUTH_TOKEN_PATH, as a user's cluster nodes
    share theirs (docs/JOBS.md); the user's home is left alone."""
    import secrets
    import tempfile

    # Ray Train starts a PreemptionWatcher actor in every training run (about 2.5 s of a core to
    # start, 15-odd runs here), watching for cloud nodes being preempted, which no test does.
    os.environ.setdefault("RAY_TRAIN_ENABLE_PREEMPTION_WATCHER", "0")
    # Ray Data's Parquet reader starts a pool of footer-reading actors (8 by default, one process
    # each) at every execution of a read, and a Ray Data-fed training run (test_storage's) reads
    # again at every epoch: on the suite's few small files, one actor reads every footer.
    os.environ.setdefault("RAY_DATA_PARQUET_FOOTER_NUM_ACTORS", "1")
    # Each node's log monitor, which forwards workers' output to their drivers, globs the log
    # folder and stats every file in it ten times a second while it holds under 1000 files: the
    # session's cluster gathers hundreds, and that took 88 s of a core in a 29-minute session.
    # At 0 it looks for new files every LOG_NAME_UPDATE_INTERVAL_S (0.5 s) and still reads the
    # files it has every 0.1 s, so a worker's lines reach its driver's log as before.
    os.environ.setdefault("RAY_LOG_MONITOR_MANY_FILES_THRESHOLD", "0")
    # Ray Train's controller polls its workers every 2 s, and a worker's ray.train.report waits
    # in a queue of one until a poll takes the report before it: a run's end, a killed worker
    # and each checkpoint after the first are seen up to 2 s late, and the suite's tiny runs
    # report every second or two. Polled every 0.5 s (a poll is a small call to each worker).
    os.environ.setdefault("RAY_TRAIN_HEALTH_CHECK_INTERVAL_S", "0.5")
    # The session's clusters start with usage stats off (`ray_cluster`); its drivers (the jobs run
    # in this process and their subprocesses) agree. Otherwise Ray Data, at every execution a driver
    # runs, asks Prometheus for cluster metrics and sends a record to a usage-collection actor it
    # starts on the cluster (`ray.data._internal.usage`): about 11 s of a core in a whole session.
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if os.environ.get("RAY_AUTH_MODE") == "disabled" or os.environ.get("RAY_AUTH_TOKEN") or \
            os.environ.get("RAY_AUTH_TOKEN_PATH") or (Path.home() / ".ray" / "auth_token").exists():
        return
    folder = Path(tempfile.mkdtemp(prefix="empire-ray-token-"))
    (folder / "auth_token").write_text(secrets.token_hex(32))
    (folder / "auth_token").chmod(0o600)
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(folder / "auth_token")
    config.stash[TOKEN_FOLDER] = folder


TOKEN_FOLDER = pytest.StashKey[Path]()


def pytest_unconfigure(config):
    if TOKEN_FOLDER in config.stash:
        shutil.rmtree(config.stash[TOKEN_FOLDER], ignore_errors=True)


def pytest_collection_finish(session):
    """The session's Ray cluster is started only where a selected test is `slow`."""
    session.config.stash[NEEDS_RAY] = any(item.get_closest_marker("slow") for item in session.items)


@pytest.fixture(autouse=True)
def _no_leaked_tracking_uri():
    """`mlflow.set_tracking_uri` in a test also sets MLFLOW_TRACKING_URI for every later child
    process (jobs, `ray start`); put the environment back after each test."""
    before = os.environ.get("MLFLOW_TRACKING_URI")
    yield
    if before is None:
        os.environ.pop("MLFLOW_TRACKING_URI", None)
    else:
        os.environ["MLFLOW_TRACKING_URI"] = before


@pytest.fixture(scope="session")
def sample_root() -> Path:
    if not (SAMPLE_ROOT / "open_close" / "1.hdf5").exists():
        pytest.fail(f"the EgoDex sample is not at {SAMPLE_ROOT}; set EMPIRE_EGODEX_SAMPLE to its folder")
    return SAMPLE_ROOT


@pytest.fixture(scope="session")
def tiny_config():
    return load_config("tiny")


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory, tiny_config) -> Path:
    """Four recordings (one per task), one split, at the tiny preset's resolution; whole tasks
    from rest to rest (the preset's held-out task and mid-motion episodes are the demo's)."""
    from empire.data.synthetic import generate

    root = tmp_path_factory.mktemp("synthetic")
    cfg = SyntheticConfig(**{**tiny_config.data.synthetic.__dict__, "recordings": 4, "seed": 7,
                             "splits": ("part1",), "unseen_tasks": (), "mid_motion_episodes": 0.0})
    generate(root, cfg, tiny_config.data)
    return root


@pytest.fixture
def sample_copy(tmp_path, sample_root):
    """Copy one sample recording (with its video) into a temp dir so a test can damage it."""

    def copy(relative: str) -> Path:
        src = sample_root / relative
        dst = tmp_path / "split" / src.parent.name / src.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src, dst)
        if src.with_suffix(".mp4").exists():
            shutil.copy(src.with_suffix(".mp4"), dst.with_suffix(".mp4"))
        dst.chmod(0o644)
        return dst

    return copy


@pytest.fixture(scope="session")
def mano_dir(tmp_path_factory) -> Path:
    """The project's MANO-format stand-in (the real model is licence-gated)."""
    from empire.standins.mano import write_synthetic_mano

    out = tmp_path_factory.mktemp("mano")
    write_synthetic_mano(out)
    return out


@pytest.fixture(scope="session")
def depth_model(tmp_path_factory, tiny_config) -> Path:
    from empire.standins.depth import save_tiny_depth_encoder

    return save_tiny_depth_encoder(tmp_path_factory.mktemp("depth") / "tiny", tiny_config.planner.depth_feature_dim,
                                   tiny_config.planner.depth_grid)


def all_succeeded(jobs: dict) -> dict:
    """jobs_in_one_process's results, each job having exited 0 (the jobs after a failed one are not run)."""
    for name, done in jobs.items():
        assert done.returncode == 0, f"{name}: " + done.stdout[-2000:] + done.stderr[-3000:] + done.process_log
    return jobs


@pytest.fixture(scope="session")
def _session_data(tmp_path_factory, synthetic_root, mano_dir, depth_model) -> tuple[Path, Path]:
    """(built, annotated): jobs/build_dataset.py on the session's synthetic recordings, then
    jobs/annotate.py (sidecar backend: the synthetic ground truth) on its output, one after the
    other in one driver process on the session's cluster (conftest.jobs_in_one_process)."""
    built, annotated = tmp_path_factory.mktemp("dataset"), tmp_path_factory.mktemp("annotated")
    all_succeeded(jobs_in_one_process({
        "build_dataset": ("build_dataset.py", ["--config", "tiny", "--data-root", str(synthetic_root), "--out",
                                               str(built), "--mano-dir", str(mano_dir), "--depth-model",
                                               str(depth_model)]),
        "annotate": ("annotate.py", ["--config", "tiny", "--dataset", str(built), "--out", str(annotated),
                                     f"annotate.sidecar_path={synthetic_root}"])}, timeout=900))
    return built, annotated


@pytest.fixture(scope="session")
def built_dataset(_session_data) -> Path:
    """jobs/build_dataset.py run on the session's synthetic recordings (conftest._session_data)."""
    return _session_data[0]


@pytest.fixture(scope="session")
def annotated_dataset(_session_data) -> Path:
    """jobs/annotate.py (sidecar backend: the synthetic ground truth) on the built dataset (conftest._session_data)."""
    return _session_data[1]


@pytest.fixture(scope="session")
def dataset_with_a_corrupt_window(tmp_path_factory, annotated_dataset):
    """The annotated dataset with the first training window's image replaced by junk bytes."""
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    from empire.data.schema import write_table

    out = tmp_path_factory.mktemp("corrupt") / "dataset"
    shutil.copytree(annotated_dataset, out)
    shard = sorted((out / "windows" / "part1").glob("*.parquet"))[0]
    table = pq.read_table(shard)
    images = table.column("image_jpeg").to_pylist()
    images[0] = b"not a jpeg"
    table = table.set_column(table.schema.get_field_index("image_jpeg"), "image_jpeg", pa.array(images, pa.binary()))
    write_table(table, shard)
    return out, table.column("window_id")[0].as_py()


@pytest.fixture(scope="session")
def tiny_base(tmp_path_factory, tiny_config) -> Path:
    """A tiny random PaliGemma base checkpoint in the real checkpoint layout."""
    from empire.standins.planner import save_tiny_paligemma

    return save_tiny_paligemma(tmp_path_factory.mktemp("paligemma") / "tiny", tiny_config.planner)


@pytest.fixture(scope="session")
def planner_bundle(tmp_path_factory, tiny_base, tiny_config, annotated_dataset) -> Path:
    """A random-initialised tiny planner saved as a Stage I bundle (what jobs/stage1.py exports)."""
    import json

    from empire.models.planner import Planner

    planner, processor = Planner.from_base(str(tiny_base), tiny_config.planner)
    statistics = json.loads((annotated_dataset / "statistics.json").read_text())
    return planner.save_pretrained(tmp_path_factory.mktemp("bundle") / "planner", processor, statistics)


STAGE1_ARGS = ["--config", "tiny", "stage1.max_steps=4", "stage1.checkpoint_every_steps=4", "stage1.eval_every_steps=0",
               "stage1.final_eval_windows=2", "data.test_splits=[part1]", "stage1.resources.cpus=1"]


@pytest.fixture(scope="session")
def stage1_run(tmp_path_factory, annotated_dataset) -> Path:
    """A finished Stage I (jobs/stage1.py with STAGE1_ARGS, its `main` in this process by run_job:
    a driver on the session's cluster, both 1-CPU workers) on the annotated dataset."""
    out = tmp_path_factory.mktemp("stage1_run")
    done = run_job("stage1.py", "--dataset", str(annotated_dataset), "--out", str(out), *STAGE1_ARGS)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return out


@pytest.fixture(scope="session")
def plan_cache(tmp_path_factory, annotated_dataset, planner_bundle) -> Path:
    """jobs/plan_cache.py (tiny preset: H_plan kept) on the annotated dataset (run_job: a driver
    on the session's cluster)."""
    out = tmp_path_factory.mktemp("plan_cache")
    done = run_job("plan_cache.py", "--config", "tiny", "--dataset", str(annotated_dataset), "--planner",
                   str(planner_bundle), "--out", str(out))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return out


@pytest.fixture(scope="session")
def actor_bundle(tmp_path_factory, planner_bundle, annotated_dataset):
    """A random-initialised tiny actor saved as a Stage II bundle, trained "against" planner_bundle."""
    import json

    import torch

    from empire.models.bundle import planner_fingerprint
    from empire.models.actor import Actor, save_actor

    cfg = load_config("tiny")
    torch.manual_seed(0)
    actor = Actor(cfg.actor, plan_dim=cfg.planner.text_hidden_size)
    with torch.no_grad():  # leave the zero-initialised output: samples must depend on the inputs
        actor.out.weight.normal_(0, 0.02)
    statistics = json.loads((annotated_dataset / "statistics.json").read_text())
    return save_actor(actor, tmp_path_factory.mktemp("actor") / "actor", {**statistics, "representation": "absolute"},
                      extra={"planner_fingerprint": planner_fingerprint(planner_bundle)})


# Stage II as test_stage2 runs it (max_failures 1: a killed worker is replaced), with the frozen
# planner re-encoding the cached plan (stage2.condition=reencode) in float32, as the evaluation's
# planner computes H_plan while decoding it (a cached H_plan is float16, which moves the samples by
# more than the numerics of two passes do): test_scoring scores its actor with jobs/evaluate.py.
STAGE2_ARGS = ["--config", "tiny", "train.max_failures=1", "stage2.max_steps=60", "stage2.checkpoint_every_steps=10",
               "stage2.eval_every_steps=10", "stage2.log_every_steps=5", "stage2.condition=reencode",
               "data.test_splits=[part1]"]


@pytest.fixture(scope="session")
def stage2_run(tmp_path_factory, ray_head, annotated_dataset, plan_cache, planner_bundle, mano_dir) -> dict:
    """The session's one Stage II job, interrupted both ways a user's is: submitted with `ray job
    submit`, one training worker killed after the first checkpoint (Ray Train restarts the group
    from it), the job then stopped with `ray job stop` and resubmitted. Returns {"out", the step of
    the checkpoint before the kill ("killed_after"), the newest once stopped ("interrupted"), and
    the resubmission's "log"}. test_stage2 checks the run, test_scoring its scores."""
    ray_cli, address = ray_head
    out = tmp_path_factory.mktemp("stage2_run") / "stage2"
    args = ["jobs/stage2.py", *STAGE2_ARGS, "--dataset", str(annotated_dataset), "--plans", str(plan_cache),
            "--planner", str(planner_bundle), "--out", str(out), "--mano-dir", str(mano_dir)]
    started = submit(ray_head, *args, wait=False)
    killed_after, interrupted = kill_a_worker_then_stop(ray_cli, address, started,
                                                        out / "ray" / "stage2" / "checkpoint_manager_snapshot.json")
    assert not (out / "actor").exists()  # stopped before the end
    done = submit(ray_head, *args)
    log = done.stdout + done.stderr
    assert done.returncode == 0 and "succeeded" in log.lower(), log[-4000:]
    return {"out": out, "killed_after": killed_after, "interrupted": interrupted, "log": log}


# The evaluation of stage2_run's actor on every held-out window (part1), with the recordings of
# its first two rendered windows: test_scoring compares its numbers with Stage II's eval.json,
# test_rerun reads its recordings (renders and recordings are outputs only: no number moves).
STAGE2_EVAL_ARGS = ["--config", "tiny", "eval.splits=[part1]", "eval.renders=2", "eval.rerun=true"]


@pytest.fixture(scope="session")
def stage2_evaluation(tmp_path_factory, annotated_dataset, stage2_run, mano_dir) -> dict:
    """jobs/evaluate.py (STAGE2_EVAL_ARGS; run_job: a driver on the session's cluster) on
    stage2_run's actor and the planner its bundle names. Returns {"out", the job's "stdout"}."""
    out = tmp_path_factory.mktemp("stage2_evaluation") / "evaluation"
    done = run_job("evaluate.py", *STAGE2_EVAL_ARGS, "--dataset", str(annotated_dataset), "--actor",
                   str(stage2_run["out"] / "actor"), "--mano-dir", str(mano_dir), "--out", str(out))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return {"out": out, "stdout": done.stdout}


def _first_checkpoint(ray_cli: str, address: str, started, snapshot: Path, timeout: float) -> tuple[str, int]:
    """(job id, step) of a --no-wait job's first checkpoint, once Ray Train has registered it."""
    import json
    import re
    import time

    assert started.returncode == 0, started.stdout + started.stderr
    job_id = re.search(r"raysubmit_\w+", started.stdout + started.stderr).group(0)
    deadline = time.time() + timeout
    while not snapshot.exists() and time.time() < deadline:
        time.sleep(0.5)
    assert snapshot.exists(), job_logs(ray_cli, address, job_id)[-3000:]
    return job_id, json.loads(snapshot.read_text())["latest_checkpoint_result"]["metrics"]["step"]


def _snapshot_step(snapshot: Path) -> int:
    """The step of the newest checkpoint Ray Train registered (retried while it rewrites the file)."""
    import json
    import time

    for _ in range(50):
        try:
            return json.loads(snapshot.read_text())["latest_checkpoint_result"]["metrics"]["step"]
        except (json.JSONDecodeError, KeyError, TypeError):
            time.sleep(0.1)
    raise AssertionError(f"{snapshot} did not parse")


def ray_list(address: str, what: str, *filters: str) -> list[dict]:
    """What `ray list <what> --detail --filter=key=value ... --format json` prints, asked of the
    cluster at `address` (its dashboard) through the state API in this process, as that command
    asks it (a `ray` CLI process costs 1-3 s of a core to start). RAY_ADDRESS (the session's
    cluster) would override `address`, so it is left out while asking."""
    from ray.util import state

    conditions = [(key, "=", value) for key, value in (f.split("=", 1) for f in filters)]
    with _without_env("RAY_ADDRESS", "RAY_API_SERVER_ADDRESS"):
        found = getattr(state, f"list_{what}")(address=address, filters=conditions, detail=True, limit=10000,
                                                raise_on_missing_output=False)
    return [item.asdict() for item in found]


def kill_a_training_worker(ray_cli: str, address: str) -> int:
    """SIGKILL one of the cluster's Ray Train worker processes (the alive `RayTrainWorker` actors
    of the one training job running there); -> how many were alive. `ray_cli` is kept for the
    callers' signature."""
    import signal

    actors = ray_list(address, "actors", "state=ALIVE")
    alive = [a for a in actors if a.get("class_name") == "RayTrainWorker" and a.get("pid")]
    assert alive, [a.get("class_name") for a in actors]
    os.kill(int(alive[-1]["pid"]), signal.SIGKILL)
    return len(alive)


def kill_a_worker(ray_cli: str, address: str, started, snapshot: Path, timeout: float = 600) -> tuple[str, int, int]:
    """Once a --no-wait training job (train.max_failures >= 1) registered its first checkpoint,
    one of its training worker processes is killed (SIGKILL): Ray Train must restart the worker
    group from a checkpoint at or after that one, within the job (its log says "resumed from ...
    at step N"). Returns (the job id, the step of the checkpoint before the kill, N)."""
    import re
    import time

    job_id, killed_after = _first_checkpoint(ray_cli, address, started, snapshot, timeout)
    assert kill_a_training_worker(ray_cli, address) >= 2  # a group of training workers, one of them killed
    deadline, resumed = time.time() + timeout, []
    while not resumed and time.time() < deadline:  # the restarted group has loaded a checkpoint
        time.sleep(1)
        resumed = [int(s) for s in re.findall(r"resumed from \S+ at step (\d+)", job_logs(ray_cli, address, job_id))]
    assert resumed and resumed[0] >= killed_after, job_logs(ray_cli, address, job_id)[-4000:]
    return job_id, killed_after, resumed[0]


def submit(cluster, script: str, *args: str, wait: bool = True, working_dir: bool = True, env=None,
           timeout: float = 900):
    """`ray job submit` of a job script as the README writes it, to `cluster` ((ray CLI, dashboard
    address)): `--working-dir` the checkout and `python jobs/x.py ...`, or (`working_dir=False`)
    the script by its path in the checkout every node has. Returns the finished `ray job submit`."""
    import subprocess

    ray_cli, address = cluster[:2]
    entry = ["--working-dir", str(REPO), "--", "python", script] if working_dir else ["--", "python", str(REPO / script)]
    return subprocess.run([ray_cli, "job", "submit", "--address", address, *([] if wait else ["--no-wait"]), *entry,
                           *args], capture_output=True, text=True, timeout=timeout, cwd=REPO, env=env, check=False)


def job_client(address: str):
    """The job server at `address` (a dashboard URL), as `ray job submit`, `status` and `logs` ask
    it, with the cluster's auth token; in this process rather than a `ray` CLI process a call
    (about 1 s of a core to start, taken from the jobs being polled). The client lets RAY_ADDRESS
    (here: the session's cluster) override the address it is given, so it is made without it."""
    from ray.job_submission import JobSubmissionClient

    with _without_env("RAY_ADDRESS", "RAY_API_SERVER_ADDRESS"):
        return JobSubmissionClient(address)


def job_logs(ray_cli: str, address: str, job_id: str) -> str:
    """The job's driver log so far (polled while a restarted worker group resumes). `ray_cli` is
    kept for the callers' signature."""
    return job_client(address).get_job_logs(job_id)


def kill_a_worker_then_stop(ray_cli: str, address: str, started, snapshot: Path, timeout: float = 600
                            ) -> tuple[int, int]:
    """Both kinds of interruption in one training run: `kill_a_worker`, then the job stopped with
    `ray job stop`, for the caller to resubmit. Returns (the step of the checkpoint before the
    kill, the step of the newest checkpoint once the job is stopped)."""
    import subprocess

    job_id, killed_after, _ = kill_a_worker(ray_cli, address, started, snapshot, timeout)
    subprocess.run([ray_cli, "job", "stop", "--address", address, job_id], capture_output=True, timeout=120)
    status = job_status(ray_cli, address, job_id, 120)
    assert status == "STOPPED", (status, job_logs(ray_cli, address, job_id)[-4000:])  # a resubmission resumes
    return killed_after, _snapshot_step(snapshot)


def job_status(ray_cli: str, address: str, submission_id: str, timeout: float = 900, env=None) -> str:
    """The job's status once it is SUCCEEDED, FAILED or STOPPED, or at the timeout (0: the status
    now; "" while the job server does not answer). Asked of the job server at `address` itself
    (`JobSubmissionClient`, what `ray job status` calls, with the cluster's auth token), not
    through the state API's `ray list jobs`, which lists every job of the session's cluster and,
    on a loaded machine, answered nothing for two minutes after a `ray job stop` (CI of a39bb54).
    `ray_cli` and `env` are kept for the callers' signature."""
    import time

    deadline, status, error = time.time() + timeout, "", None
    while True:  # asked at least once (timeout 0: the status now)
        try:
            status, error = str(job_client(address).get_job_status(submission_id)), None
        except Exception as failed:  # noqa: BLE001 - a busy dashboard: ask again until the deadline
            error = failed
        if status in ("SUCCEEDED", "FAILED", "STOPPED") or time.time() >= deadline:
            if not status and timeout > 0 and error is not None:
                raise AssertionError(f"the job server at {address} did not answer for {submission_id}: {error}")
            return status
        time.sleep(1)


@contextlib.contextmanager
def _without_env(*names: str):
    saved = {name: os.environ.pop(name) for name in names if name in os.environ}
    try:
        yield
    finally:
        os.environ.update(saved)


def kill_after_first_part(cmd: list[str], out: Path, finished: str, timeout: float = 600) -> dict[Path, int]:
    """A batch job (a driver on the session's cluster) started in a new session and killed
    (SIGKILL to its process group) as soon as its first part summary exists: its cluster ends
    the job and its workers, as when a driver's machine dies. Asserts it was killed mid-run (no
    `finished` file in OUT yet); returns the summaries left, with their mtimes."""
    import signal
    import subprocess
    import time

    started = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    deadline = time.monotonic() + timeout
    while not list((out / "parts").glob("*.json")) and started.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    os.killpg(started.pid, signal.SIGKILL)
    started.wait()
    # Ray's worker processes are not in that process group: they are ended once the cluster sees
    # their driver gone, and a writer may finish the part it was writing first. The parts left
    # are those present once none has appeared or changed for 2 s (sampled every 0.5 s).
    parts: dict[Path, int] = {}
    changed, deadline = time.monotonic(), time.monotonic() + 60
    while time.monotonic() - changed < 2 and time.monotonic() < deadline:
        time.sleep(0.5)
        now = {p: p.stat().st_mtime_ns for p in (out / "parts").glob("*.json")}
        if now != parts:
            parts, changed = now, time.monotonic()
    assert not (out / finished).exists()  # killed mid-run
    assert parts
    return parts


_JOB_MODULES: dict[str, object] = {}


def run_job(script: str, *args: str, keep_ray: bool = False):
    """A job's `main` run in this process, for its refusals and its runs to the end: what a user sees (its
    stderr, its exit status, the folders it leaves) without the seconds that starting Python and
    importing torch and Ray cost each subprocess on 2 cores. As the command line runs it:
    `sys.argv` is the script's, the working directory is the checkout, and the environment is
    restored afterwards (the demo points MLflow at its own database), and the log lines go to its
    stderr as the job's `logging.basicConfig` sends them there (empire.cli.job_config; under
    pytest the root logger has pytest's handlers already, so that call adds none). What the
    process itself promises (no traceback at any import, variables read at import such as
    HF_HUB_OFFLINE) stays with the subprocess tests.

    A job that does its work joins the session's cluster from this process, as a driver, as a
    user's script that calls a job's `main` does (the demo runs its stages so); it leaves Ray
    connected, and its connection is closed when it returns, as the process's exit would close
    it, unless `keep_ray` (jobs_in_one_process: the next job finds this one's connection). What
    the job does is the command line's; what this saves is the 3-7 s of a core that starting
    Python and importing torch, Ray and the job's modules cost a subprocess on 2 cores.

    Returns a CompletedProcess-like object: returncode (SystemExit's code; 1 and the traceback on
    stderr for an uncaught exception), stdout, stderr, seconds, and ray (whether Ray was
    connected when the job returned)."""
    import importlib.util
    import io
    import logging
    import subprocess
    import sys
    import time
    import traceback

    from empire.cli import LOG_FORMAT

    path = REPO / "jobs" / script
    out, err, code = io.StringIO(), io.StringIO(), 0
    environ, argv, cwd = dict(os.environ), sys.argv, os.getcwd()
    root, to_stderr = logging.getLogger(), logging.StreamHandler(err)
    to_stderr.setFormatter(logging.Formatter(LOG_FORMAT))
    level = root.level
    started = time.monotonic()
    connected = False
    try:
        sys.argv = [str(path), *args]
        os.chdir(REPO)
        root.addHandler(to_stderr)
        root.setLevel(logging.INFO)
        if script not in _JOB_MODULES:
            spec = importlib.util.spec_from_file_location(f"_empire_job_{path.stem}", path)
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            _JOB_MODULES[script] = module
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                _JOB_MODULES[script].main(list(args))
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            except Exception:  # noqa: BLE001 - as the interpreter would: the traceback, exit 1
                traceback.print_exc()
                code = 1
            ray = sys.modules.get("ray")
            connected = bool(ray and ray.is_initialized())
            if connected and not keep_ray:  # as the process's exit: its workers' last lines still come here
                ray.shutdown()
    finally:
        root.removeHandler(to_stderr)
        root.setLevel(level)
        sys.argv = argv
        os.chdir(cwd)
        os.environ.clear()
        os.environ.update(environ)
    done = subprocess.CompletedProcess([str(path), *args], code, out.getvalue(), err.getvalue())
    done.seconds, done.ray = time.monotonic() - started, connected
    return done


# What jobs_in_one_process runs in its process: each call's `main` by run_job, in turn.
_JOBS_RUNNER = """
import json, sys
sys.path.insert(0, sys.argv[1])
from conftest import run_job
calls, results = json.loads(sys.argv[2]), {}
for name, (script, args) in calls.items():
    done = run_job(script, *args, keep_ray=True)
    results[name] = {"returncode": done.returncode, "stdout": done.stdout, "stderr": done.stderr,
                     "seconds": done.seconds, "ray": done.ray}
    if done.returncode != 0 and sys.argv[4] == "stop":
        break
with open(sys.argv[3], "w") as f:
    json.dump(results, f)
"""


def jobs_in_one_process(calls: dict[str, tuple[str, list[str]]], env: dict | None = None, timeout: float = 900,
                        stop_at_failure: bool = True) -> dict:
    """`calls` ({name: (script, [arguments])}) run in turn by one Python process started with
    `env` (this process's environment where None), each job's `main` as conftest.run_job runs
    it: as a user's script that runs several jobs (jobs/demo.py runs its stages so), which pays
    once for starting Python, importing torch and Ray and joining the cluster, and whose later
    jobs find the Ray workers of the earlier ones started. Stops after a job that does not exit
    0 where `stop_at_failure`. -> {name: CompletedProcess-like, with .seconds and .ray (whether
    Ray was connected when the job returned)}; each also carries the process's own output
    (where Ray's log lines go) as .process_log."""
    import json
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        results_file = Path(folder) / "results.json"
        done = subprocess.run([sys.executable, "-c", _JOBS_RUNNER, str(REPO / "tests"), json.dumps(calls),
                               str(results_file), "stop" if stop_at_failure else "go on"],
                              capture_output=True, text=True, timeout=timeout, cwd=REPO, env=env, check=False)
        assert done.returncode == 0 and results_file.exists(), done.stdout[-3000:] + done.stderr[-3000:]
        results = json.loads(results_file.read_text())
    jobs = {}
    for name, r in results.items():
        jobs[name] = subprocess.CompletedProcess(calls[name], r["returncode"], r["stdout"], r["stderr"])
        jobs[name].seconds, jobs[name].ray = r["seconds"], r["ray"]
        jobs[name].process_log = done.stdout[-4000:] + done.stderr[-4000:]
    return jobs


def windows_in_parts(parts, quarantined: bool = False) -> int:
    """How many windows the part summaries hold (their `windows`: source or split -> ids), and
    (`quarantined`) the windows they quarantined: together, the windows a rerun will not redo."""
    import json

    summaries = [json.loads(Path(p).read_text()) for p in parts]
    return sum(len(ids) for s in summaries for ids in s["windows"].values()) + \
        (sum(len(s.get("quarantined", ())) for s in summaries) if quarantined else 0)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


_clusters = iter(range(1, 1_000_000))


def _own_ports(head: bool, index: int) -> list[str]:
    """Every port a node listens on, chosen free, and a worker-port range of its own: two clusters
    on one machine (the session's and a test's own, or a job's local one) would otherwise both
    take Ray's defaults, and the second one's dashboard agent (52365) never answers a job."""
    ports = ["--node-manager-port", "--object-manager-port", "--runtime-env-agent-port",
             "--dashboard-agent-grpc-port", "--dashboard-agent-listen-port", "--metrics-export-port"]
    if head:
        ports.append("--ray-client-server-port")
    low = 20000 + 500 * (index % 80)  # local `ray.init()` clusters keep Ray's 10002-19999
    return [arg for option in ports for arg in (option, str(_free_port()))] + \
        ["--min-worker-port", str(low), "--max-worker-port", str(low + 499)]


def _ray_processes(temp_dir: str, gcs_port: int) -> list:
    """The processes of one cluster: those naming its temp folder or its GCS port, and their
    children (the workers, whose command lines are their titles). The head's Ray Client server
    (`ray.util.client.server --address=IP:PORT`) names the GCS by `--address` and is no child
    of the processes above: missed, it outlived its cluster by a minute or two, polling for it."""
    import re

    import psutil

    mine = re.compile(rf"(gcs[-_]address[= ]\S*:{gcs_port}|gcs_server_port[= ]{gcs_port}|--address[= ]\S*:{gcs_port})\b")
    found = {}
    for process in psutil.process_iter(["pid", "cmdline"]):
        command = " ".join(process.info["cmdline"] or ())
        if temp_dir in command or mine.search(command):
            found[process.pid] = process
            with contextlib.suppress(psutil.Error):
                found.update({child.pid: child for child in process.children(recursive=True)})
    found.pop(os.getpid(), None)
    return list(found.values())


def stop_cluster(temp_dir: str, gcs_port: int) -> None:
    """What `ray stop --force` does, for this cluster only (`ray stop` stops every cluster on
    the machine, the pytest session's too)."""
    import psutil

    processes = _ray_processes(temp_dir, gcs_port)
    for process in processes:
        with contextlib.suppress(psutil.Error):
            process.kill()
    psutil.wait_procs(processes, timeout=30)
    shutil.rmtree(temp_dir, ignore_errors=True)


@contextlib.contextmanager
def ray_cluster(cpus_per_node: list[float], node_args: dict[int, list[str]] | None = None,
                node_env: dict[str, str] | None = None):
    """A real Ray cluster started as a user would: `ray start --head`, then `ray start --address`
    for every further node (separate processes with their own CPUs, on this machine; `node_args`
    adds options to node i's `ray start`, 0 being the head; `node_env`, the environment every node carries, as a
    cluster's nodes carry their credentials). Every port and the temp folder are its own, so it
    runs beside the session's cluster and stops alone. Yields (ray CLI, dashboard address, the
    environment the CLI ran with) once the job agent answers; the environment's RAY_ADDRESS
    names this cluster's GCS, for a job run as a driver on it."""
    import re
    import subprocess
    import sys
    import tempfile
    import time

    ray_cli = os.path.join(os.path.dirname(sys.executable), "ray")
    index = next(_clusters)
    port, dashboard = _free_port(), _free_port()
    # Short: Ray's Unix sockets live under it (a path of at most 107 bytes).
    temp_dir = tempfile.mkdtemp(prefix=f"ray{index}_", dir="/tmp")
    # As with an activated virtual environment: `python` in a job's entrypoint is this one.
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0",
           "PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", "")}
    env.pop("MLFLOW_TRACKING_URI", None)  # jobs on this cluster keep their runs in their own --out
    env.pop("RAY_ADDRESS", None)  # `ray start` itself joins nothing
    env.update(node_env or {})
    head, *others = cpus_per_node
    try:
        started = subprocess.run([ray_cli, "start", "--head", "--port", str(port), "--dashboard-port", str(dashboard),
                                  "--num-cpus", f"{head:g}", "--include-dashboard", "true", "--disable-usage-stats",
                                  "--temp-dir", temp_dir, *_own_ports(True, index), *(node_args or {}).get(0, [])],
                                 check=True, capture_output=True, text=True, timeout=180, env=env)
        # The GCS address as the head registered it (its node's IP): what a driver joins.
        gcs = re.search(r"ray start --address='([^']+)'", started.stdout).group(1)
        for i, cpus in enumerate(others, start=1):
            subprocess.run([ray_cli, "start", "--address", f"127.0.0.1:{port}", "--num-cpus", f"{cpus:g}",
                            "--disable-usage-stats", *_own_ports(False, index * 10 + i),
                            *(node_args or {}).get(i, [])], check=True, capture_output=True, timeout=180, env=env)
        address = f"http://127.0.0.1:{dashboard}"
        # `ray start` returns before the job agent answers; a submission then fails with "No
        # available agent to submit job". Wait until a no-op job is accepted (a user would retry).
        deadline, refused = time.time() + 180, None
        while True:
            try:
                job_client(address).submit_job(entrypoint="true")
                break
            except Exception as error:  # noqa: BLE001 - not up yet: ask again until the deadline
                refused = error
            if time.time() >= deadline:
                raise AssertionError(f"the cluster's job agent did not accept a job in 180 s: {refused}")
            time.sleep(1)
        yield ray_cli, address, {**env, "RAY_ADDRESS": gcs}
    finally:
        stop_cluster(temp_dir, port)


# What a cluster's nodes carry to reach an object store (test_storage's S3 server on loopback:
# its credentials, and where each node keeps its copies of models and run folders). The
# session's cluster carries them, so that test's jobs run on it as on a user's cluster.
STORE_CREDENTIALS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                     "AWS_DEFAULT_REGION": "us-east-1", "AWS_EC2_METADATA_DISABLED": "true"}


@pytest.fixture(scope="session", autouse=True)
def ray_session(request, tmp_path_factory):
    """The pytest session's one Ray cluster (2 CPUs, `ray start --head`), started when the
    session holds a `slow` test: every job subprocess joins it through RAY_ADDRESS, as a job joins
    a user's cluster, instead of starting a local Ray of its own (seconds of both cores each);
    tests that submit with `ray job submit` submit to it. Its nodes carry STORE_CREDENTIALS and
    caches of their own (EMPIRE_MODEL_CACHE, EMPIRE_RUN_CACHE) for test_storage's bucket. A test
    that takes a cluster down (node loss) starts its own with `ray_cluster`. Yields (ray CLI,
    dashboard address, the environment its drivers run with)."""
    if not request.config.stash.get(NEEDS_RAY, False):
        yield None
        return
    caches = tmp_path_factory.mktemp("node_caches")
    node_env = {**STORE_CREDENTIALS, "EMPIRE_MODEL_CACHE": str(caches / "models"),
                "EMPIRE_RUN_CACHE": str(caches / "runs")}
    with ray_cluster([2], node_env=node_env) as session:
        os.environ["RAY_ADDRESS"] = session[2]["RAY_ADDRESS"]
        try:
            yield session
        finally:
            os.environ.pop("RAY_ADDRESS", None)


@pytest.fixture(scope="session")
def ray_head(ray_session):
    """(ray CLI, dashboard address) of the session's cluster, for `ray job submit`."""
    assert ray_session, "the session's cluster starts only for `slow` tests (conftest.py marks them)"
    ray_cli, address, _ = ray_session
    yield ray_cli, address
