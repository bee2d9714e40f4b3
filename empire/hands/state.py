"""The per-frame two-hand state (docs/DATA_SCHEMA.md, "Hand state").

Per hand, 51 numbers, in the camera frame of the window's observation frame:
    [0:3]   wrist translation (m): the MANO root joint = the ARKit wrist position
    [3:6]   wrist rotation, axis-angle: ARKit wrist rotation @ the fitted ARKit->MANO rotation
            (MANO's `global_orient`, turning about the root joint)
    [6:51]  15 finger joints x 3, axis-angle relative to the parent (MANO `hand_pose`, the PCA
            mean included, i.e. smplx with `flat_hand_mean=True` semantics)
Both hands: (..., 2, 51), hand 0 = left. Joints follow from a state by `state_to_joints`.
"""

from __future__ import annotations

import numpy as np
import torch

from empire.geometry import axis_angle_to_matrix_np, matrix_to_axis_angle_np, slerp_rotations
from empire.hands.kinematics import ManoJoints
from empire.hands.mano import load_mano



def hand_state(wrist: np.ndarray, wrist_to_mano: np.ndarray, hand_pose: np.ndarray) -> np.ndarray:
    """(T, 2, 51) from ARKit wrist transforms (T, 2, 4, 4), the fit's rotation (2, 3) and pose (T, 2, 45)."""
    rotation = wrist[..., :3, :3] @ axis_angle_to_matrix_np(wrist_to_mano)[None]
    return np.concatenate([wrist[..., :3, 3], matrix_to_axis_angle_np(rotation), hand_pose], axis=-1)


def sample_states(states: np.ndarray, times: np.ndarray) -> np.ndarray:
    """States (T, 2, 51) at fractional frame times (K,): translations lerped, all 16 rotations slerped."""
    lo = np.floor(times).astype(int)
    hi = np.minimum(lo + 1, len(states) - 1)
    alpha = times - lo
    translation = (1 - alpha)[:, None, None] * states[lo, :, :3] + alpha[:, None, None] * states[hi, :, :3]
    r = axis_angle_to_matrix_np(states[..., 3:].reshape(*states.shape[:2], 16, 3))
    rotations = slerp_rotations(r[lo], r[hi], alpha)
    return np.concatenate([translation, matrix_to_axis_angle_np(rotations).reshape(len(times), 2, 48)], axis=-1)


def state_to_joints(hands: ManoJoints, state: torch.Tensor) -> torch.Tensor:
    """(..., 2, 21, 3) joints from (..., 2, 51) states, with a two-hand `ManoJoints` (left, right)."""
    joints = hands(state[..., 3:6], state[..., 6:51])
    return joints - joints[..., :1, :] + state[..., None, 0:3]


def load_two_hands(mano_dir: str, num_pca_comps: int = 15) -> ManoJoints:
    """The two-hand joints-only MANO (hand 0 = left) from a MANO folder (docs/HANDS.md)."""

    return ManoJoints([load_mano(mano_dir, side) for side in ("left", "right")], num_pca_comps)
