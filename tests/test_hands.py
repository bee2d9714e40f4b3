"""MANO loading, the synthetic MANO-format asset, the joints-only forward pass and the fit."""

import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse
import torch

from conftest import SAMPLE_RECORDINGS
from empire.config import load_config
from empire.data import read_recording
from empire.hands.fit import HandFitter, wrist_frame_targets
from empire.hands.kinematics import ManoJoints
from empire.hands.mano import (
    FINGERTIP_VERTICES,
    MANO_KEYS,
    MANO_SHAPES,
    MANO_TO_OPENPOSE,
    ManoFileError,
    load_mano,
    load_mano_pickle,
)
from empire.hands.state import hand_state, sample_states, state_to_joints

PARENTS_21 = [0, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19]


def test_asset_is_in_the_official_format(mano_dir):
    for name in ("MANO_RIGHT.pkl", "MANO_LEFT.pkl"):
        with open(mano_dir / name, "rb") as f:
            raw = pickle.load(f, encoding="latin1")
        assert set(MANO_KEYS) <= set(raw)
        assert scipy.sparse.issparse(raw["J_regressor"])
        for key, shape in MANO_SHAPES.items():
            assert raw[key].shape == shape, key
        assert raw["f"].dtype == np.uint32 and raw["kintree_table"][0, 0] == 4294967295
        assert raw["v_template"].dtype == np.float64


def test_smplx_loads_the_asset(mano_dir):
    smplx = pytest.importorskip("smplx")
    for is_rhand in (True, False):
        model = smplx.MANO(str(mano_dir), is_rhand=is_rhand, use_pca=True, num_pca_comps=15)
        out = model(betas=torch.zeros(1, 10), global_orient=torch.zeros(1, 3), hand_pose=torch.zeros(1, 15))
        assert out.vertices.shape == (1, 778, 3) and out.joints.shape == (1, 16, 3)


def test_chumpy_pickles_load_without_chumpy(tmp_path, mano_dir):
    """The official files pickle chumpy `Ch` objects; write one such file and read it back."""
    raw = load_mano_pickle(mano_dir / "MANO_RIGHT.pkl")
    fake = types.ModuleType("chumpy.ch")

    class Ch:  # what chumpy pickles: the object's __dict__, the array under 'x'
        def __init__(self, x):
            self.x = x

        def __reduce_ex__(self, protocol):
            return (object.__new__, (Ch,), {"x": self.x, "_dirty_vars": set(), "_itr": None})

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    fake.Ch = Ch
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = types.ModuleType("chumpy"), fake
    try:
        record = {k: (Ch(v) if k in ("v_template", "shapedirs", "posedirs", "weights") else v) for k, v in raw.items()}
        record["J_regressor"] = scipy.sparse.csc_matrix(raw["J_regressor"])
        with open(tmp_path / "MANO_RIGHT.pkl", "wb") as f:
            pickle.dump(record, f, protocol=2)
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]
    assert b"chumpy.ch" in (tmp_path / "MANO_RIGHT.pkl").read_bytes()
    loaded = load_mano_pickle(tmp_path / "MANO_RIGHT.pkl")
    for key in MANO_KEYS:
        np.testing.assert_array_equal(loaded[key], raw[key])


def test_bad_mano_files_are_clear_errors(tmp_path, mano_dir):
    with pytest.raises(ManoFileError, match="no MANO_LEFT.pkl in"):
        load_mano(tmp_path, "left")
    raw = load_mano_pickle(mano_dir / "MANO_RIGHT.pkl")
    del raw["posedirs"]
    with open(tmp_path / "MANO_RIGHT.pkl", "wb") as f:
        pickle.dump(raw, f)
    with pytest.raises(ManoFileError, match="lacks posedirs"):
        load_mano(tmp_path, "right")
    (tmp_path / "MANO_LEFT.pkl").write_bytes(b"garbage")
    with pytest.raises(ManoFileError, match="cannot be unpickled"):
        load_mano(tmp_path, "left")


