"""The evaluation's predictions table and the scores computed from it (docs/EVALUATION.md).

One schema for the writer (`EvaluateStage`) and the reader (`load_predictions`): per window the
oracle sample's and the deployable sample's joints, the ground truth, validity and the per-sample
errors of all K samples, so that every number of metrics.json is recomputed from this table alone
(`score_predictions`).

The system's one scoring: `window_record` (K samples -> errors on the scored pairs, the oracle
and deployable choices), `per_window` and `score_windows` (means over windows, overall and per
task). The evaluation job and Stage II's held-out eval.json both score through them, and every
JSON they write uses `summarise`'s words: `mpjpe_mm`, `wrist_mpjpe_mm`,
`finger_relative_mpjpe_mm`, `fde_mm` for the best-of-K (oracle) choice at the top level, the
same under `deployable`, `sample_mean`, `constant_pose` and `against_arkit`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa

from empire.eval.motion import METRICS, constant_pose_baseline, oracle_index, sample_errors, scored_pairs
from empire.layout import HORIZON

PREDICTIONS_VERSION = 1
ARRAYS = {  # column -> per-row shape
    "pred_joints": (HORIZON, 2, 21, 3),  # the best-of-K (oracle) sample, metres, camera frame
    "deployable_joints": (HORIZON, 2, 21, 3),  # the deployable sample (medoid; no ground truth)
    "gt_joints": (HORIZON, 2, 21, 3),  # the MANO joints of the dataset's states
    "arkit_joints": (HORIZON, 2, 21, 3),  # the tracked ARKit joints (the second table)
    "current_joints": (2, 21, 3),  # the joints at the observation (the constant-pose baseline)
    "valid": (HORIZON, 2),  # future (frame, hand) pairs with a tracked hand
    "current_valid": (2,),
}
SCHEMA = pa.schema(
    [pa.field("window_id", pa.string()), pa.field("task", pa.string()), pa.field("split", pa.string()),
     pa.field("plan", pa.string()), pa.field("closed", pa.bool_())]
    + [pa.field(name, pa.list_(pa.bool_() if "valid" in name else pa.float32())) for name in ARRAYS]
    + [pa.field(f"sample_{m}", pa.list_(pa.float32())) for m in METRICS]  # (K,) mm, every sample
    + [pa.field("oracle", pa.int32()), pa.field("deployable", pa.int32()),
       pa.field("stage_seconds", pa.list_(pa.float32()))],  # this window's share of each stage (STAGES)
    metadata={b"empire_predictions_version": str(PREDICTIONS_VERSION).encode()},
)


STAGES = ("preprocess", "depth", "plan", "actor", "joints")  # empire.inference.PlanThenAct's

# What another sampler changes in a window's row (empire.eval.protocols): its table
# (OUT/protocols/<name>/predictions.parquet) keeps these beside the window id; the rest (ground
# truth, validity, the plan) is the main table's, joined by window id (`with_protocol`).
SAMPLED = ("pred_joints", "deployable_joints", *(f"sample_{m}" for m in METRICS), "oracle", "deployable",
           "stage_seconds")
SAMPLED_SCHEMA = pa.schema([SCHEMA.field("window_id")] + [SCHEMA.field(n) for n in SAMPLED], metadata=SCHEMA.metadata)


def window_record(row: dict, plan: str, closed: bool, joints: np.ndarray, deployable: int,
                  stage_seconds: list[float]) -> dict:
    """One window's prediction record from its K sampled joint trajectories (K, 60, 2, 21, 3):
    every sample's errors on the scored pairs and the best-of-K (oracle) choice among them."""
    truth, valid = np.asarray(row["joints"])[1:], np.asarray(row["valid"])[1:]
    errors = sample_errors(joints, truth, scored_pairs(row["valid"]))
    oracle = oracle_index(errors)
    return {"window_id": row["window_id"], "task": row.get("task", ""), "split": row.get("split", ""), "plan": plan,
            "closed": bool(closed), "pred_joints": joints[oracle], "deployable_joints": joints[deployable],
            "gt_joints": truth, "arkit_joints": np.asarray(row["arkit_joints"])[1:],
            "current_joints": np.asarray(row["joints"])[0], "valid": valid,
            "current_valid": np.asarray(row["valid"])[0], **{f"sample_{m}": errors[m] for m in METRICS},
            "oracle": oracle, "deployable": int(deployable), "stage_seconds": np.asarray(stage_seconds, np.float32)}


