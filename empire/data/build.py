"""The stages of the dataset build, as plain functions and callable classes (no Ray here).

`jobs/build_dataset.py` composes them with Ray Data:

    recording path --window_rows--> window rows --FitStage--> + MANO states --DepthStage--> + depth
    features --finish_rows--> Parquet rows (empire.data.schema) and quarantine entries

Rows flowing between stages share one flat layout, so a batch is a dict of equal-length arrays:
`window_id`, `source`, `reason` (empty unless quarantined) and `payload` (the pickled window
dict; empty for a quarantined row). A quarantined row passes through every later stage as is,
so counts in = windows out + quarantined.
"""

from __future__ import annotations

import logging
import pickle
from pathlib import Path

import numpy as np

from empire.config import DataConfig, HandsConfig
from empire.data.egodex import fov_from_intrinsics, read_recording
from empire.data.windows import windows_from_recording
from empire.depth import DepthFeatureEncoder
from empire.hands.fit import HandFitter, window_fit_inputs
from empire.hands.mano import load_mano
from empire.hands.state import hand_state, sample_states, state_to_joints
from empire.images import decode_jpeg, encode_jpeg

logger = logging.getLogger(__name__)

ROW_KEYS = ("window_id", "source", "reason", "payload")


def _row(window_id: str, source: str, reason: str = "", payload: dict | None = None) -> dict:
    return {"window_id": window_id, "source": source, "reason": reason,
            "payload": pickle.dumps(payload, protocol=5) if payload is not None else b""}


def window_rows(path: str, root: str, cfg: DataConfig) -> list[dict]:
    """Stage 1: one recording -> a row per window (observation image encoded) or per skip."""
    import cv2

    result = windows_from_recording(path, cfg, root=root)
    rows = [_row(s.window_id or "", s.source, s.reason) for s in result.skipped]
    if not result.windows:
        return rows
    with read_recording(path) as rec:
        for w in result.windows:
            try:
                image = rec.frame(w.start_frame)
            except Exception as e:  # noqa: BLE001 - a bad frame quarantines its window only
                rows.append(_row(w.window_id, result.source, f"observation frame {w.start_frame} unreadable: {e}"))
                continue
            scale = cfg.observation_width / image.shape[1]
            size = (cfg.observation_width, int(round(image.shape[0] * scale)))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            k = w.intrinsics.astype(np.float64).copy()
            k[:2] *= np.array([[size[0] / w.image_size[0]], [size[1] / w.image_size[1]]])
            rows.append(_row(w.window_id, result.source, payload={
                "window_id": w.window_id, "split": w.split, "task": w.task, "recording": w.recording,
                "episode": w.episode, "start_frame": w.start_frame, "description": w.description,
                "image_jpeg": encode_jpeg(image, cfg.jpeg_quality), "image_width": size[0], "image_height": size[1],
                "intrinsics": k.astype(np.float32), "fov": np.array(fov_from_intrinsics(k, *size), np.float32),
                "arkit_joints": w.joints, "valid": w.valid, "sample_offsets": w.sample_times - w.start_frame,
                "source_joints": w.source_joints, "source_wrist": w.source_wrist,
                "source_confidence": w.source_confidence, "source_valid": w.source_valid,
                "caption": "", "plan": "",
            }))
    return rows


def _split_batch(batch: dict) -> tuple[list[int], list[dict]]:
    keep = [i for i, reason in enumerate(batch["reason"]) if not reason]
    return keep, [pickle.loads(batch["payload"][i]) for i in keep]


def _store(batch: dict, index: int, payload: dict | None, reason: str = "") -> None:
    batch["payload"][index] = pickle.dumps(payload, protocol=5) if payload is not None else b""
    batch["reason"][index] = reason


def _as_lists(batch: dict) -> dict:
    return {k: list(batch[k]) for k in ROW_KEYS}


def _as_arrays(batch: dict) -> dict:
    return {k: np.array(batch[k], dtype=object) for k in ROW_KEYS}


