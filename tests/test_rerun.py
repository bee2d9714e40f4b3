"""Rerun recordings of evaluated windows (empire/viz/rerun.py, docs/RERUN.md), read back with
Rerun's own reader (`rerun.chunk.RrdReader`): a predictions row written and read back through
predictions.parquet, the real EgoDex sample's video frames and camera poses, and the evaluation
job with `eval.rerun=true`, whose recordings hold predictions.parquet's joints."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from empire.eval.predictions import HORIZON, load_predictions, records_to_table
from empire.eval.render import BONES
from empire.viz import rerun as viz

JOINT_ENTITIES = ("ground_truth", "deployable")


def read_rrd(path: Path) -> dict[str, dict]:
    """entity path -> {"static": {component: value}, "frames": {frame: {component: value}}},
    every chunk of the file's recording (Rerun's API: RrdReader -> LazyStore -> chunks)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert [r.application_id for r in reader.recordings()] == [viz.APPLICATION_ID]
    out: dict[str, dict] = {}
    for chunk in reader.store().stream():
        entity = out.setdefault(chunk.entity_path, {"static": {}, "frames": {}, "timelines": set()})
        batch = chunk.to_record_batch().to_pydict()
        components = [c for c in batch if ":" in c and not c.startswith("rerun.")]
        entity["timelines"].update(chunk.timeline_names)
        for i in range(chunk.num_rows):
            target = entity["static"] if chunk.is_static else entity["frames"].setdefault(batch["frame"][i], {})
            target.update({c: batch[c][i] for c in components if batch[c][i] is not None})
    return out


def one(component_value):
    """A component's single instance (a row holds a batch of them)."""
    assert len(component_value) == 1, component_value
    return component_value[0]


def positions(component_value) -> np.ndarray:
    return np.asarray(component_value, np.float32).reshape(-1, 3)


def window_of(row: dict, image: np.ndarray, intrinsics: np.ndarray, caption: str, **extra) -> dict:
    import cv2

    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    assert ok
    return {"window_id": row["window_id"], "image_jpeg": jpeg.tobytes(), "intrinsics": intrinsics,
            "caption": caption, **extra}


def a_predictions_row(tmp_path: Path, k: int = 4):
    """A predictions row as the evaluation writes and reads it (records_to_table ->
    predictions.parquet -> load_predictions), with its K samples; one hand untracked in some frames."""
    import pyarrow.parquet as pq

    rng = np.random.default_rng(3)
    samples = (rng.normal(0, 0.05, (k, HORIZON, 2, 21, 3)) + [0.0, 0.0, 0.4]).astype(np.float32)
    valid = np.ones((HORIZON, 2), bool)
    valid[10:20, 1] = False
    record = {"window_id": "part1/open_close/1:0", "task": "open_close", "split": "part1",
              "plan": "<cot>1. Reach the lid. 2. Lift it.</cot>", "closed": True, "pred_joints": samples[1],
              "deployable_joints": samples[2], "gt_joints": samples[0] + 0.01, "arkit_joints": samples[0],
              "current_joints": samples[0, 0], "valid": valid, "current_valid": np.array([True, False]),
              "sample_mpjpe": np.array([40.0, 20.0, 30.0, 50.0]), "sample_wrist": np.zeros(k),
              "sample_finger_relative": np.zeros(k), "sample_fde": np.zeros(k), "oracle": 1, "deployable": 2,
              "stage_seconds": np.zeros(5)}
    pq.write_table(records_to_table([record]), tmp_path / "predictions.parquet")
    row, = load_predictions(tmp_path / "predictions.parquet")
    return row, samples