def records_to_table(records: list[dict]) -> pa.Table:
    columns = {}
    for field in SCHEMA:
        values = [r[field.name] for r in records]
        if field.name in ARRAYS or field.name.startswith("sample_") or field.name == "stage_seconds":
            dtype = bool if "valid" in field.name else np.float32
            values = [np.asarray(v, dtype).reshape(-1) for v in values]
        columns[field.name] = pa.array(values, type=field.type)
    return pa.table(columns, schema=SCHEMA)


def load_predictions(path) -> Iterator[dict]:
    """Rows of a predictions.parquet folder (a path, a filesystem URI or a Store) or of one of
    its files, with arrays in their shapes."""
    from empire.storage import Store, as_store, is_uri

    if not isinstance(path, Store) and not is_uri(path) and Path(path).is_file():
        store, files = as_store(Path(path).parent), [Path(path).name]
    else:
        store = as_store(path)
        files = store.list("", ".parquet")
    if not files:
        raise FileNotFoundError(f"no prediction files in {store} (expected {store}/*.parquet)")
    for file in files:
        table = store.read_table(file)
        version = (table.schema.metadata or {}).get(b"empire_predictions_version", b"?").decode()
        if version != str(PREDICTIONS_VERSION):
            raise ValueError(f"{store}/{file} has predictions version {version}; this code reads {PREDICTIONS_VERSION}")
        for row in table.to_pylist():
            for name, shape in ARRAYS.items():
                if name in row:
                    row[name] = np.asarray(row[name], bool if "valid" in name else np.float32).reshape(shape)
            for m in METRICS:
                row[f"sample_{m}"] = np.asarray(row[f"sample_{m}"], np.float64)
            row["stage_seconds"] = dict(zip(STAGES, row["stage_seconds"]))
            yield row


def with_protocol(rows: list[dict], path) -> list[dict]:
    """The main table's rows with another sampler's SAMPLED columns (a protocol's
    predictions.parquet, written for the same windows): the rows that sampler scores."""
    sampled = {r["window_id"]: r for r in load_predictions(path)}
    if set(sampled) != {r["window_id"] for r in rows}:
        raise RuntimeError(f"{path} holds {len(sampled)} windows, the main predictions {len(rows)}: not the same windows")
    return [{**row, **sampled[row["window_id"]]} for row in rows]


# --------------------------------------------------------------------------- scores
KEYS = {"mpjpe": "mpjpe_mm", "wrist": "wrist_mpjpe_mm", "finger_relative": "finger_relative_mpjpe_mm",
        "fde": "fde_mm"}


def _mean(values: list[float]) -> float | None:
    finite = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def scored(row: dict) -> np.ndarray:
    """(60, 2) the pairs a prediction row is scored on (`empire.eval.motion.scored_pairs` of its
    validity at the observation and in the future)."""
    return scored_pairs(np.concatenate([row["current_valid"][None], row["valid"]]))


