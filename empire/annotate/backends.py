"""Model backends of the annotation job, chosen by `annotate.backend`.

A backend answers three kinds of request with raw text; `empire.annotate.pipeline` validates
the answers and retries. Implemented here:

- `sidecar`: precomputed captions and plans (the synthetic data's `annotations.jsonl`, or a
  released annotation file with the same fields), so the pipeline runs without a VLM. Its
  consistency answer is the file's `label` when present; otherwise the precomputed pair is
  taken as consistent and the model id says so (`sidecar:assumed-consistent`).

The `transformers`, `openai` and `vllm` backends of the issue are not written yet.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Clip:
    """One window to annotate: its id and its frames (RGB uint8, 3 fps) when the backend needs them."""

    window_id: str
    frames: list[np.ndarray] = field(default_factory=list)


class SidecarBackend:
    name = "sidecar"
    needs_frames = False

    def __init__(self, path: str | Path):
        path = Path(path)
        if path.is_dir():
            path = path / "annotations.jsonl"
        if not path.exists():
            raise FileNotFoundError(f"sidecar annotation file {path} does not exist (annotate.sidecar_path)")
        self.path = path
        with open(path) as f:
            self.rows = {row["window_id"]: row for row in map(json.loads, f)}
        self.has_labels = any("label" in r for r in self.rows.values())

    @property
    def model_ids(self) -> dict[str, str]:
        label = f"sidecar:{self.path.name}" if self.has_labels else "sidecar:assumed-consistent"
        return {"caption": f"sidecar:{self.path.name}", "plan": f"sidecar:{self.path.name}", "consistency": label}

    def _field(self, window_id: str, key: str) -> str:
        row = self.rows.get(window_id)
        return "" if row is None else str(row.get(key, ""))

    def caption(self, clips: list[Clip], prompt: str) -> list[str]:
        return [self._field(c.window_id, "caption") for c in clips]

    def plan(self, clips: list[Clip], prompts: list[str]) -> list[str]:
        return [self._field(c.window_id, "plan") for c in clips]

    def consistency(self, window_ids: list[str], prompts: list[str]) -> list[str]:
        if self.has_labels:
            return [self._field(w, "label") for w in window_ids]
        return ["CONSISTENT" if w in self.rows else "" for w in window_ids]


def make_backend(cfg) -> SidecarBackend:
    if cfg.annotate.backend == "sidecar":
        return SidecarBackend(cfg.annotate.sidecar_path)
    raise ValueError(f"annotate.backend '{cfg.annotate.backend}' is not available; implemented: sidecar")
