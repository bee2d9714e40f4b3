"""The paper's analyses of an evaluation (Main results, "When does motion planning help?"; the
Part-1 ablations' seen/unseen split): plain functions of per-task scores.

- seen / unseen: windows of tasks that the training splits hold vs the others (means over windows);
- difficulty: tasks bucketed by a reference model's MPJPE (< 100, 100-175, >= 175 mm), with the
  mean difference ours - reference (negative: ours better) and how many tasks improve, and the
  Pearson correlation between the reference MPJPE and the difference (the paper's Table 3:
  r = -0.567 against its no-plan baseline).
"""

from __future__ import annotations

import numpy as np

BUCKETS = (("easy", 0.0, 100.0), ("medium", 100.0, 175.0), ("hard", 175.0, float("inf")))


def seen_unseen(scores: list[dict], tasks: list[str], training_tasks: set[str], choice: str = "oracle") -> dict:
    """Mean MPJPE of windows whose task was trained on vs not (per-window `per_window` scores)."""
    out = {}
    for name, keep in (("seen", lambda t: t in training_tasks), ("unseen", lambda t: t not in training_tasks)):
        values = [s[choice]["mpjpe"] for s, t in zip(scores, tasks) if keep(t) and np.isfinite(s[choice]["mpjpe"])]
        out[name] = {"windows": len(values), "tasks": len({t for t in tasks if keep(t)}),
                     "mpjpe_mm": float(np.mean(values)) if values else None}
    return out


def pearson(x: np.ndarray, y: np.ndarray) -> float | None:
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 2 or x.std() == 0 or y.std() == 0:
        return None
    return float(np.corrcoef(x, y)[0, 1])


def difficulty(ours: dict[str, float], reference: dict[str, float]) -> dict:
    """Per-task MPJPE of ours and of a reference model (task -> mm) on their common tasks."""
    tasks = sorted(t for t in ours if t in reference and ours[t] is not None and reference[t] is not None)
    ref = np.array([reference[t] for t in tasks])
    delta = np.array([ours[t] - reference[t] for t in tasks])
    out = {}
    for name, lo, hi in BUCKETS:
        inside = (ref >= lo) & (ref < hi)
        out[name] = {"range_mm": [lo, None if hi == float("inf") else hi], "tasks": int(inside.sum()),
                     "mean_delta_mm": float(delta[inside].mean()) if inside.any() else None,
                     "plan_helps": int((delta[inside] < 0).sum())}
    out["all"] = {"tasks": len(tasks), "mean_delta_mm": float(delta.mean()) if tasks else None,
                  "plan_helps": int((delta < 0).sum())}
    out["pearson_reference_vs_delta"] = pearson(ref, delta)
    out["delta"] = "ours - reference per task (negative: ours better); buckets by the reference's MPJPE"
    return out
