"""Motion forecasting metrics, as the public scorer computes them (paper, Experiment: Evaluation
Protocol and Metrics; docs/EVALUATION.md, "Metrics").

All in millimetres, in the camera frame of the observation, on the 21 joints of both hands
(ground truth and prediction both MANO joints). For one window and one sample, each scored
(frame, hand) pair (`scored_pairs`: the hand tracked then and in the frame before) has
    MPJPE            the mean over its 21 joints of || J_pred - J_true ||
    wrist            || J_pred - J_true || of joint 0
    finger-relative  the mean over joints 1-20 after subtracting the hand's wrist from each (the
                     wrist's zero is not counted)
and the window's value is the mean over its scored pairs; FDE is the MPJPE of each hand's last
scored frame, averaged over the hands that have one. A score is the mean over windows (windows
without a valid pair are left out and counted).

The actor is stochastic: K samples per window (K = 8 in the paper). Best-of-K picks, per window,
the sample with the lowest MPJPE against the ground truth and takes every other metric from
that sample: an oracle, reported as such, beside the deployable choice (the medoid: the sample
closest on average to the others, no ground truth) and the mean over samples. The choices and
their means over windows, in the words of every JSON the system writes, are
`empire.eval.predictions`'s.
"""

from __future__ import annotations

import numpy as np

METRICS = ("mpjpe", "wrist", "finger_relative", "fde")


def scored_pairs(valid: np.ndarray) -> np.ndarray:
    """The future (frame, hand) pairs a window is scored on, from its validity (..., 61, 2)
    (frame 0 = the observation) -> (..., 60, 2): the hand tracked in that frame and in the frame
    before (the observation, for the first). The public scorer's mask: its ground-truth actions
    are steps from the frame before, valid where both ends are tracked (the released
    human_dataset.py's `kept & kept_next`, scored by egodex_eval_utils.sample_joint_errors;
    docs/EVALUATION.md). Every score of the system (the evaluation's metrics.json, Stage II's
    eval.json) counts these pairs."""
    valid = np.asarray(valid, bool)
    return valid[..., 1:, :] & valid[..., :-1, :]


def sample_errors(pred: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> dict[str, np.ndarray]:
    """Per-sample errors (K,) in mm of predictions (K, T, 2, 21, 3) against truth (T, 2, 21, 3)
    (metres) over valid (T, 2) frame-hand pairs; NaN when no pair is valid."""
    pred, truth = np.asarray(pred, np.float64), np.asarray(truth, np.float64)
    valid = np.asarray(valid, bool)
    if pred.shape[1:] != truth.shape:
        raise ValueError(f"predictions {pred.shape} do not match ground truth {truth.shape} (K, T, 2, 21, 3)")
    k = len(pred)
    count = valid.sum()
    if not count:
        return {m: np.full(k, np.nan) for m in METRICS}
    distance = np.linalg.norm(pred - truth, axis=-1) * 1000  # (K, T, 2, 21)
    relative = np.linalg.norm((pred - pred[..., :1, :]) - (truth - truth[..., :1, :]), axis=-1)[..., 1:] * 1000
    pair = distance.mean(-1)  # (K, T, 2): MPJPE of each (frame, hand)
    w = valid.astype(np.float64)[None]
    hands = [h for h in range(valid.shape[1]) if valid[:, h].any()]
    last = {h: int(np.nonzero(valid[:, h])[0][-1]) for h in hands}
    return {
        "mpjpe": (pair * w).sum(axis=(1, 2)) / count,
        "wrist": (distance[..., 0] * w).sum(axis=(1, 2)) / count,
        "finger_relative": (relative.mean(-1) * w).sum(axis=(1, 2)) / count,
        "fde": np.mean([pair[:, last[h], h] for h in hands], axis=0),
    }


def medoid(pred: np.ndarray) -> int:
    """The sample (of (K, T, 2, 21, 3)) with the least mean joint distance to the others."""
    k = len(pred)
    flat = np.asarray(pred, np.float64).reshape(k, -1, 3)
    distances = np.linalg.norm(flat[:, None] - flat[None], axis=-1).mean(-1)  # (K, K)
    return int(np.argmin(distances.sum(1)))


def oracle_index(errors: dict[str, np.ndarray]) -> int:
    """The best-of-K sample: the lowest MPJPE against the ground truth."""
    return int(np.nanargmin(errors["mpjpe"])) if np.isfinite(errors["mpjpe"]).any() else 0


def constant_pose_baseline(current_joints: np.ndarray, horizon: int = 60) -> np.ndarray:
    """The hands stay where they are: (1, horizon, 2, 21, 3) from the current joints (2, 21, 3)."""
    return np.broadcast_to(np.asarray(current_joints)[None, None], (1, horizon, *np.shape(current_joints))).copy()