class FitStage:
    """Stage 2: MANO fit of both hands of every window in a batch (one sequence fit each).

    Adds `states` (61, 2, 51) and `joints` (61, 2, 21, 3) at target fps, the fit error per
    hand (mm) and the per-joint errors for the manifest's statistics.
    """

    def __init__(self, mano_dir: str, hands_cfg: HandsConfig, threads: int = 0):
        import torch

        if threads:
            torch.set_num_threads(threads)
        self.cfg = hands_cfg
        self.fitter = HandFitter({s: load_mano(mano_dir, s) for s in ("left", "right")}, hands_cfg)

    def __call__(self, batch: dict) -> dict:
        import torch

        batch = _as_lists(batch)
        keep, windows = _split_batch(batch)
        if not windows:
            return _as_arrays(batch)
        inputs = [window_fit_inputs(w["source_joints"], w["source_wrist"], w["source_valid"], w["source_confidence"],
                                    self.cfg.min_joint_confidence) for w in windows]
        targets, mask = (np.stack(a) for a in zip(*inputs))
        result = self.fitter.fit(targets, mask)
        for n, (index, w) in enumerate(zip(keep, windows)):
            source_states = hand_state(w["source_wrist"], result.wrist_to_mano[n], np.moveaxis(result.hand_pose[n], 0, 1))
            states = sample_states(source_states, w.pop("sample_offsets")).astype(np.float32)
            with torch.no_grad():
                joints = state_to_joints(self.fitter.hands, torch.from_numpy(states)).numpy()
            errors = result.error[n]  # (2, T, 21), NaN where masked
            with np.errstate(invalid="ignore"):
                w["fit_error_mm"] = np.array([np.nanmean(e) if np.isfinite(e).any() else np.nan for e in errors],
                                             np.float32) * 1000
            w["fit_errors"] = [e[np.isfinite(e)].astype(np.float32) for e in errors]
            for key in ("source_joints", "source_wrist", "source_confidence", "source_valid"):
                w.pop(key)
            w["states"], w["joints"] = states, joints.astype(np.float32)
            _store(batch, index, w)
        return _as_arrays(batch)


class DepthStage:
    """Stage 3: depth features of each window's observation image."""

    def __init__(self, encoder_path: str, grid: int, layer: int = -1, threads: int = 0):
        import torch

        if threads:
            torch.set_num_threads(threads)
        self.encoder = DepthFeatureEncoder(encoder_path, grid=grid, layer=layer)

    def __call__(self, batch: dict) -> dict:
        batch = _as_lists(batch)
        keep, windows = _split_batch(batch)
        if windows:
            features = self.encoder(np.stack([decode_jpeg(w["image_jpeg"]) for w in windows]))
            for index, w, f in zip(keep, windows, features):
                w["depth_features"] = f.astype(np.float16)
                w["depth_shape"] = np.array(f.shape, np.int32)
                _store(batch, index, w)
        return _as_arrays(batch)


def finish_rows(rows: list[dict]) -> tuple[list[dict], list[dict], dict[str, list[np.ndarray]]]:
    """Final rows -> (window rows for the schema, quarantine entries, fit errors per hand)."""
    windows, quarantine = [], []
    errors: dict[str, list[np.ndarray]] = {"left": [], "right": []}
    for row in rows:
        if row["reason"]:
            quarantine.append({"source": row["source"], "window_id": row["window_id"] or None, "reason": row["reason"]})
            continue
        w = pickle.loads(row["payload"])
        for side, e in zip(("left", "right"), w.pop("fit_errors")):
            errors[side].append(e)
        windows.append(w)
    windows.sort(key=lambda w: (w["split"], w["task"], w["recording"], w["start_frame"]))
    return windows, quarantine, errors


def normalisation_statistics(states: np.ndarray, valid: np.ndarray) -> dict:
    """Gaussian statistics per state dimension (2 x 51) over valid frames.

    `states` (N, 61, 2, 51), `valid` (N, 61, 2): the current state (frame 0) and the actions
    (frames 1..60) get separate statistics, as a model normalises them separately.
    """
    def stats(x: np.ndarray, m: np.ndarray) -> dict:
        x = x.reshape(-1, 2, 51)
        m = m.reshape(-1, 2)
        mean = np.zeros((2, 51))
        std = np.ones((2, 51))
        count = m.sum(0)
        for h in range(2):
            if count[h]:
                mean[h] = x[m[:, h], h].mean(0)
                std[h] = np.maximum(x[m[:, h], h].std(0), 1e-6)
        return {"mean": mean.tolist(), "std": std.tolist(), "count": count.tolist()}

    return {"state": stats(states[:, 0], valid[:, 0]), "action": stats(states[:, 1:], valid[:, 1:]),
            "layout": "per hand (0 = left, 1 = right) x 51 (docs/DATA_SCHEMA.md)"}


def shard_ranges(num_recordings: int, per_shard: int) -> list[tuple[int, int]]:
    return [(i, min(i + per_shard, num_recordings)) for i in range(0, num_recordings, per_shard)]


def source_files(paths: list[Path], root: Path) -> list[dict]:
    out = []
    for p in paths:
        entry = {"path": str(p.relative_to(root)), "bytes": p.stat().st_size}
        video = p.with_suffix(".mp4")
        entry["video_bytes"] = video.stat().st_size if video.exists() else None
        out.append(entry)
    return out