def test_left_model_is_the_mirror_of_the_right(mano_dir):
    right, left = load_mano(mano_dir, "right"), load_mano(mano_dir, "left")
    m = np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(left.v_template, right.v_template * m)
    # The loader's sign fix makes shape blend shapes mirror too (the official left file's quirk).
    np.testing.assert_allclose(left.shapedirs, right.shapedirs * m[None, :, None])
    raw_left = load_mano_pickle(mano_dir / "MANO_LEFT.pkl")
    np.testing.assert_allclose(raw_left["shapedirs"][:, 0], right.shapedirs[:, 0])
    # Mirrored poses give mirrored joints.
    rng = np.random.default_rng(0)
    pose = torch.tensor(rng.normal(0, 0.4, size=(16, 48)))
    mirror_pose = pose * torch.tensor([1.0, -1.0, -1.0]).repeat(16)
    jr = ManoJoints(right, dtype=torch.float64)(pose[:, :3], pose[:, 3:])
    jl = ManoJoints(left, dtype=torch.float64)(mirror_pose[:, :3], mirror_pose[:, 3:])
    np.testing.assert_allclose(jl.numpy(), jr.numpy() * m, atol=1e-9)


@pytest.mark.parametrize("side", ["right", "left"])
def test_joints_only_forward_equals_smplx(mano_dir, side):
    smplx = pytest.importorskip("smplx")
    model = smplx.MANO(str(mano_dir), is_rhand=side == "right", use_pca=True, num_pca_comps=15, flat_hand_mean=False)
    ours = ManoJoints(load_mano(mano_dir, side), num_pca_comps=15)
    torch.manual_seed(0)
    for scale in (0.5, 1.5):
        g, pca, transl = torch.randn(256, 3), torch.randn(256, 15) * scale, torch.randn(256, 3) * 0.2
        out = model(betas=torch.zeros(256, 10), global_orient=g, hand_pose=pca, transl=transl)
        reference = torch.cat([out.joints, out.vertices[:, list(FINGERTIP_VERTICES)]], 1)[:, list(MANO_TO_OPENPOSE)]
        mine = ours.forward_pca(g, pca, transl)
        assert (mine - reference).abs().max().item() < 1e-5
    both = ManoJoints([load_mano(mano_dir, "left"), load_mano(mano_dir, "right")])
    h = 0 if side == "left" else 1
    stacked = both.forward_pca(torch.stack([g, g], 1), torch.stack([pca, pca], 1), torch.stack([transl, transl], 1))
    assert (stacked[:, h] - mine).abs().max().item() < 1e-6


@pytest.fixture(scope="module")
def dense_skinning_mano_dir(mano_dir, tmp_path_factory):
    """The asset with every fingertip skinned to several joints, the root among them.

    The stand-in skins each tip to its last joint only; MANO's weights may spread wider, and
    the hand-written skinning (and its backward) must handle any weights, the root's included.
    """
    out = tmp_path_factory.mktemp("dense_mano")
    rng = np.random.default_rng(3)
    for name in ("MANO_RIGHT.pkl", "MANO_LEFT.pkl"):
        with open(mano_dir / name, "rb") as f:
            raw = pickle.load(f, encoding="latin1")
        weights = raw["weights"].copy()
        for v in FINGERTIP_VERTICES:
            row = weights[v] + rng.uniform(0.0, 0.3, size=16) * (rng.uniform(size=16) < 0.4)
            row[0] += 0.1
            weights[v] = row / row.sum()
        with open(out / name, "wb") as f:
            pickle.dump({**raw, "weights": weights}, f, protocol=2)
    return out


