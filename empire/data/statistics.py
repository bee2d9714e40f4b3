"""Normalisation statistics, written once: mergeable moments over valid frames.

The dataset build (a part per Ray Data block, merged on the driver: `empire.data.build`) and
every action representation (Stage II's statistics over the training shards:
`empire.hands.representation`) compute them with this one implementation, and the actor's
`Normaliser` reads them as `NormalisationStatistics`.

`Moments` keeps, per hand and dimension, the count of valid frames, their mean and M2 (the sum
of squared deviations from the mean). Two sets of moments merge exactly with Chan et al.'s
parallel formula (1979):

    n = n_a + n_b,   delta = mean_b - mean_a
    mean = mean_a + delta * n_b / n
    M2   = M2_a + M2_b + delta^2 * n_a * n_b / n

so shards, blocks or batches may be summarised apart and merged in any order. Mean and M2 are
kept instead of sums of x and x^2: the variance from sums (E[x^2] - E[x]^2) cancels
catastrophically where a dimension's mean is large against its spread (a hand's translation in
metres far from the camera), M2 does not.

The count is per hand, shared by the hand's dimensions: a frame is valid or not for the whole
hand (`valid` (..., 2)), never per dimension.

On disk (statistics.json, docs/DATA_SCHEMA.md): `state` and `action` each `mean`, `std` (the
population std, floored at STD_FLOOR; 1 where a hand has no valid frame) and `count` per hand,
plus `m2`, which makes the file mergeable again. Files written before `m2` was added read as
well: M2 = std^2 * count (exact but for the floor).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

STD_FLOOR = 1e-6  # a dimension that never moves is normalised by this, not divided by zero
KINDS = ("state", "action")  # s_0 (frame 0) and the 60 future frames, normalised apart


@dataclass(frozen=True)
class Moments:
    """count (H,), mean (H, D) and M2 (H, D) of the valid frames of H hands x D dimensions."""

    count: np.ndarray
    mean: np.ndarray
    m2: np.ndarray

    @classmethod
    def empty(cls, hands: int, dim: int) -> Moments:
        return cls(np.zeros(hands), np.zeros((hands, dim)), np.zeros((hands, dim)))

    @classmethod
    def of(cls, x: np.ndarray, valid: np.ndarray) -> Moments:
        """Moments of samples x (..., H, D) over the valid ones, valid (..., H)."""
        x = np.asarray(x, np.float64)
        hands, dim = x.shape[-2:]
        x, w = x.reshape(-1, hands, dim), np.asarray(valid, bool).reshape(-1, hands).astype(np.float64)
        count = w.sum(0)
        mean = np.einsum("nh,nhd->hd", w, x) / np.maximum(count, 1)[:, None]
        m2 = np.einsum("nh,nhd->hd", w, (x - mean) ** 2)
        return cls(count, mean, m2)

    def merge(self, other: Moments) -> Moments:
        """Chan et al.'s parallel formula: the moments of both sets of frames together."""
        count = self.count + other.count
        share = np.divide(other.count, count, out=np.zeros_like(count), where=count > 0)[:, None]
        delta = other.mean - self.mean
        mean = self.mean + delta * share
        m2 = self.m2 + other.m2 + delta ** 2 * (self.count[:, None] * share)
        return Moments(count, mean, m2)

    @property
    def std(self) -> np.ndarray:
        """The population std per hand and dimension, floored; 1 for a hand never seen (no scaling)."""
        seen = self.count[:, None] > 0
        variance = np.divide(self.m2, self.count[:, None], out=np.zeros_like(self.m2), where=seen)
        return np.where(seen, np.maximum(np.sqrt(variance), STD_FLOOR), 1.0)

    def to_json(self) -> dict:
        return {"count": self.count.tolist(), "mean": self.mean.tolist(), "m2": self.m2.tolist()}

    @classmethod
    def from_json(cls, data: dict) -> Moments:
        """Moments as written by `to_json`, by `NormalisationStatistics.to_json` (`std` with or
        without `m2`), or as a build part of the older layout wrote them (`sum`, `sum_sq`)."""
        count = np.asarray(data["count"], np.float64)
        if "sum" in data:  # parts/<id>.json before M2: E[x^2] - E[x]^2, as it was computed then
            n = np.maximum(count, 1)[:, None]
            mean = np.asarray(data["sum"], np.float64) / n
            m2 = np.maximum(np.asarray(data["sum_sq"], np.float64) - n * mean ** 2, 0.0) * (count[:, None] > 0)
            return cls(count, np.where(count[:, None] > 0, mean, 0.0), m2)
        mean = np.asarray(data["mean"], np.float64)
        if "m2" in data:
            return cls(count, mean, np.asarray(data["m2"], np.float64))
        std = np.asarray(data["std"], np.float64)
        return cls(count, mean, std ** 2 * count[:, None])


