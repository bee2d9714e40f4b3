"""The human audit of annotations (paper, appendix "Human Audit of Annotation Quality").

Sampling: seed 20260725, 20 windows per training part, each from a different episode. Each case
is exported as a self-contained HTML page (4 evenly spaced frames of the 5 s window, caption,
plan) and a row of a scoring sheet with the six criteria rated 1-5. From a filled sheet:
C = mean of the 2 caption criteria, P = mean of the 4 plan criteria, Q = (C + P) / 2, and a
pair is usable when C >= 4 and P >= 4; reported per part and overall.
"""

from __future__ import annotations

import base64
import csv
import html
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from empire.images import encode_jpeg

AUDIT_SEED = 20260725
CAPTION_CRITERIA = ("caption_grounding", "caption_hand_attribution")
PLAN_CRITERIA = ("plan_grounding", "plan_coverage", "plan_temporal_coordination", "plan_conditioning_utility")
CRITERIA = CAPTION_CRITERIA + PLAN_CRITERIA
DEFINITIONS = {
    "caption_grounding": "Described actions and objects are consistent with the visual evidence in the video.",
    "caption_hand_attribution": "Left/right roles, hand activities, and None assignments are correctly identified.",
    "plan_grounding": "Described actions, objects, and contact states are supported by the visual evidence.",
    "plan_coverage": "Key sub-actions and all visibly active hands are covered.",
    "plan_temporal_coordination": "Step order, simultaneous motion, and bimanual coordination are correct.",
    "plan_conditioning_utility": "The plan is specific, non-redundant, complete, and useful for motion generation.",
}
SHEET_COLUMNS = ("case", "window_id", "split", *CRITERIA, "notes")


class SheetError(ValueError):
    """A scoring sheet that cannot be scored; the message names the case and column."""


def episode_key(window: dict) -> str:
    return f"{window['recording']}#{window['episode']}"


def sample_cases(windows: list[dict], parts: tuple[str, ...], per_part: int = 20, seed: int = AUDIT_SEED) -> list[dict]:
    """Per part, `per_part` windows in a seeded random order, at most one per episode."""
    rng = np.random.default_rng(seed)
    cases = []
    for part in parts:
        pool = sorted((w for w in windows if w["split"] == part), key=lambda w: w["window_id"])
        seen: set[str] = set()
        for i in rng.permutation(len(pool)):
            w = pool[int(i)]
            if episode_key(w) in seen:
                continue
            seen.add(episode_key(w))
            cases.append(w)
            if len([c for c in cases if c["split"] == part]) == per_part:
                break
    return cases


def case_frames(start_frame: int, window_frames: int = 150, count: int = 4) -> list[int]:
    """Evenly spaced frames from the observation to the window's last instant."""
    return [start_frame + int(round(i * window_frames / (count - 1))) for i in range(count)]


def case_html(case_id: str, window: dict, frames: list[np.ndarray]) -> str:
    images = "".join(
        f'<img alt="frame {i}" src="data:image/jpeg;base64,{base64.b64encode(encode_jpeg(f, 85)).decode()}">'
        for i, f in enumerate(frames))
    rows = "".join(f"<tr><td>{html.escape(c)}</td><td>{html.escape(d)}</td></tr>" for c, d in DEFINITIONS.items())
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>Audit case {html.escape(case_id)}</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:auto}}img{{width:24%;margin:0.5%}}
td{{padding:4px;border-bottom:1px solid #ddd}}</style></head><body>
<h1>Audit case {html.escape(case_id)}</h1>
<p>Window <code>{html.escape(window['window_id'])}</code> ({html.escape(window['split'])}, task
{html.escape(window['task'])}); frames at 0, 1.7, 3.3 and 5 s.</p>
<div>{images}</div>
<h2>Caption</h2><p>{html.escape(window['caption'])}</p>
<h2>Plan</h2><p>{html.escape(window['plan'])}</p>
<h2>Criteria (score each 1-5 in the sheet)</h2><table>{rows}</table>
<p>1 = highly inconsistent with the video, 3 = an evident discrepancy requiring correction,
4 = main semantics correct with minor issues, 5 = fully consistent and directly usable.</p>
</body></html>
"""


def write_sheet(path: Path, cases: list[tuple[str, dict]]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(SHEET_COLUMNS)
        for case_id, w in cases:
            writer.writerow([case_id, w["window_id"], w["split"], *([""] * len(CRITERIA)), ""])


@dataclass
class CaseScore:
    case: str
    split: str
    caption: float  # C
    plan: float  # P

    @property
    def overall(self) -> float:
        return (self.caption + self.plan) / 2

    @property
    def usable(self) -> bool:
        return self.caption >= 4 and self.plan >= 4


def read_sheet(path: Path) -> tuple[list[CaseScore], dict[str, float]]:
    """The cases' scores; a sheet with any criterion not an integer 1-5 raises `SheetError`
    naming every such case (case id, window id) and column, in one line."""
    scores, per_criterion, empty, partial, cells = [], {c: [] for c in CRITERIA}, [], [], 0
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in ("case", "split", *CRITERIA) if c not in (reader.fieldnames or [])]
        if missing:
            raise SheetError(f"{path}: the sheet has no column {', '.join(missing)} (columns: "
                             f"{', '.join(SHEET_COLUMNS)}, as `jobs/audit.py sample` writes them)")
        rows = list(reader)
    for row in rows:
        raw = {c: (row.get(c) or "").strip() for c in CRITERIA}
        bad = [c for c in CRITERIA if raw[c] not in {"1", "2", "3", "4", "5"}]
        if bad:
            cells += len(bad)
            window = f"(window {row.get('window_id') or '?'})"
            if all(raw[c] == "" for c in CRITERIA):
                empty.append(f"case {row['case']} {window}")
            else:
                partial.append(f"case {row['case']} has " + ", ".join(f"{c}={raw[c]!r}" for c in bad) + f" {window}")
            continue
        values = {c: int(raw[c]) for c in CRITERIA}
        for c in CRITERIA:
            per_criterion[c].append(values[c])
        scores.append(CaseScore(row["case"], row["split"], float(np.mean([values[c] for c in CAPTION_CRITERIA])),
                                float(np.mean([values[c] for c in PLAN_CRITERIA]))))
    if empty or partial:
        def first(items: list[str], sep: str) -> str:
            return sep.join(items[:5]) + (f"{sep}and {len(items) - 5} more" if len(items) > 5 else "")

        named = ([f"every criterion empty in {first(empty, ', ')}"] if empty else []) + \
            ([first(partial, '; ')] if partial else [])
        raise SheetError(f"{path}: {len(empty) + len(partial)} of {len(rows)} cases are not scored ({cells} cells): "
                         f"{'; '.join(named)}; fill {', '.join(CRITERIA)} with an integer 1-5 per case "
                         f"(notes may stay empty)")
    if not scores:
        raise SheetError(f"{path}: no scored cases (the sheet has no rows; `jobs/audit.py sample` writes them)")
    return scores, {c: float(np.mean(v)) for c, v in per_criterion.items()}


def audit_report(scores: list[CaseScore], per_criterion: dict[str, float]) -> dict:
    def summary(group: list[CaseScore]) -> dict:
        return {"cases": len(group), "caption": float(np.mean([s.caption for s in group])),
                "plan": float(np.mean([s.plan for s in group])), "overall": float(np.mean([s.overall for s in group])),
                "usable_rate": float(np.mean([s.usable for s in group]))}

    parts = sorted({s.split for s in scores})
    return {"per_part": {p: summary([s for s in scores if s.split == p]) for p in parts},
            "overall": summary(scores), "criteria": per_criterion}
