"""The reader on the real EgoDex sample recordings."""

import numpy as np
import pytest
from conftest import SAMPLE_RECORDINGS

from empire.data import (
    HAND_JOINT_SUFFIXES,
    TRANSFORM_NAMES,
    RecordingError,
    fov_from_intrinsics,
    hand_joint_names,
    list_recordings,
    read_recording,
)

EGODEX_K = np.array([[736.6339, 0, 960], [0, 736.6339, 540], [0, 0, 1]], dtype=np.float32)


def test_lists_every_sample_recording(sample_root):
    found = {str(p.relative_to(sample_root)) for p in list_recordings(sample_root)}
    assert found == set(SAMPLE_RECORDINGS)


@pytest.mark.parametrize("relative", sorted(SAMPLE_RECORDINGS))
def test_structure_of_each_recording(sample_root, relative):
    frames, has_video = SAMPLE_RECORDINGS[relative]
    with read_recording(sample_root / relative) as rec:
        assert rec.num_frames == frames
        np.testing.assert_allclose(rec.intrinsics, EGODEX_K, rtol=1e-6)
        assert sorted(rec.transform_names) == list(TRANSFORM_NAMES)
        assert rec.has_video is has_video
        joints = rec.hand_joints()
        assert joints.shape == (frames, 2, 21, 3) and np.isfinite(joints).all()
        assert rec.hand_confidence().shape == (frames, 2, 21)
        if has_video:
            assert rec.num_video_frames == frames
            assert rec.video_size == (1920, 1080)
            rec.check_video()
        else:
            with pytest.raises(RecordingError, match=r"has no video \(\d\.mp4 is missing\)"):
                rec.check_video()
            with pytest.raises(RecordingError, match="has no video"):
                rec.frame(0)


def test_joint_names_follow_mano_openpose_order():
    names = hand_joint_names("right")
    assert names[0] == "rightHand"
    assert names[1:5] == ("rightThumbKnuckle", "rightThumbIntermediateBase", "rightThumbIntermediateTip", "rightThumbTip")
    assert names[5] == "rightIndexFingerKnuckle" and names[8] == "rightIndexFingerTip"
    assert names[17] == "rightLittleFingerKnuckle" and names[20] == "rightLittleFingerTip"
    assert not any("Metacarpal" in n for n in HAND_JOINT_SUFFIXES)
    with pytest.raises(ValueError):
        hand_joint_names("both")


def test_camera_frame_is_inverse_camera_times_world(sample_root):
    with read_recording(sample_root / "open_close/1.hdf5") as rec:
        world = rec.transforms_world("rightIndexFingerTip")
        camera = np.linalg.inv(rec.camera_to_world) @ world
        np.testing.assert_allclose(rec.transforms_camera("rightIndexFingerTip"), camera, atol=1e-9)
        np.testing.assert_allclose(rec.hand_joints()[:, 1, 8], camera[:, :3, 3], atol=1e-9)


def _inside_image(points, k, size=(1920, 1080)):
    u = k[0, 0] * points[..., 0] / points[..., 2] + k[0, 2]
    v = k[1, 1] * points[..., 1] / points[..., 2] + k[1, 2]
    return (u >= 0) & (u < size[0]) & (v >= 0) & (v < size[1]), u


def test_wrists_are_in_front_of_the_camera_and_project_into_the_image(sample_root):
    """Checks the camera convention: a y-up or transposed camera would put hands off-screen.

    Measured: wrists often sit just below the bottom edge while the hand is in view, so the
    wrist test pools frames; the middle knuckle (joint 9) is in the image nearly always.
    """
    pooled = []
    for relative in sorted(SAMPLE_RECORDINGS):
        with read_recording(sample_root / relative) as rec:
            joints = rec.hand_joints()
            assert (joints[..., 2] > 0).all(), relative
            wrist_inside, u = _inside_image(joints[:, :, 0], rec.intrinsics)
            assert wrist_inside.any(axis=1).mean() > 0.7, relative
            knuckle_inside, _ = _inside_image(joints[:, :, 9], rec.intrinsics)
            assert (knuckle_inside.mean(axis=0) > 0.5).all(), relative
            assert (u[:, 0] < u[:, 1]).mean() > 0.9  # hand 0 (left) left of hand 1 in the image
            pooled.append(wrist_inside.ravel())
    assert np.concatenate(pooled).mean() > 0.6  # measured 0.65


def test_confidences_are_those_of_the_file(sample_root):
    import h5py

    path = sample_root / "basic_pick_and_place/1.hdf5"
    with read_recording(path) as rec, h5py.File(path) as f:
        conf = rec.hand_confidence()
        np.testing.assert_array_equal(conf[:, 0, 0], f["confidences/leftHand"][:])
        np.testing.assert_array_equal(conf[:, 1, 20], f["confidences/rightLittleFingerTip"][:])
        assert rec.has_confidences


def test_description_follows_the_official_selection(sample_root):
    with read_recording(sample_root / "open_close/1.hdf5") as rec:  # reversible, which = '2'
        assert rec.attributes["llm_type"] == "reversible"
        assert rec.description == rec.attributes["llm_description2"]
    with read_recording(sample_root / "add_remove_lid/1.hdf5") as rec:  # reversible, which = '1'
        assert rec.description == rec.attributes["llm_description"]
    with read_recording(sample_root / "basic_pick_and_place/1.hdf5") as rec:  # reset
        assert rec.attributes["llm_type"] == "reset"
        assert rec.description.startswith("Pick up a grey iPhone")
        assert rec.attributes["llm_objects"] == ["iphone", "table", "box lid"]


def test_frames_decode_as_rgb_and_seek_exactly(sample_root):
    with read_recording(sample_root / "open_close/1.hdf5") as rec:
        sequential = [rec.frame(t) for t in range(12)]
        assert sequential[0].shape == (1080, 1920, 3) and sequential[0].dtype == np.uint8
        seeked = rec.frame(9)
        np.testing.assert_array_equal(seeked, sequential[9])
        last = rec.frame(rec.num_frames - 1)
        assert last.shape == (1080, 1920, 3)
        with pytest.raises(IndexError):
            rec.frame(rec.num_frames)


def test_fov_from_intrinsics():
    h, v = fov_from_intrinsics(EGODEX_K, 1920, 1080)
    assert h == pytest.approx(2 * np.arctan(960 / 736.6339))
    assert v == pytest.approx(2 * np.arctan(540 / 736.6339))


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(RecordingError, match="does not exist"):
        read_recording(tmp_path / "nope.hdf5")
