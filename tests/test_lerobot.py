"""jobs/export_lerobot.py: a window dataset as a LeRobot v3.0 dataset (docs/LEROBOT.md).

The export of the session's annotated dataset with one corrupt window is killed after its first
part and resumed; what it wrote is read back as LeRobot's format defines it (meta/info.json's
path templates, meta/episodes, meta/tasks.parquet, the data Parquet files, the MP4s decoded by
FFmpeg through OpenCV) and with Ray's own reader, `ray.data.read_lerobot`, where the installed
lerobot can run; every window's state, actions, task, plan, depth features and frames are
checked against the dataset's and its recording's."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from conftest import REPO, kill_after_first_part, run_job

from empire.data import load_windows, read_recording
from empire.export.lerobot_format import VIDEO_KEY, frame_times
from empire.hands.representation import representation
from empire.images import decode_jpeg

JOB = [sys.executable, str(REPO / "jobs" / "export_lerobot.py"), "--config", "tiny"]
FRAMES, FPS = 60, 12


def run(*args: str) -> subprocess.CompletedProcess:
    """The export's `main` in this process (conftest.run_job): a run to its end joins the session's
    cluster as a driver; a refusal comes before any work. The killed run is a subprocess (`export`)."""
    return run_job("export_lerobot.py", "--config", "tiny", *args)


@pytest.fixture(scope="module")
def export(tmp_path_factory, dataset_with_a_corrupt_window):
    """The export, killed after its first part and run again to the end; then run a third time."""
    dataset, corrupt = dataset_with_a_corrupt_window
    out = tmp_path_factory.mktemp("lerobot") / "export"
    cmd = [*JOB, "--dataset", str(dataset), "--out", str(out)]
    before = kill_after_first_part(cmd, out, "meta/info.json")
    resumed = run("--dataset", str(dataset), "--out", str(out))
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    return {"dataset": dataset, "corrupt": corrupt, "out": out, "parts_before": before, "resumed": resumed}


def dataset_windows(dataset: Path) -> dict[str, dict]:
    return {w["window_id"]: w for w in load_windows(dataset)}


def read_export(out: Path) -> dict[str, dict]:
    """The export read as LeRobot v3.0 lays it out, without lerobot: per window id, its
    episode's frames (arrays in frame order) and the video frames of the episode."""
    info = json.loads((out / "meta" / "info.json").read_text())
    episodes = pd.concat([pd.read_parquet(p) for p in sorted((out / "meta" / "episodes").glob("*/*.parquet"))])
    tasks = pd.read_parquet(out / "meta" / "tasks.parquet")
    task_of = dict(zip(tasks["task_index"], tasks.index))
    files: dict[tuple[int, int], pd.DataFrame] = {}
    videos: dict[tuple[int, int], list[np.ndarray]] = {}
    result = {}
    for e in episodes.to_dict("records"):
        key = (e["data/chunk_index"], e["data/file_index"])
        if key not in files:
            files[key] = pq.read_table(out / info["data_path"].format(chunk_index=key[0], file_index=key[1])).to_pandas()
        rows = files[key][(files[key]["index"] >= e["dataset_from_index"]) & (files[key]["index"] < e["dataset_to_index"])]
        vkey = (e[f"videos/{VIDEO_KEY}/chunk_index"], e[f"videos/{VIDEO_KEY}/file_index"])
        if vkey not in videos:
            path = out / info["video_path"].format(video_key=VIDEO_KEY, chunk_index=vkey[0], file_index=vkey[1])
            capture, frames = cv2.VideoCapture(str(path)), []
            while True:
                ok, bgr = capture.read()
                if not ok:
                    break
                frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            videos[vkey] = frames
        first = int(round(e[f"videos/{VIDEO_KEY}/from_timestamp"] * info["fps"]))
        result[e["window_id"]] = {
            "episode": e, "rows": rows,
            "state": np.stack(rows["observation.state"].to_numpy()),
            "action": np.stack(rows["action"].to_numpy()),
            "hand_valid": np.stack(rows["observation.hand_valid"].to_numpy()),
            "next_valid": np.stack(rows["next.hand_valid"].to_numpy()),
            "task": {task_of[t] for t in rows["task_index"]},
            "frames": np.stack(videos[vkey][first:first + len(rows)]),
        }
    return result


