"""What the actor predicts: a MANO state sequence in one of three action representations.

A window's hand states (docs/DATA_SCHEMA.md, `states` (61, 2, 51): frame 0 the current state
s_0, frames 1..60 the future) are turned into the actor's state vector (2, d) and actions
(60, 2, d), per hand (0 = left), and back:

    absolute     [t (3), wrist axis-angle (3), 15 fingers axis-angle (45)]          d = 51
    rot6d        [t (3), wrist 6D (6), 15 fingers 6D (90)]                          d = 99
                 (6D = the first two columns of the rotation matrix, Zhou et al. 2019:
                 continuous, unlike axis-angle at pi)
    delta_euler  [t_k - t_ref (3), R_k R_ref^T as Euler (3), 15 fingers Euler (45)]  d = 51
                 (the public code: step-relative wrist deltas, rotations as scipy's extrinsic
                 'xyz' Euler angles, finger joints absolute)

The state vector is the current state in the same representation's absolute form
(delta_euler: translation, wrist Euler, finger Euler). Deltas are taken against the last
*valid* frame of the hand (s_0 when it is valid; the origin and the identity when the hand
has not been seen yet), not against the frame before: across a tracking gap the public code
chains deltas through untracked frames and its ground truth drifts, while this chain rebuilds
every valid frame exactly. An invalid frame decodes to the pose it holds from the last valid
one. Each representation has its wrist and finger parts (`wrist`, `fingers`), which the
per-component flow loss weighs separately.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from empire.data.statistics import Moments, NormalisationStatistics
from empire.layout import STATE_DIM

REPRESENTATIONS = ("absolute", "rot6d", "delta_euler")
EULER = "xyz"  # scipy's lowercase: extrinsic x, then y, then z (the public code's)


def _rotations(vectors: np.ndarray, kind: str) -> np.ndarray:
    """(..., 3) axis-angle, Euler or (..., 6) 6D -> (..., 3, 3) matrices."""
    flat = vectors.reshape(-1, vectors.shape[-1]).astype(np.float64)
    if kind == "axis_angle":
        m = Rotation.from_rotvec(flat).as_matrix()
    elif kind == "euler":
        m = Rotation.from_euler(EULER, flat).as_matrix()
    else:  # 6D: Gram-Schmidt on the two columns
        a, b = flat[:, :3], flat[:, 3:]
        x = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
        b = b - (x * b).sum(-1, keepdims=True) * x
        y = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
        m = np.stack([x, y, np.cross(x, y)], axis=-1)
    return m.reshape(*vectors.shape[:-1], 3, 3)


def _vectors(matrices: np.ndarray, kind: str) -> np.ndarray:
    """(..., 3, 3) matrices -> axis-angle (..., 3), Euler (..., 3) or 6D (..., 6)."""
    flat = matrices.reshape(-1, 3, 3)
    if kind == "six_d":
        out = np.concatenate([flat[:, :, 0], flat[:, :, 1]], axis=-1)
    else:
        rotation = Rotation.from_matrix(flat)
        if kind == "axis_angle":
            out = rotation.as_rotvec()
        else:
            with warnings.catch_warnings():  # gimbal lock: the angles differ, the rotation does not
                warnings.simplefilter("ignore", UserWarning)
                out = rotation.as_euler(EULER)
    return out.reshape(*matrices.shape[:-2], out.shape[-1])


@dataclass(frozen=True)
class Representation:
    name: str
    dim: int  # numbers per hand
    wrist: slice  # translation + wrist rotation
    fingers: slice
    rotation: str  # how each rotation is written: axis_angle, six_d or euler
    relative_wrist: bool  # wrist as step-relative deltas against the last valid frame

    @property
    def rotation_size(self) -> int:
        return 6 if self.rotation == "six_d" else 3

    # ---- a pose (..., 51) <-> this representation's absolute form (..., dim)
    def from_pose(self, pose: np.ndarray) -> np.ndarray:
        if self.rotation == "axis_angle":
            return np.asarray(pose, np.float64)
        r = _rotations(np.asarray(pose)[..., 3:].reshape(*pose.shape[:-1], 16, 3), "axis_angle")
        return np.concatenate([pose[..., :3], _vectors(r, self.rotation).reshape(*pose.shape[:-1], -1)], -1)

    def to_pose(self, x: np.ndarray) -> np.ndarray:
        if self.rotation == "axis_angle":
            return np.asarray(x, np.float64)
        r = _rotations(x[..., 3:].reshape(*x.shape[:-1], 16, self.rotation_size), self.rotation)
        return np.concatenate([x[..., :3], _vectors(r, "axis_angle").reshape(*x.shape[:-1], 48)], -1)

    # ---- a window: states (..., 61, 2, 51) -> state (..., 2, dim), actions (..., 60, 2, dim)
    def encode(self, states: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        states = np.asarray(states, np.float64)
        valid = np.asarray(valid, bool)
        state = self.from_pose(states[..., 0, :, :])
        if not self.relative_wrist:
            return state, self.from_pose(states[..., 1:, :, :])
        actions = self.from_pose(states[..., 1:, :, :])  # fingers absolute; the wrist is replaced
        t_ref, r_ref = self._start(states[..., 0, :, :], valid[..., 0, :])
        rotations = _rotations(states[..., 1:, :, 3:6], "axis_angle")
        for k in range(actions.shape[-3]):
            ok = valid[..., k + 1, :]
            t_k, r_k = states[..., k + 1, :, :3], rotations[..., k, :, :, :]
            delta_r = r_k @ np.swapaxes(r_ref, -1, -2)
            actions[..., k, :, :3] = np.where(ok[..., None], t_k - t_ref, 0.0)
            actions[..., k, :, 3:6] = np.where(ok[..., None], _vectors(delta_r, "euler"), 0.0)
            t_ref = np.where(ok[..., None], t_k, t_ref)
            r_ref = np.where(ok[..., None, None], r_k, r_ref)
        return state, actions

    def decode(self, state: np.ndarray, state_valid: np.ndarray, actions: np.ndarray,
               valid: np.ndarray | None = None) -> np.ndarray:
        """Actions (..., 60, 2, dim) -> MANO states (..., 60, 2, 51). `state` is s_0 as a pose
        (..., 2, 51) with its validity (..., 2), from which deltas start; `valid` (..., 60, 2)
        says which frames the deltas chain through (None: every frame, as a forecast is)."""
        actions = np.asarray(actions, np.float64)
        if not self.relative_wrist:
            return self.to_pose(actions)
        poses = self.to_pose(actions)  # fingers; the wrist is rebuilt along the chain
        t_ref, r_ref = self._start(np.asarray(state, np.float64), np.asarray(state_valid, bool))
        deltas = _rotations(actions[..., 3:6], "euler")
        for k in range(actions.shape[-3]):
            ok = np.ones(actions.shape[:-3] + (2,), bool) if valid is None else np.asarray(valid, bool)[..., k, :]
            t_k = t_ref + actions[..., k, :, :3]
            r_k = deltas[..., k, :, :, :] @ r_ref
            t_ref = np.where(ok[..., None], t_k, t_ref)
            r_ref = np.where(ok[..., None, None], r_k, r_ref)
            poses[..., k, :, :3] = t_ref
            poses[..., k, :, 3:6] = _vectors(r_ref, "axis_angle")
        return poses

    @staticmethod
    def _start(state: np.ndarray, state_valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The chain's first reference: s_0 where the hand is tracked, else origin and identity."""
        t = np.where(state_valid[..., None], state[..., :3], 0.0)
        r = np.where(state_valid[..., None, None], _rotations(state[..., 3:6], "axis_angle"), np.eye(3))
        return t, r

    # ---- normalisation statistics of this representation
    def statistics(self, batches) -> NormalisationStatistics:
        """Gaussian statistics of state and actions over valid frames, from an iterable of
        (states (N, 61, 2, 51), valid (N, 61, 2)) batches, in one streaming pass: each batch's
        moments merged into the others' (empire.data.statistics), per hand x `dim`."""
        total = NormalisationStatistics(Moments.empty(2, self.dim), Moments.empty(2, self.dim))
        windows = 0
        for states, valid in batches:
            state, actions = self.encode(states, valid)
            valid = np.asarray(valid, bool)
            windows += len(states)
            total = total.merge(NormalisationStatistics(Moments.of(state, valid[:, 0]), Moments.of(actions, valid[:, 1:])))
        layout = f"per hand (0 = left, 1 = right) x {self.dim} ({self.name}, empire.hands.representation)"
        return NormalisationStatistics(total.state, total.action, self.name, {"windows": windows, "layout": layout})


