"""Episodes and forecasting windows on the real sample, on synthetic data and on damaged files."""

import dataclasses

import h5py
import numpy as np
import pytest
from conftest import SAMPLE_RECORDINGS

from empire.data import list_recordings, read_recording, windows_from_recording
from empire.data.synthetic import load_annotations
from empire.data.windows import (
    sample_at,
    sample_transforms_at,
    slerp_rotations,
    split_episodes,
    summarize,
    window_starts,
)


def expected_windows(num_frames: int, window_frames: int = 150) -> int:
    """One episode: windows start every 150 frames and need frames s .. s + 150."""
    return max(0, (num_frames - 1) // window_frames)


def test_real_sample_yields_the_windows_its_lengths_and_videos_imply(sample_root, tiny_config):
    # 94 and 126 frames: shorter than one window (151 frames). 160 and 171: one window each.
    # 266 and 666 frames have no video, so with the default require_video they give none.
    results = {str(p.relative_to(sample_root)): windows_from_recording(p, tiny_config.data, root=sample_root)
               for p in list_recordings(sample_root)}
    counts = {k: len(r.windows) for k, r in results.items()}
    assert counts == {"add_remove_lid/0.hdf5": 0, "add_remove_lid/1.hdf5": 0, "basic_pick_and_place/0.hdf5": 0,
                      "basic_pick_and_place/1.hdf5": 1, "open_close/1.hdf5": 1, "insert_remove/1.hdf5": 0}
    reasons = {k: [s.reason for s in r.skipped] for k, r in results.items()}
    assert "has 94 frames, shorter than one window" in reasons["add_remove_lid/0.hdf5"][0]
    assert "has 126 frames, shorter than one window" in reasons["basic_pick_and_place/0.hdf5"][0]
    assert "has no video (1.mp4 is missing)" in reasons["insert_remove/1.hdf5"][0]
    assert "has no video (1.mp4 is missing)" in reasons["add_remove_lid/1.hdf5"][0]
    assert all(len(r.episodes) == 1 for k, r in results.items() if r.num_frames)  # continuous tracking
    summary = summarize(list(results.values()))
    assert summary["windows"] == 2 and summary["recordings_seen"] == 6 and summary["recordings_used"] == 2
    assert summary["recordings_skipped"] == 4


def test_without_video_requirement_every_long_recording_counts(sample_root, tiny_config):
    data = dataclasses.replace(tiny_config.data, require_video=False)
    total = 0
    for relative, (frames, _) in SAMPLE_RECORDINGS.items():
        result = windows_from_recording(sample_root / relative, data)
        assert len(result.windows) == expected_windows(frames), relative
        total += len(result.windows)
    assert total == 7  # 1 (266) + 1 (160) + 1 (171) + 4 (666)
    starts = [w.start_frame for w in windows_from_recording(sample_root / "insert_remove/1.hdf5", data).windows]
    assert starts == [0, 150, 300, 450]


def test_the_public_codes_grid_starts_on_the_12_fps_frames(sample_root, tiny_config):
    """`data.window_grid=target_fps`: a window starts on every source frame of the 12 fps grid
    rounded onto 30 fps, rint(2.5 k) (the public code's start-frame filter), not every 5th."""
    data = dataclasses.replace(tiny_config.data, window_grid="target_fps")
    assert window_starts((0, 170), data) == [0, 2, 5, 8, 10, 12, 15, 18]
    assert window_starts((3, 176), data) == [5, 8, 10, 12, 15, 18, 20, 22, 25]  # the recording's grid, not e0's
    assert window_starts((0, 150), data) == []  # 151 frames needed
    counts = {}
    for video in (True, False):
        data = dataclasses.replace(tiny_config.data, require_video=video, window_grid="target_fps")
        results = {r: windows_from_recording(sample_root / r, data) for r in SAMPLE_RECORDINGS}
        counts[video] = sum(len(r.windows) for r in results.values())
        for relative, (frames, _) in SAMPLE_RECORDINGS.items():
            starts = [w.start_frame for w in results[relative].windows]
            grid = [int(t) for t in np.rint(2.5 * np.arange(400)) if t < frames - 150]
            assert starts == grid[:len(starts)], relative  # every grid frame, from the first
    assert counts == {True: 13, False: 267}  # docs/WINDOWS.md's table
    with pytest.raises(ValueError, match="data.window_grid 'every' is not one of"):
        dataclasses.replace(tiny_config.data, window_grid="every")


def test_a_5_frame_stride_overlaps_windows(sample_root, tiny_config):
    counts = {}
    for video in (True, False):
        data = dataclasses.replace(tiny_config.data, require_video=video, window_stride_frames=5)
        results = {r: windows_from_recording(sample_root / r, data) for r in SAMPLE_RECORDINGS}
        counts[video] = sum(len(r.windows) for r in results.values())
        for relative, (frames, _) in SAMPLE_RECORDINGS.items():
            starts = [w.start_frame for w in results[relative].windows]
            assert starts == list(range(0, frames - 150, 5))[:len(starts)]
            if not video or relative in ("basic_pick_and_place/1.hdf5", "open_close/1.hdf5"):
                assert len(starts) == ((frames - 151) // 5 + 1 if frames >= 151 else 0), relative
        ids = [w.window_id for r in results.values() for w in r.windows]
        assert len(set(ids)) == len(ids)
    assert counts == {True: 7, False: 135}  # docs/WINDOWS.md's table; stride 150 gives 2 and 7
    with pytest.raises(ValueError, match="data.window_stride_frames=-5"):
        dataclasses.replace(tiny_config.data, window_stride_frames=-5)


def test_window_contents_on_real_data(sample_root, tiny_config):
    path = sample_root / "open_close/1.hdf5"
    (window,) = windows_from_recording(path, tiny_config.data).windows
    assert window.window_id == "egodex-sample/open_close/1:0"
    assert (window.split, window.task, window.start_frame) == ("egodex-sample", "open_close", 0)
    assert window.joints.shape == (61, 2, 21, 3) and window.wrist.shape == (61, 2, 4, 4)
    assert window.valid.shape == (61, 2) and window.valid.dtype == bool
    assert window.source_joints.shape == (151, 2, 21, 3)
    assert window.future_joints.shape == (60, 2, 21, 3)
    assert window.image_size == (1920, 1080)
    with read_recording(path) as rec:
        joints = rec.hand_joints()
        cam = rec.camera_to_world
        # The current state is the observation frame's own camera-frame skeleton.
        np.testing.assert_allclose(window.joints[0], joints[0], atol=1e-5)
        # Future sample k = 2 is source frame 5, moved into frame 0's camera frame.
        world = np.einsum("ij,hkj->hki", cam[5][:3, :3], joints[5]) + cam[5][:3, 3]
        in_first = np.einsum("ij,hkj->hki", np.linalg.inv(cam[0])[:3, :3], world) + np.linalg.inv(cam[0])[:3, 3]
        np.testing.assert_allclose(window.joints[2], in_first, atol=1e-5)
        # Sample k = 1 lies half-way between source frames 2 and 3.
        np.testing.assert_allclose(window.joints[1], (window.source_joints[2] + window.source_joints[3]) / 2, atol=1e-6)
        assert window.description == rec.description
    np.testing.assert_allclose(window.sample_times, np.arange(61) * 2.5)
    assert window.valid.all()  # this recording is tracked throughout
    # Wrist transform translation is joint 0.
    np.testing.assert_allclose(window.wrist[:, :, :3, 3], window.joints[:, :, 0], atol=1e-5)


def test_synthetic_windows_match_the_ground_truth_sidecar(synthetic_root, tiny_config):
    annotations = load_annotations(synthetic_root)
    made = {}
    for path in list_recordings(synthetic_root):
        result = windows_from_recording(path, tiny_config.data, root=synthetic_root)
        # Nothing skipped but the generator's tracking gaps between episodes.
        assert all(s.window_id is None and "belong to no episode" in s.reason for s in result.skipped)
        assert len(result.skipped) == len(result.episodes) - 1
        # Count implied by the length: each episode holds floor((len - 1) / 150) windows.
        assert len(result.windows) == sum(expected_windows(e1 - e0) for e0, e1 in result.episodes)
        made.update({w.window_id: w for w in result.windows})
    assert set(made) == set(annotations)
    assert len(made) >= 4
    recordings_with_two_episodes = {w.recording for w in made.values() if w.episode == 1}
    assert recordings_with_two_episodes, "the synthetic data should exercise episode splitting"


def test_episode_rule_cuts_at_tracking_gaps_and_camera_jumps(tiny_config):
    cfg = tiny_config.data
    valid = np.ones((400, 2), dtype=bool)
    camera = np.tile(np.eye(4), (400, 1, 1))
    assert split_episodes(valid, camera, cfg) == [(0, 400)]
    valid[100:110] = False  # shorter than episode_gap_frames: not a cut
    assert split_episodes(valid, camera, cfg) == [(0, 400)]
    valid[200:230] = False
    assert split_episodes(valid, camera, cfg) == [(0, 200), (230, 400)]
    camera[300:, 0, 3] = 1.0  # a 1 m relocalisation jump
    assert split_episodes(valid, camera, cfg) == [(0, 200), (230, 300), (300, 400)]
    assert window_starts((0, 301), cfg) == [0, 150]
    assert window_starts((0, 300), cfg) == [0]


def test_interpolation_helpers():
    values = np.arange(10.0)[:, None] * np.array([1.0, 2.0])
    np.testing.assert_allclose(sample_at(values, np.array([0.0, 2.5, 9.0])), [[0, 0], [2.5, 5.0], [9, 18]])
    angle = np.pi / 2
    rz = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    half = slerp_rotations(np.eye(3)[None], rz[None], np.array([0.5]))[0]
    q = np.pi / 4
    np.testing.assert_allclose(half, [[np.cos(q), -np.sin(q), 0], [np.sin(q), np.cos(q), 0], [0, 0, 1]], atol=1e-12)
    transforms = np.stack([np.eye(4), np.eye(4)])
    transforms[1, :3, :3], transforms[1, :3, 3] = rz, [1.0, 0, 0]
    mid = sample_transforms_at(transforms, np.array([0.5]))[0]
    np.testing.assert_allclose(mid[:3, 3], [0.5, 0, 0])
    np.testing.assert_allclose(mid[:3, :3] @ mid[:3, :3].T, np.eye(3), atol=1e-12)


# -- damaged files: each is skipped with a reason naming the file ---------------------------------
def _skip_reasons(path, cfg):
    result = windows_from_recording(path, cfg)
    assert not result.windows
    assert result.skipped and all(s.source == str(path) for s in result.skipped)
    return " | ".join(str(s) for s in result.skipped)


def test_missing_camera_transform(sample_copy, tiny_config):
    path = sample_copy("open_close/1.hdf5")
    with h5py.File(path, "a") as f:
        del f["transforms/camera"]
    assert "has no /transforms/camera" in _skip_reasons(path, tiny_config.data)


def test_wrong_shapes(sample_copy, tiny_config):
    path = sample_copy("open_close/1.hdf5")
    with h5py.File(path, "a") as f:
        data = f["transforms/leftIndexFingerTip"][:]
        del f["transforms/leftIndexFingerTip"]
        f["transforms/leftIndexFingerTip"] = data[:100]
    reason = _skip_reasons(path, tiny_config.data)
    assert "/transforms/leftIndexFingerTip has shape (100, 4, 4), expected (171, 4, 4)" in reason
    path = sample_copy("basic_pick_and_place/1.hdf5")
    with h5py.File(path, "a") as f:
        del f["camera/intrinsic"]
        f["camera/intrinsic"] = np.eye(4, dtype=np.float32)
    assert "/camera/intrinsic has shape (4, 4), expected (3, 3)" in _skip_reasons(path, tiny_config.data)


def test_nan_joints(sample_copy, tiny_config):
    path = sample_copy("open_close/1.hdf5")
    with h5py.File(path, "a") as f:
        for side in ("left", "right"):
            f[f"transforms/{side}Hand"][:120] = np.nan
    reason = _skip_reasons(path, tiny_config.data)
    assert "frames 0-119 belong to no episode: neither hand valid for 120 frames" in reason
    assert "NaN joints" in reason and "episode 0 (frames 120-170) is shorter than one window" in reason
    # A short NaN run (below the episode gap) at the observation frame: that window is skipped.
    path = sample_copy("open_close/1.hdf5")
    with h5py.File(path, "a") as f:
        for side in ("left", "right"):
            f[f"transforms/{side}Hand"][:10] = np.nan
    result = windows_from_recording(path, tiny_config.data)
    assert not result.windows and len(result.skipped) == 1
    assert result.skipped[0].window_id == "split/open_close/1:0"
    assert "no valid hand in the observation frame (low confidence or NaN joints)" in result.skipped[0].reason
    # NaN in only a few frames of one hand: the window stays, those frames are masked out.
    path = sample_copy("basic_pick_and_place/1.hdf5")
    with h5py.File(path, "a") as f:
        f["transforms/leftHand"][40:50] = np.nan
    (window,) = windows_from_recording(path, tiny_config.data).windows
    assert not window.source_valid[40:50, 0].any() and window.source_valid[40:50, 1].all()
    assert np.isfinite(window.joints).all()


def test_nan_camera(sample_copy, tiny_config):
    path = sample_copy("open_close/1.hdf5")
    with h5py.File(path, "a") as f:
        f["transforms/camera"][10] = np.nan
    assert "/transforms/camera is NaN or infinite in 1 frames (first 10)" in _skip_reasons(path, tiny_config.data)


def test_truncated_hdf5(sample_copy, tiny_config):
    path = sample_copy("open_close/1.hdf5")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    assert "cannot open as HDF5" in _skip_reasons(path, tiny_config.data)


def test_missing_and_short_video(sample_copy, tiny_config):
    import cv2

    path = sample_copy("open_close/1.hdf5")
    path.with_suffix(".mp4").unlink()
    assert "has no video (1.mp4 is missing)" in _skip_reasons(path, tiny_config.data)

    path = sample_copy("basic_pick_and_place/1.hdf5")
    with read_recording(path) as rec:
        frames = [rec.frame(t) for t in range(100)]
    writer = cv2.VideoWriter(str(path.with_suffix(".mp4")), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (1920, 1080))
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    assert "video 1.mp4 has 100 frames, the HDF5 has 160" in _skip_reasons(path, tiny_config.data)

    path = sample_copy("basic_pick_and_place/1.hdf5")
    data = path.with_suffix(".mp4").read_bytes()
    path.with_suffix(".mp4").write_bytes(data[: len(data) // 2])
    reason = _skip_reasons(path, tiny_config.data)
    assert "video 1.mp4" in reason and ("cannot be opened" in reason or "does not decode" in reason
                                         or "frames, the HDF5 has" in reason)


def test_recording_without_confidences_uses_finiteness(sample_copy, tiny_config):
    path = sample_copy("open_close/1.hdf5")
    with h5py.File(path, "a") as f:
        del f["confidences"]
    with read_recording(path) as rec:
        assert not rec.has_confidences
        assert (rec.hand_confidence() == 1).all()
    (window,) = windows_from_recording(path, tiny_config.data).windows
    assert window.valid.all()


def test_one_bad_file_does_not_stop_the_others(sample_copy, tiny_config):
    good = sample_copy("open_close/1.hdf5")
    bad = sample_copy("basic_pick_and_place/1.hdf5")
    bad.write_bytes(b"not an hdf5 file")
    results = [windows_from_recording(p, tiny_config.data) for p in list_recordings(good.parents[1])]
    summary = summarize(results)
    assert summary["windows"] == 1 and summary["recordings_skipped"] == 1
    assert summary["skipped"][0]["source"].endswith("basic_pick_and_place/1.hdf5")