def expected(window: dict, name: str) -> tuple[np.ndarray, np.ndarray]:
    """The window's 60 states and 60 actions in representation `name`, flattened per frame."""
    rep = representation(name)
    _, actions = rep.encode(window["states"][None], window["valid"][None])
    states = rep.from_pose(window["states"][:FRAMES])
    return states.reshape(FRAMES, -1), actions[0].reshape(FRAMES, -1)


def test_every_window_reads_back_as_its_episode(export, synthetic_root):
    """meta/info.json declares the format version, fps, features and shapes; each window is one
    episode of 60 frames whose states, actions (absolute, the tiny preset's representation),
    validity, task (the caption), plan, depth features, intrinsics and frames (the stored
    observation, then the recording's frames at 12 fps) are the window's; the corrupt window is
    quarantined with its reason; windows in = episodes + quarantined."""
    out, windows = export["out"], dataset_windows(export["dataset"])
    info = json.loads((out / "meta" / "info.json").read_text())
    manifest = json.loads((out / "manifest.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS
    size = next(iter(windows.values()))
    height, width = int(size["image_height"]), int(size["image_width"])
    features = info["features"]
    assert features["observation.state"]["shape"] == [102] and features["action"]["shape"] == [102]
    assert len(features["action"]["names"]) == 102 and features["action"]["names"][0] == "left.wrist_t.x"
    assert features[VIDEO_KEY]["dtype"] == "video" and features[VIDEO_KEY]["shape"] == [height, width, 3]
    assert features["observation.depth_features"]["shape"] == list(size["depth_shape"])
    assert features["plan"]["dtype"] == "string" and features["window_id"]["dtype"] == "string"

    exported = read_export(out)
    corrupt = export["corrupt"]
    assert set(exported) == set(windows) - {corrupt}
    assert [q["window_id"] for q in manifest["quarantined"]] == [corrupt]
    assert "undecodable JPEG" in manifest["quarantined"][0]["reason"]
    counts = manifest["counts"]
    assert counts["windows_in"] == len(windows) == counts["episodes"] + counts["windows_quarantined"]
    assert info["total_episodes"] == len(exported) and info["total_frames"] == FRAMES * len(exported)

    depth_checked = 0
    for window_id, got in exported.items():
        w = windows[window_id]
        state, action = expected(w, "absolute")
        np.testing.assert_allclose(got["state"], state, atol=1e-6)
        np.testing.assert_allclose(got["action"], action, atol=1e-6)
        assert (got["hand_valid"] == w["valid"][:FRAMES]).all() and (got["next_valid"] == w["valid"][1:]).all()
        assert got["task"] == {w["caption"]} and w["caption"]
        rows = got["rows"]
        assert (rows["plan"] == w["plan"]).all() and (rows["window_id"] == window_id).all()
        assert (rows["frame_index"].to_numpy() == np.arange(FRAMES)).all()
        np.testing.assert_allclose(rows["timestamp"].to_numpy(), np.arange(FRAMES) / FPS, atol=1e-6)
        depth = rows["observation.depth_features"].to_list()
        np.testing.assert_array_equal(np.stack(list(depth[0])).astype(np.float16), w["depth_features"])
        assert all(d is None for d in depth[1:])  # the depth encoder saw the observation frame only
        depth_checked += 1
        np.testing.assert_allclose(np.stack(list(rows["observation.intrinsics"].iloc[0])), w["intrinsics"])
        # Frame 0 is the stored observation image, the others the recording's frames at 12 fps,
        # resized the same way; both through the MP4's lossy codec.
        assert got["frames"].shape == (FRAMES, height, width, 3)
        observation = decode_jpeg(w["image_jpeg"]).astype(np.float64)
        assert np.abs(got["frames"][0] - observation).mean() < 4.0
        with read_recording(synthetic_root / w["recording"]) as rec:
            for k in (1, 30, FRAMES - 1):
                # The source frame nearest to the exported one among 13 around the expected
                # frame is that frame (or its neighbour: consecutive synthetic frames differ little).
                t = int(frame_times(int(w["start_frame"]), FRAMES, 30, FPS)[k])
                error = {c: np.abs(got["frames"][k] - cv2.resize(rec.frame(c), (width, height),
                                                                   interpolation=cv2.INTER_AREA).astype(float)).mean()
                         for c in range(max(0, t - 6), min(rec.num_frames, t + 7))}
                assert abs(min(error, key=error.get) - t) <= 1 and error[t] < 4.0, (window_id, k, error)
    assert depth_checked == len(exported)

    # The episode index is global and gapless, and meta/ matches the data files.
    episodes = pd.concat([pd.read_parquet(p) for p in sorted((out / "meta" / "episodes").glob("*/*.parquet"))])
    assert sorted(episodes["episode_index"]) == list(range(len(exported)))
    assert (episodes["length"] == FRAMES).all()
    tasks = pd.read_parquet(out / "meta" / "tasks.parquet")
    assert set(tasks.index) == {windows[i]["caption"] for i in exported}
    assert sorted(tasks["task_index"]) == list(range(len(tasks)))


def test_stats_are_the_exported_frames(export):
    """meta/stats.json: mean, std, min, max of state and action over the frames where each hand
    is tracked, as LeRobot's normalisers read them."""
    out = export["out"]
    stats = json.loads((out / "meta" / "stats.json").read_text())
    exported = read_export(out)
    state = np.concatenate([e["state"] for e in exported.values()])
    valid = np.repeat(np.concatenate([e["hand_valid"] for e in exported.values()]), 51, axis=1)
    for key in ("mean", "std", "min", "max", "count"):
        assert np.asarray(stats["observation.state"][key]).shape == (102,)
    masked = np.ma.masked_array(state, ~valid)
    np.testing.assert_allclose(stats["observation.state"]["mean"], masked.mean(0).filled(0), atol=1e-5)
    np.testing.assert_allclose(stats["observation.state"]["std"], masked.std(0).filled(0), atol=1e-4)
    np.testing.assert_allclose(stats["observation.state"]["max"], masked.max(0).filled(0), atol=1e-6)
    assert np.asarray(stats[VIDEO_KEY]["mean"]).shape == (3, 1, 1)
    assert 0.0 <= np.min(stats[VIDEO_KEY]["min"]) <= np.max(stats[VIDEO_KEY]["max"]) <= 1.0


def test_a_killed_export_resumes_and_a_rerun_does_nothing(export):
    """The killed run's parts are kept as they were (their windows are not exported again); a
    third run into the same OUT changes nothing and says so."""
    out = export["out"]
    for path, mtime in export["parts_before"].items():
        assert path.stat().st_mtime_ns == mtime
    assert "windows ->" in export["resumed"].stdout
    ids = [e["window_id"] for p in (out / "parts").glob("*.json") for e in json.loads(p.read_text())["episodes"]]
    assert len(ids) == len(set(ids))
    files = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    # (In this process, conftest.run_job: with nothing to export the job starts no Ray.)
    again = run("--dataset", str(export["dataset"]), "--out", str(out))
    assert again.returncode == 0 and not again.ray, again.stderr[-3000:]
    assert "nothing to do" in again.stdout
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == files


def test_actions_in_the_declared_representation(tmp_path, annotated_dataset):
    """actor.representation=delta_euler: the actions are its step-relative wrist deltas, the
    state its absolute form; info.json names the numbers so; the same OUT refuses another
    representation in one line."""
    out = tmp_path / "delta"
    done = run("--dataset", str(annotated_dataset), "--out", str(out), "actor.representation=delta_euler")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["features"]["action"]["names"][:4] == ["left.wrist_dt.x", "left.wrist_dt.y", "left.wrist_dt.z",
                                                       "left.wrist_dr.euler0"]
    assert info["features"]["observation.state"]["names"][3] == "left.wrist_r.euler0"
    windows = dataset_windows(annotated_dataset)
    exported = read_export(out)
    assert set(exported) == set(windows)
    for window_id, got in exported.items():
        state, action = expected(windows[window_id], "delta_euler")
        np.testing.assert_allclose(got["state"], state, atol=1e-5)
        np.testing.assert_allclose(got["action"], action, atol=1e-5)
    refused = run("--dataset", str(annotated_dataset), "--out", str(out), "actor.representation=rot6d")
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert refused.stderr.strip().count("\n") == 0 and "representation delta_euler" in refused.stderr


def test_mistakes_are_refused_before_any_write(tmp_path, built_dataset):
    """A missing --dataset, a --data-root that is not there, and an --out that is a window
    dataset: one line each, exit 2, nothing written."""
    out = tmp_path / "never"
    missing = run("--dataset", str(tmp_path / "nope"), "--out", str(out))
    assert missing.returncode == 2 and "Traceback" not in missing.stderr
    assert missing.stderr.startswith("jobs/export_lerobot.py: --dataset") and "does not exist" in missing.stderr
    no_root = run("--dataset", str(built_dataset), "--out", str(out), "--data-root", str(tmp_path / "gone"))
    assert no_root.returncode == 2 and "--data-root" in no_root.stderr and "does not exist" in no_root.stderr
    onto = run("--dataset", str(built_dataset), "--out", str(built_dataset))
    assert onto.returncode == 2 and "is a window dataset" in onto.stderr
    assert not out.exists()


def test_a_relative_path_under_ray_job_submit_is_refused(monkeypatch, built_dataset):
    """Under `ray job submit --working-dir .` a relative --out would be written into Ray's
    temporary copy of the checkout and lost: refused in one line before any work. (In this
    process, conftest.run_job, with the job config Ray hands a job's entrypoint, naming the
    uploaded working directory: empire.cli.ray_job_working_dir. test_plan_cache submits a job
    with relative paths to the session's cluster.)"""
    monkeypatch.setenv("RAY_JOB_CONFIG_JSON_ENV_VAR",
                       json.dumps({"runtime_env": {"working_dir": "gcs://_ray_pkg_0123456789abcdef.zip"}}))
    done = run("--dataset", str(built_dataset), "--out", "runs/lerobot-rel")
    lines = [line for line in done.stderr.splitlines() if line.startswith("jobs/export_lerobot.py:")]
    assert done.returncode == 2 and len(lines) == 1 and "Traceback" not in done.stderr, done.stderr[-3000:]
    assert "--out runs/lerobot-rel is relative" in lines[0] and "Ray's uploaded copy" in lines[0]
    assert not (REPO / "runs" / "lerobot-rel").exists()


def _lerobot_reader_or_skip():
    """Ray's read_lerobot needs lerobot >= 0.5 (its LeRobotDatasetMetadata), torchcodec and PyAV;
    lerobot >= 0.5 requires Python >= 3.12 (PEP 695 syntax), so on this project's Python 3.11
    it cannot be imported."""
    try:
        import lerobot.datasets.dataset_metadata  # noqa: F401
        import av  # noqa: F401
        import torchcodec  # noqa: F401
    except (ImportError, SyntaxError) as e:
        pytest.skip(f"ray.data.read_lerobot cannot run here: {type(e).__name__}: {e} (lerobot>=0.5 needs "
                    f"Python>=3.12; this is {sys.version.split()[0]})")


def test_ray_read_lerobot_reads_every_window(export):
    """Ray's own reader: every row's state, action, task and frame are the export's, and the
    60-step action chunk from frame 0 (delta_timestamps) is the window's forecasting target."""
    _lerobot_reader_or_skip()
    import ray

    out, windows = export["out"], dataset_windows(export["dataset"])
    ray.init(ignore_reinit_error=True)  # the session's cluster (RAY_ADDRESS), or a local one
    try:
        rows = ray.data.read_lerobot(str(out)).take_all()
        chunks = ray.data.read_lerobot(str(out), delta_timestamps={"action": [k / FPS for k in range(FRAMES)]})
        first = [r for r in chunks.take_all() if int(r["frame_index"]) == 0]
    finally:
        ray.shutdown()
    exported = read_export(out)
    assert len(rows) == FRAMES * len(exported)
    for r in rows:
        w, k = windows[r["window_id"]], int(r["frame_index"])
        state, action = expected(w, "absolute")
        np.testing.assert_allclose(np.asarray(r["observation.state"]), state[k], atol=1e-6)
        np.testing.assert_allclose(np.asarray(r["action"]), action[k], atol=1e-6)
        assert r["task"] == w["caption"]
        assert np.abs(np.asarray(r[VIDEO_KEY], np.float64) - exported[r["window_id"]]["frames"][k]).mean() < 1.0
    assert len(first) == len(exported)
    for r in first:
        _, action = expected(windows[r["window_id"]], "absolute")
        np.testing.assert_allclose(np.asarray(r["action"]), action, atol=1e-6)
        assert not np.asarray(r["action_is_pad"]).any()