def per_window(row: dict) -> dict[str, dict[str, float]]:
    """A prediction row's errors: oracle and deployable from their joints (as the writer chose
    them), the sample mean from the per-sample errors, and the constant pose."""
    pairs = scored(row)
    oracle = sample_errors(row["pred_joints"][None], row["gt_joints"], pairs)
    deployable = sample_errors(row["deployable_joints"][None], row["gt_joints"], pairs)
    still_pairs = pairs & row["current_valid"][None]  # a hand not tracked now has no pose to hold
    still = sample_errors(constant_pose_baseline(row["current_joints"], len(row["gt_joints"])), row["gt_joints"],
                          still_pairs)
    arkit = {name: sample_errors(row[key][None], row["arkit_joints"], pairs)
             for name, key in (("oracle", "pred_joints"), ("deployable", "deployable_joints"))}
    return {"oracle": {m: float(oracle[m][0]) for m in METRICS},
            "deployable": {m: float(deployable[m][0]) for m in METRICS},
            "sample_mean": {m: float(np.mean(row[f"sample_{m}"])) for m in METRICS},
            "constant_pose": {m: float(still[m][0]) for m in METRICS},
            "arkit_oracle": {m: float(arkit["oracle"][m][0]) for m in METRICS},
            "arkit_deployable": {m: float(arkit["deployable"][m][0]) for m in METRICS}}


def summarise(scores: list[dict]) -> dict:
    """Means over windows, in metrics.json's keys: the oracle at the top level, the others below."""
    def block(choice: str) -> dict:
        return {KEYS[m]: _mean([s[choice][m] for s in scores]) for m in METRICS}

    out = block("oracle")
    out.update({"deployable": block("deployable"), "sample_mean": block("sample_mean"),
                "constant_pose": block("constant_pose"),
                "against_arkit": {"oracle": block("arkit_oracle"), "deployable": block("arkit_deployable")},
                "num_windows": sum(1 for s in scores if np.isfinite(s["oracle"]["mpjpe"])),
                "windows_without_valid_frames": sum(1 for s in scores if not np.isfinite(s["oracle"]["mpjpe"]))})
    return out


def score_windows(rows: list[dict]) -> dict:
    """The scores of prediction rows (records of `window_record`, or rows of the table) in
    metrics.json's words: `summarise` over all windows, and per task (`per_task`). The one
    scoring of the system: the evaluation's metrics.json and Stage II's held-out eval.json."""
    scores = [per_window(r) for r in rows]
    by_task: dict[str, list[dict]] = {}
    for row, score in zip(rows, scores):
        by_task.setdefault(row["task"], []).append(score)
    return {**summarise(scores), "per_task": {t: summarise(s) for t, s in sorted(by_task.items())}}


def score_predictions(rows: list[dict]) -> dict:
    """metrics.json's scores and the per-task table from prediction rows alone."""
    seconds = {stage: _mean([r["stage_seconds"][stage] for r in rows]) for stage in STAGES}
    scores = score_windows(rows)
    per_task = scores.pop("per_task")
    return {**scores, "s_per_window": sum(v or 0.0 for v in seconds.values()), "seconds_per_window": seconds,
            "per_task": per_task}


def anchor_wrists(joints: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Another method's samples (K, 60, 2, 21, 3) moved per hand so that the wrist of the hand's
    first valid frame sits on the ground truth's (the paper's wrist-anchored Being-H0 variant,
    for methods that see no current hand state)."""
    out = np.array(joints, np.float64, copy=True)
    for hand in range(valid.shape[1]):
        frames = np.nonzero(valid[:, hand])[0]
        if len(frames):
            first = frames[0]
            out[:, :, hand] += (truth[first, hand, 0] - out[:, first, hand, 0])[:, None, None, :]
    return out


def horizon_errors(rows: list[dict], which: str = "deployable_joints") -> np.ndarray:
    """(60,) mean MPJPE (mm) at each future frame over windows and their scored hands."""
    total, count = np.zeros(HORIZON), np.zeros(HORIZON)
    for row in rows:
        d = np.linalg.norm(row[which] - row["gt_joints"], axis=-1).mean(-1) * 1000  # (60, 2)
        pairs = scored(row)
        total += (d * pairs).sum(-1)
        count += pairs.sum(-1)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)