@pytest.mark.parametrize("side", ["right", "left"])
def test_joints_only_forward_equals_smplx_with_dense_tip_skinning(dense_skinning_mano_dir, side):
    smplx = pytest.importorskip("smplx")
    model = smplx.MANO(str(dense_skinning_mano_dir), is_rhand=side == "right", use_pca=True, num_pca_comps=15,
                       flat_hand_mean=False)
    ours = ManoJoints(load_mano(dense_skinning_mano_dir, side), num_pca_comps=15)
    assert 0 in ours.skin_list and len(ours.skin_list) > 5
    torch.manual_seed(1)
    g, pca = torch.randn(128, 3), torch.randn(128, 15)
    out = model(betas=torch.zeros(128, 10), global_orient=g, hand_pose=pca)
    reference = torch.cat([out.joints, out.vertices[:, list(FINGERTIP_VERTICES)]], 1)[:, list(MANO_TO_OPENPOSE)]
    assert (ours.forward_pca(g, pca) - reference).abs().max().item() < 1e-5


@pytest.mark.parametrize("skinning", ["asset", "dense"])
def test_hand_written_backward_matches_finite_differences(mano_dir, dense_skinning_mano_dir, skinning):
    folder = mano_dir if skinning == "asset" else dense_skinning_mano_dir
    both = ManoJoints([load_mano(folder, "left"), load_mano(folder, "right")], dtype=torch.float64)
    torch.manual_seed(0)
    pose = (torch.randn(3, 2, 45, dtype=torch.float64) * 0.7).requires_grad_(True)
    orient = torch.randn(3, 2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p, g: both(g, p), (pose, orient))
    # At the zero pose every angle is at Rodrigues' +1e-8 guard.
    zero = torch.zeros(2, 2, 45, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p: both(None, p), (zero,))


def _arkit_bone_lengths(sample_root):
    lengths = []
    for relative in SAMPLE_RECORDINGS:
        with read_recording(sample_root / relative) as rec:
            j = rec.hand_joints()
        lengths.append(np.linalg.norm(j[:, :, 1:] - j[:, :, PARENTS_21[1:]], axis=-1).reshape(-1, 20))
    return np.concatenate(lengths).mean(0)


def test_rest_skeleton_is_proportioned_like_arkit(mano_dir, sample_root):
    layer = ManoJoints(load_mano(mano_dir, "right"), dtype=torch.float64)
    zero = torch.zeros(1, 45, dtype=torch.float64)
    rest = layer(torch.zeros(1, 3, dtype=torch.float64), zero)[0].numpy()
    ours = np.linalg.norm(rest[1:] - rest[PARENTS_21[1:]], axis=-1)
    np.testing.assert_allclose(ours, _arkit_bone_lengths(sample_root), atol=0.002)