@dataclass(frozen=True)
class NormalisationStatistics:
    """The statistics a model normalises with: moments of s_0 (`state`) and of the future
    frames (`action`) in one representation, with what they were computed over."""

    state: Moments
    action: Moments
    representation: str | None = None  # None: the dataset's MANO states (absolute)
    extra: dict = field(default_factory=dict)  # what the file says about itself (windows, splits, layout)

    @property
    def dim(self) -> int:
        """Numbers per hand."""
        return int(self.action.mean.shape[-1])

    def mean(self, kind: str) -> np.ndarray:
        return getattr(self, kind).mean

    def std(self, kind: str) -> np.ndarray:
        return getattr(self, kind).std

    def merge(self, other: NormalisationStatistics) -> NormalisationStatistics:
        return NormalisationStatistics(self.state.merge(other.state), self.action.merge(other.action),
                                       self.representation, self.extra)

    def moments(self) -> dict:
        """The mergeable form alone (a build part's `moments` per split): `count`, `mean`, `m2`."""
        return {kind: getattr(self, kind).to_json() for kind in KINDS}

    def to_json(self) -> dict:
        """statistics.json: `mean`, `std` and `count` per hand (what readers use), `m2` (to merge)."""
        out = dict(self.extra)
        if self.representation is not None:
            out["representation"] = self.representation
        for kind in KINDS:
            m = getattr(self, kind)
            out[kind] = {"mean": m.mean.tolist(), "std": m.std.tolist(), "count": m.count.tolist(), "m2": m.m2.tolist()}
        return out

    @classmethod
    def from_json(cls, data: dict) -> NormalisationStatistics:
        missing = [k for k in KINDS if k not in data]
        if missing:
            raise ValueError(f"normalisation statistics without {missing} (statistics.json has `state` and `action`, "
                             f"docs/DATA_SCHEMA.md); they have {sorted(data)}")
        state, action = (Moments.from_json(data[k]) for k in KINDS)
        if state.mean.shape != action.mean.shape:
            raise ValueError(f"statistics' state {state.mean.shape} and action {action.mean.shape} differ in shape")
        extra = {k: v for k, v in data.items() if k not in (*KINDS, "representation")}
        return cls(state, action, data.get("representation"), extra)

    @classmethod
    def parse(cls, statistics: NormalisationStatistics | dict) -> NormalisationStatistics:
        """The typed statistics, from themselves or from a statistics.json dict."""
        return statistics if isinstance(statistics, cls) else cls.from_json(statistics)

    @classmethod
    def read(cls, path: Path | str) -> NormalisationStatistics:
        return cls.from_json(json.loads(Path(path).read_text()))


def merged(parts: Iterable[Moments] | Iterable[NormalisationStatistics]):
    """Moments (or statistics) of shards, blocks or batches merged into those of all their frames."""
    total = None
    for part in parts:
        total = part if total is None else total.merge(part)
    if total is None:
        raise ValueError("no moments to merge")
    return total