def test_a_recording_holds_the_predictions_joints_frames_and_texts(tmp_path):
    row, samples = a_predictions_row(tmp_path)
    image = np.full((48, 64, 3), 90, np.uint8)
    intrinsics = np.array([[50.0, 0, 32], [0, 55.0, 24], [0, 0, 1]])
    window = window_of(row, image, intrinsics, "open the jar")
    path = viz.write_recording(tmp_path / "w.rrd", row, window, samples)
    got = read_rrd(path)

    # Entities: the camera, the image, texts, and both hands of ground truth, deployable, the
    # other K-1 samples (never the deployable one twice) and the current hands.
    hands = {f"/world/hands/{kind}/{side}" for kind in (*JOINT_ENTITIES, "sample_0", "sample_1", "sample_3", "current")
             for side in ("left", "right")}
    assert hands | {"/world", "/world/camera", "/world/camera/image", "/description", "/caption", "/plan"} <= set(got)
    assert "/world/hands/sample_2/left" not in got
    # Frames and units are stated in the file: OpenCV camera axes on the world and the camera.
    import rerun as rr

    rdf = [int(d.value) for d in rr.ViewCoordinates.RDF.coordinates]  # Right, Down, Forward
    assert got["/world"]["static"]["ViewCoordinates:xyz"] == [rdf]
    pinhole = got["/world/camera"]["static"]
    assert pinhole["Pinhole:camera_xyz"] == [rdf]
    np.testing.assert_allclose(np.asarray(pinhole["Pinhole:image_from_camera"]).reshape(3, 3).T, intrinsics)
    assert pinhole["Pinhole:resolution"] == [[64, 48]]
    text = one(got["/description"]["static"]["TextDocument:text"])
    assert "camera frame of the observation" in text and "metres" in text and "`left` = hand 0" in text
    assert one(got["/plan"]["static"]["TextDocument:text"]) == row["plan"]
    assert one(got["/caption"]["static"]["TextDocument:text"]) == "open the jar"

    # The timeline: the observation (frame 0) and 60 steps at 12 fps, no other timeline.
    for entity in ("/world/hands/deployable/left", "/world/hands/ground_truth/right", "/world/hands/sample_3/left"):
        assert sorted(got[entity]["frames"]) == list(range(1, HORIZON + 1)), entity
        assert got[entity]["timelines"] == {"frame", "time"}
    assert sorted(got["/world/camera/image"]["frames"]) == [0]  # no video: the observation stays

    # Joint positions are the predictions table's, unchanged; bones are the skeleton's.
    for f in range(HORIZON):
        for h, side in enumerate(("left", "right")):
            deployable = got[f"/world/hands/deployable/{side}"]["frames"][f + 1]
            np.testing.assert_array_equal(positions(deployable["Points3D:positions"]), row["deployable_joints"][f, h])
            truth = positions(got[f"/world/hands/ground_truth/{side}"]["frames"][f + 1]["Points3D:positions"])
            if row["valid"][f, h]:
                np.testing.assert_array_equal(truth, row["gt_joints"][f, h])
            else:  # untracked: the hand is shown as nothing
                assert truth.shape == (0, 3)
            np.testing.assert_array_equal(positions(got[f"/world/hands/sample_1/{side}"]["frames"][f + 1]
                                                    ["Points3D:positions"]), row["pred_joints"][f, h])
    strips = got["/world/hands/deployable/left"]["frames"][HORIZON]["LineStrips3D:strips"]
    np.testing.assert_array_equal(np.asarray(strips, np.float32),
                                  row["deployable_joints"][-1, 0][np.array(BONES)])
    # The current hands: static, only the one tracked at the observation.
    np.testing.assert_array_equal(positions(got["/world/hands/current/left"]["static"]["Points3D:positions"]),
                                  row["current_joints"][0])
    assert positions(got["/world/hands/current/right"]["static"]["Points3D:positions"]).shape == (0, 3)

    # Without the kept samples: the ground truth and the deployable sample, and the file says so.
    alone = read_rrd(viz.write_recording(tmp_path / "alone.rrd", row, window))
    assert not [e for e in alone if e.startswith("/world/hands/sample_")]
    assert "not in this recording" in one(alone["/description"]["static"]["TextDocument:text"])
    np.testing.assert_array_equal(positions(alone["/world/hands/deployable/right"]["frames"][7]["Points3D:positions"]),
                                  row["deployable_joints"][6, 1])