_TABLE = {
    "absolute": Representation("absolute", STATE_DIM, slice(0, 6), slice(6, 51), "axis_angle", False),
    "rot6d": Representation("rot6d", 3 + 16 * 6, slice(0, 9), slice(9, 99), "six_d", False),
    "delta_euler": Representation("delta_euler", STATE_DIM, slice(0, 6), slice(6, 51), "euler", True),
}
assert tuple(_TABLE) == REPRESENTATIONS


def representation(name: str) -> Representation:
    if name not in _TABLE:
        raise ValueError(f"unknown action representation '{name}'; one of {list(REPRESENTATIONS)}")
    return _TABLE[name]


# ---- the hand-swapping horizontal flip (a training augmentation)
MIRROR_AXIS_ANGLE = np.array([1.0, -1.0, -1.0])  # M R M with M = diag(-1, 1, 1), in axis-angle


def mirror_states(states: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States (..., 2, 51) and validity (..., 2) of the horizontally mirrored view: x -> -x in
    the camera frame (an image flipped about its principal point), every rotation R -> M R M
    (axis-angle (a, b, c) -> (a, -b, -c)), and the hands swapped: a mirrored right hand is a
    left hand (MANO's left model is the mirror of the right). The public code mirrors the wrist
    only and leaves the finger angles as they are; mirroring them too keeps the joints exact."""
    out = np.array(states, np.float64, copy=True)
    out[..., 0] *= -1.0
    rotations = out[..., 3:].reshape(*out.shape[:-1], 16, 3) * MIRROR_AXIS_ANGLE
    out[..., 3:] = rotations.reshape(*out.shape[:-1], 48)
    return out[..., ::-1, :].copy(), np.asarray(valid)[..., ::-1].copy()