def _smooth_pca_sequences(rng, n, t, k=15, amplitude=0.5, period=45):
    """Minimum-jerk moves between random poses every 1.5 s (45 frames): hand-like speeds.

    The paper's smoothness weight (0.2, on the pose parameters) biases fast motion: measured
    mean errors 0.39 / 0.54 / 1.06 mm for moves every 60 / 45 / 30 frames.
    """
    keys = rng.normal(0, amplitude, size=(n, 2, t // period + 2, k))
    u = (np.arange(t) % period) / period
    s = u ** 3 * (10 - 15 * u + 6 * u ** 2)
    i = np.arange(t) // period
    return keys[:, :, i] * (1 - s)[:, None] + keys[:, :, i + 1] * s[:, None]


def test_fit_recovers_mano_generated_sequences(mano_dir):
    cfg = load_config("paper").hands  # 500 iterations, lr 0.01, weights 100 / 0.2
    fitter = HandFitter({s: load_mano(mano_dir, s) for s in ("left", "right")}, cfg)
    rng = np.random.default_rng(1)
    n, t = 4, 151
    rotation = torch.tensor(rng.normal(size=(n, 2, 3)), dtype=torch.float32)
    pca = torch.tensor(_smooth_pca_sequences(rng, n, t), dtype=torch.float32)
    with torch.no_grad():
        targets = fitter.local_joints(rotation, pca).numpy()
    mask = np.ones(targets.shape[:-1], dtype=bool)
    mask[0, 0, 40:60] = False  # an untracked stretch: bridged by the smoothness term
    result = fitter.fit(targets, mask)
    error_mm = result.error * 1000
    assert np.isnan(error_mm[0, 0, 40:60]).all()
    assert np.nanmean(error_mm) <= 1.0, np.nanmean(error_mm)
    assert np.nanpercentile(error_mm, 95) <= 2.5
    assert result.hand_pose.shape == (n, 2, t, 45) and result.joints.shape == (n, 2, t, 21, 3)


def test_a_sequences_fit_does_not_depend_on_its_batch(mano_dir, sample_root):
    """The build fits the windows in batches whose composition follows the cluster (one node or
    two, which windows arrive together): each window's fit must come out the same, to the bit."""
    cfg = load_config("paper")
    fitter = HandFitter({s: load_mano(mano_dir, s) for s in ("left", "right")}, cfg.hands)
    targets, masks = [], []
    for path in [p for p, (frames, _) in SAMPLE_RECORDINGS.items() if frames >= 151][:3]:
        with read_recording(sample_root / path) as rec:
            transforms, confidence = rec.hand_transforms()[:151], rec.hand_confidence()[:151]
        targets.append(np.moveaxis(wrist_frame_targets(transforms[..., :3, 3], transforms[:, :, 0]), 1, 0))
        masks.append(np.moveaxis(confidence >= cfg.hands.min_joint_confidence, 1, 0))
    targets, masks = np.stack(targets), np.stack(masks)
    together = fitter.fit(targets, masks, iterations=100)  # the divergence showed within 100
    for part in (slice(0, 1), slice(1, 3), slice(2, 3)):
        alone = fitter.fit(targets[part], masks[part], iterations=100)
        for name in ("wrist_to_mano", "pca", "hand_pose", "joints", "error", "final_loss"):
            np.testing.assert_array_equal(getattr(alone, name), getattr(together, name)[part], err_msg=name)


def test_fit_on_real_recordings_and_hand_state(mano_dir, sample_root):
    cfg = load_config("paper")
    fitter = HandFitter({s: load_mano(mano_dir, s) for s in ("left", "right")}, cfg.hands)
    with read_recording(sample_root / "open_close/1.hdf5") as rec:
        transforms = rec.hand_transforms()[:151]
        confidence = rec.hand_confidence()[:151]
    joints, wrist = transforms[..., :3, 3], transforms[:, :, 0]
    targets = np.moveaxis(wrist_frame_targets(joints, wrist), 1, 0)[None]
    mask = np.moveaxis(confidence >= cfg.hands.min_joint_confidence, 1, 0)[None]
    result = fitter.fit(targets, mask)
    error_mm = result.error[0] * 1000
    per_hand = np.nanmean(error_mm, axis=(1, 2))
    print(f"real fit error (mm) left {per_hand[0]:.2f} right {per_hand[1]:.2f}; "
          f"p95 {np.nanpercentile(error_mm[0], 95):.2f} / {np.nanpercentile(error_mm[1], 95):.2f}")
    assert (per_hand < 12).all()  # a public EgoDex fitter reports about 8 mm

    state = hand_state(wrist, result.wrist_to_mano[0], np.moveaxis(result.hand_pose[0], 0, 1))
    assert state.shape == (151, 2, 51)
    np.testing.assert_allclose(state[..., :3], joints[:, :, 0], atol=1e-6)  # wrist = ARKit wrist
    with torch.no_grad():
        from_state = state_to_joints(fitter.hands, torch.tensor(state, dtype=torch.float32)).numpy()
    fitted_camera = np.einsum("thij,thkj->thki", wrist[..., :3, :3], np.moveaxis(result.joints[0], 0, 1)) \
        + wrist[:, :, None, :3, 3]
    np.testing.assert_allclose(from_state, fitted_camera, atol=1e-5)
    sampled = sample_states(state, np.arange(61) * 2.5)
    np.testing.assert_allclose(sampled[::2], state[::5], atol=1e-5)
