"""Evaluations side by side: the demo's closing table and docs/RESULTS.md (jobs/paper_tables.py).

Each method contributes its rows from its evaluation's metrics.json (jobs/evaluate.py): the
best-of-K row (oracle selection: the sample nearest the ground truth) and the deployable row
(the medoid of the K samples, chosen without ground truth); the constant pose comes from any of
them (it depends on the windows only).
"""

from __future__ import annotations

from empire.eval.protocols import others

COLUMNS = (("MPJPE", "mpjpe_mm"), ("wrist", "wrist_mpjpe_mm"), ("finger-rel.", "finger_relative_mpjpe_mm"),
           ("FDE", "fde_mm"))


def method_rows(name: str, metrics: dict) -> list[tuple[str, dict]]:
    """One evaluation's oracle and deployable rows (mm, and seconds per window), then the same
    for each other sampler it scored (metrics.json `protocols`, empire.eval.protocols)."""
    rows = []
    for label, block in ((name, metrics), *((f"{name}, {other} sampler ({b['euler_steps']} steps, guidance "
                                             f"{b['cfg_scale']:g})", b) for other, b in others(metrics).items())):
        seconds = block.get("s_per_window")
        rows += [(f"{label}: best-of-{metrics['k']} (oracle)", {**{k: block[k] for _, k in COLUMNS}, "s": seconds}),
                 (f"{label}: deployable (medoid)", {**block["deployable"], "s": seconds})]
    return rows


def constant_pose_row(metrics: dict) -> tuple[str, dict]:
    return "constant pose (hands held still)", {**metrics["constant_pose"], "s": None}


def comparison(evaluations: dict[str, dict]) -> list[tuple[str, dict]]:
    """Rows of every named evaluation, then the constant pose once (from the first)."""
    rows = [row for name, metrics in evaluations.items() for row in method_rows(name, metrics)]
    if evaluations:
        rows.append(constant_pose_row(next(iter(evaluations.values()))))
    return rows


def _number(value, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown(rows: list[tuple[str, dict]]) -> str:
    """A Markdown table: method, the four errors (mm), seconds per window."""
    head = "| method | " + " | ".join(f"{label} (mm)" for label, _ in COLUMNS) + " | s / window |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for name, values in rows:
        lines.append(f"| {name} | " + " | ".join(_number(values.get(k)) for _, k in COLUMNS)
                     + f" | {_number(values.get('s'), 3)} |")
    return "\n".join(lines)


def ordering(evaluations: dict[str, dict], choice: str = "deployable") -> list[tuple[str, float]]:
    """Methods (and the constant pose) by MPJPE of one choice, best first."""
    values = [(name, (m[choice] if choice != "oracle" else m)["mpjpe_mm"]) for name, m in evaluations.items()]
    if evaluations:
        values.append(("constant pose", next(iter(evaluations.values()))["constant_pose"]["mpjpe_mm"]))
    return sorted(values, key=lambda item: item[1])
