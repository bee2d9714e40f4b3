"""Motion forecasting metrics (paper, Experiment: Evaluation Protocol and Metrics).

All in millimetres, in the camera frame of the observation, on the 21 joints of both hands:
    MPJPE            mean over valid future frames, hands and joints of || J_pred - J_true ||
    wrist MPJPE      the same on joint 0 only
    finger-relative  the same after subtracting each hand's wrist from all its joints
A window's error averages its valid (frame, hand) pairs; a score averages windows (windows with
no valid future frame are left out and counted). The actor is stochastic: K samples per window
(K = 8 in the paper). Best-of-K picks, per window, the sample with the lowest MPJPE against the
ground truth: an oracle, reported as such, beside a choice without ground truth (the medoid:
the sample closest on average to the other samples).
"""

from __future__ import annotations

import numpy as np

METRICS = ("mpjpe", "wrist", "finger_relative")


def sample_errors(pred: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> dict[str, np.ndarray]:
    """Per-sample errors (K,) in mm of predictions (K, T, 2, 21, 3) against truth (T, 2, 21, 3)
    (metres) over valid (T, 2) frame-hand pairs; NaN when no pair is valid."""
    pred, truth = np.asarray(pred, np.float64), np.asarray(truth, np.float64)
    valid = np.asarray(valid, bool)
    if pred.shape[1:] != truth.shape:
        raise ValueError(f"predictions {pred.shape} do not match ground truth {truth.shape} (K, T, 2, 21, 3)")
    distance = np.linalg.norm(pred - truth, axis=-1) * 1000  # (K, T, 2, 21)
    relative = np.linalg.norm((pred - pred[..., :1, :]) - (truth - truth[..., :1, :]), axis=-1) * 1000
    count = valid.sum()
    if not count:
        return {m: np.full(len(pred), np.nan) for m in METRICS}
    w = valid.astype(np.float64)[None, :, :, None]
    return {
        "mpjpe": (distance * w).sum(axis=(1, 2, 3)) / (count * 21),
        "wrist": (distance[..., 0] * w[..., 0]).sum(axis=(1, 2)) / count,
        "finger_relative": (relative * w).sum(axis=(1, 2, 3)) / (count * 21),
    }


def medoid(pred: np.ndarray) -> int:
    """The sample (of (K, T, 2, 21, 3)) with the least mean joint distance to the others."""
    k = len(pred)
    flat = np.asarray(pred, np.float64).reshape(k, -1, 3)
    distances = np.linalg.norm(flat[:, None] - flat[None], axis=-1).mean(-1)  # (K, K)
    return int(np.argmin(distances.sum(1)))


def window_scores(pred: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> dict[str, dict[str, float]]:
    """One window's errors: best-of-K (oracle), the medoid sample, and the mean over samples."""
    errors = sample_errors(pred, truth, valid)
    best, chosen = int(np.nanargmin(errors["mpjpe"])) if np.isfinite(errors["mpjpe"]).any() else 0, medoid(pred)
    return {"best_of_k": {m: float(errors[m][best]) for m in METRICS},
            "medoid": {m: float(errors[m][chosen]) for m in METRICS},
            "sample_mean": {m: float(np.mean(errors[m])) for m in METRICS}}


def aggregate(scores: list[dict], tasks: list[str]) -> dict:
    """Mean over windows of `window_scores` results, overall and per task."""
    def mean(rows: list[dict]) -> dict:
        out = {}
        for choice in ("best_of_k", "medoid", "sample_mean"):
            values = {m: [r[choice][m] for r in rows if np.isfinite(r[choice][m])] for m in METRICS}
            out[choice] = {m: float(np.mean(v)) if v else None for m, v in values.items()}
        out["windows"] = sum(1 for r in rows if np.isfinite(r["best_of_k"]["mpjpe"]))
        out["windows_without_valid_frames"] = len(rows) - out["windows"]
        return out

    by_task: dict[str, list[dict]] = {}
    for score, task in zip(scores, tasks):
        by_task.setdefault(task, []).append(score)
    return {"all": mean(scores), "per_task": {t: mean(rows) for t, rows in sorted(by_task.items())}}


def constant_pose_baseline(current_joints: np.ndarray, horizon: int = 60) -> np.ndarray:
    """The hands stay where they are: (1, horizon, 2, 21, 3) from the current joints (2, 21, 3)."""
    return np.broadcast_to(np.asarray(current_joints)[None, None], (1, horizon, *np.shape(current_joints))).copy()
