"""Action representations: each converts a MANO state sequence and back exactly on valid frames,
across tracking gaps too; statistics per representation; the hand-swapping mirror."""

import json

import numpy as np
import pytest
import torch

from empire.hands.representation import REPRESENTATIONS, _rotations, mirror_states, representation


def _sequence(n=6, seed=0, p_valid=0.7):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n, 61, 2, 51)) * 0.6
    states[..., :3] = np.cumsum(rng.normal(size=(n, 61, 2, 3)) * 0.01, axis=1) + [0.0, 0.0, 0.4]
    valid = rng.random((n, 61, 2)) < p_valid
    valid[0, 0, 0] = False  # a hand not tracked at the observation: its deltas start at the origin
    valid[1, 10:30, 1] = False  # a long tracking gap
    return states, valid


def _same_poses(a, b, valid):
    """Translations and every rotation (as matrices: angles of one rotation can differ) agree."""
    ra = _rotations(a[..., 3:].reshape(*a.shape[:-1], 16, 3), "axis_angle")
    rb = _rotations(b[..., 3:].reshape(*b.shape[:-1], 16, 3), "axis_angle")
    return np.abs(a[..., :3] - b[..., :3])[valid].max(), np.abs(ra - rb)[valid].max()


@pytest.mark.parametrize("name", REPRESENTATIONS)
def test_round_trip_is_exact_on_valid_frames_across_gaps(name):
    rep = representation(name)
    states, valid = _sequence()
    state, actions = rep.encode(states, valid)
    assert state.shape == (6, 2, rep.dim) and actions.shape == (6, 60, 2, rep.dim)
    back = rep.decode(states[:, 0], valid[:, 0], actions, valid[:, 1:])
    translation, rotation = _same_poses(back, states[:, 1:], valid[:, 1:])
    assert translation < 1e-9 and rotation < 1e-9, (name, translation, rotation)
    np.testing.assert_allclose(rep.to_pose(state), rep.to_pose(rep.from_pose(states[:, 0])), atol=1e-9)


def test_deltas_skip_untracked_frames_instead_of_drifting():
    """After a gap the first valid delta is taken against the last valid frame, so chaining the
    deltas rebuilds the ground truth; chaining through the gap (the public code) would not."""
    rep = representation("delta_euler")
    states, valid = _sequence()
    _, actions = rep.encode(states, valid)
    after_gap = 30  # future frame index 29 is source frame 30, the first valid one after the gap
    assert valid[1, after_gap, 1] and not valid[1, after_gap - 1, 1]
    last_valid = max(t for t in range(after_gap) if valid[1, t, 1])
    np.testing.assert_allclose(actions[1, after_gap - 1, 1, :3],
                               states[1, after_gap, 1, :3] - states[1, last_valid, 1, :3])
    assert np.all(actions[1, 9:29, 1, :6] == 0.0)  # untracked frames carry no wrist delta
    # A hand never seen before its first valid frame: its first delta is its absolute pose.
    first = int(np.argmax(valid[0, 1:, 0]))
    np.testing.assert_allclose(actions[0, first, 0, :3], states[0, first + 1, 0, :3])


def test_a_forecast_decodes_with_every_frame_chained():
    rep = representation("delta_euler")
    states, _ = _sequence(p_valid=1.0)
    valid = np.ones((6, 61, 2), bool)
    _, actions = rep.encode(states, valid)
    translation, rotation = _same_poses(rep.decode(states[:, 0], valid[:, 0], actions), states[:, 1:], valid[:, 1:])
    assert translation < 1e-9 and rotation < 1e-9


def test_absolute_statistics_equal_the_datasets(annotated_dataset):
    from empire.data.schema import load_windows

    rows = list(load_windows(annotated_dataset, split="part1", columns=["states", "valid"]))
    batches = [(np.stack([r["states"] for r in rows[i:i + 3]]), np.stack([r["valid"] for r in rows[i:i + 3]]))
               for i in range(0, len(rows), 3)]  # streamed in several batches
    ours = representation("absolute").statistics(batches).to_json()
    dataset = json.loads((annotated_dataset / "statistics.json").read_text())
    for kind in ("state", "action"):
        np.testing.assert_allclose(ours[kind]["mean"], dataset[kind]["mean"], atol=1e-5)
        np.testing.assert_allclose(ours[kind]["std"], dataset[kind]["std"], rtol=1e-3, atol=1e-5)
        assert ours[kind]["count"] == dataset[kind]["count"]
    six = representation("rot6d").statistics(batches)
    assert six.mean("action").shape == (2, 99) and six.representation == "rot6d"


def test_mirrored_states_give_mirrored_joints_with_the_hands_swapped(mano_dir):
    """x -> -x, R -> M R M on every rotation, hands swapped: MANO's left hand is the mirror of the
    right, so the joints of the mirrored states are the mirrored joints, exactly."""
    from empire.hands.state import state_to_joints
    from empire.hands.state import load_two_hands

    hands = load_two_hands(str(mano_dir))
    states, valid = _sequence(n=2)
    states = states[:, :5]
    mirrored, swapped = mirror_states(states, valid[:, :5])
    with torch.no_grad():
        joints = state_to_joints(hands, torch.tensor(states, dtype=torch.float64).float()).double().numpy()
        flipped = state_to_joints(hands, torch.tensor(mirrored).float()).double().numpy()
    expected = joints[..., ::-1, :, :] * np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(flipped, expected, atol=2e-5)
    np.testing.assert_array_equal(swapped, valid[:, :5, ::-1])
    again, _ = mirror_states(mirrored, swapped)
    np.testing.assert_allclose(again, states, atol=1e-12)


def test_unknown_representation_is_refused_at_load():
    from empire.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="actor.representation 'quaternion' is not one of"):
        load_config("tiny", ["actor.representation=quaternion"])