def test_a_recording_follows_the_video_and_its_camera(tmp_path, sample_root):
    """The real EgoDex sample: 60 video frames at the forecast's steps, each camera placed at its
    pose relative to the observation (the recording's own transforms)."""
    from empire.data.egodex import read_recording
    from empire.storage import Store

    row, samples = a_predictions_row(tmp_path)
    start, size = 3, (96, 54)
    window = window_of(row, np.zeros((54, 96, 3), np.uint8), np.eye(3), "", split=sample_root.name,
                       recording="open_close/1.hdf5", start_frame=start)
    video = viz.video_frames(Store(sample_root.parent), window, size)
    assert video is not None and len(video.images) == HORIZON and video.images[0].shape == (54, 96, 3)
    with read_recording(sample_root / "open_close" / "1.hdf5") as rec:
        cameras = rec.camera_to_world
        assert video.frames == [int(round(start + 2.5 * (f + 1))) for f in range(HORIZON)]
        np.testing.assert_allclose(video.camera_poses[-1], np.linalg.inv(cameras[start]) @ cameras[video.frames[-1]],
                                   atol=1e-9)
    path = viz.write_recording(tmp_path / "v.rrd", row, window, samples, video)
    got = read_rrd(path)
    assert sorted(got["/world/camera/image"]["frames"]) == list(range(HORIZON + 1))
    pose = got["/world/camera"]["frames"][HORIZON]
    np.testing.assert_allclose(np.asarray(pose["Transform3D:translation"]).reshape(3), video.camera_poses[-1][:3, 3],
                               atol=1e-6)
    assert "video frame at each step" in one(got["/description"]["static"]["TextDocument:text"])
    # No video for this recording name: the observation image alone.
    assert viz.video_frames(Store(sample_root.parent), {**window, "recording": "add_remove_lid/1.hdf5"}, size) is None


def test_the_evaluation_writes_a_recording_per_rendered_window(stage2_evaluation):
    """jobs/evaluate.py eval.renders=2 eval.rerun=true (conftest.stage2_evaluation: the session's
    trained actor on part1): one .rrd per rendered window, whose hands are predictions.parquet's
    and whose K samples are the ones the row was chosen from."""
    out = stage2_evaluation["out"]
    print(stage2_evaluation["stdout"])  # what a user sees (pytest -rP shows it)
    rows = sorted(load_predictions(out / "predictions.parquet"), key=lambda r: r["window_id"])
    recordings = sorted((out / "rerun").glob("*.rrd"))
    assert [p.stem for p in recordings] == [viz.file_name(r["window_id"]) for r in rows[:2]]
    assert f"rerun: 2 recordings in {out / 'rerun'}; open one with: rerun {recordings[0]}" in stage2_evaluation["stdout"]
    assert sorted(p.stem for p in (out / "renders").glob("*.png") if not p.stem.endswith("_video")) == \
        [p.stem for p in recordings]  # the same windows as the renders
    k = 8  # the tiny preset's eval.num_samples
    for row, path in zip(rows, recordings):
        got = read_rrd(path)
        samples = {e.split("/")[3] for e in got if e.startswith("/world/hands/sample_")}
        assert samples == {f"sample_{s}" for s in range(k) if s != row["deployable"]}
        for kind, column in (("deployable", "deployable_joints"), ("ground_truth", "gt_joints")):
            for h, side in enumerate(("left", "right")):
                frames = got[f"/world/hands/{kind}/{side}"]["frames"]
                assert sorted(frames) == list(range(1, HORIZON + 1))
                for f in range(HORIZON):
                    if kind == "deployable" or row["valid"][f, h]:
                        np.testing.assert_array_equal(positions(frames[f + 1]["Points3D:positions"]), row[column][f, h])
        if row["oracle"] != row["deployable"]:  # the best of K is one of the other samples, as in the table
            oracle = got[f"/world/hands/sample_{row['oracle']}/left"]["frames"]
            np.testing.assert_array_equal(positions(oracle[HORIZON]["Points3D:positions"]), row["pred_joints"][-1, 0])
        assert one(got["/plan"]["static"]["TextDocument:text"]) == (row["plan"] or viz.NO_PLAN)
        # The synthetic recordings have videos: the image follows them.
        assert sorted(got["/world/camera/image"]["frames"]) == list(range(HORIZON + 1))
