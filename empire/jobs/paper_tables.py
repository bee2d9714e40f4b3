"""The paper's tables in miniature on the synthetic benchmark, written to OUT/RESULTS.md.

    python jobs/paper_tables.py --demo runs/demo --out runs/paper_tables [--write PATH]

Starts from a finished `make demo` (its annotated dataset, MANO stand-in, Stage I planner, plan
cache, Stage II actor and both evaluations) and runs every row of configs/paper/ on the `tiny`
preset: the row's own fields (`empire.config.row_overrides`) on top of tiny, except its `data.*`
fields (the benchmark is the demo's) and, for Table 6, the DiT sizes, which are scaled to the
tiny actor with the paper's ratios (MINIATURE). Runs are keyed by the config sections they
depend on, so rows that are the same model (Table 4's default and Table 7's predicted-plan row,
the single stage and the caption-only row) train once; each is resumable like the jobs it calls
(jobs/stage1.py, plan_cache.py, stage2.py, evaluate.py). The Markdown puts the paper's numbers
beside the measured ones, with the config and run folder of every row and the git commit it was
made from. It goes to OUT/RESULTS.md (runs/paper_tables/RESULTS.md, which git ignores); `--write
PATH` copies it to PATH as well (docs/RESULTS.md is the tracked copy, rewritten only when asked).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import sys
import time
from pathlib import Path

from empire.config import config_to_dict, load_config, row_overrides
from empire.eval.analysis import difficulty
from empire.eval.tables import comparison, markdown
from empire.jobs.evaluate import evaluate, trained_planner
from empire.jobs.plan_cache import plan_cache
from empire.jobs.stage1 import stage1
from empire.jobs.stage2 import stage2

logger = logging.getLogger("empire.paper_tables")
REPO = Path(__file__).resolve().parents[2]
ROWS = REPO / "configs" / "paper"
# Table 6 on the tiny actor (2 blocks, width 64, 4 heads, head width 16): DiT-M halves the width
# (768 -> 384), DiT-L doubles the depth and takes 4/3 of the width (12/768 -> 24/1024); heads keep
# the head width.
MINIATURE = {"table6_dit_m": ["actor.width=32", "actor.heads=2"],
             "table6_dit_l": ["actor.depth=4", "actor.width=96", "actor.heads=6"]}
TABLE6_SIZE_FIELDS = ("actor.depth", "actor.width", "actor.heads")

# The paper's numbers (mm; Table 1 adds wrist, finger-relative and s/window; Tables 4 and 6
# overall / seen / unseen; Table 5 and Table 7 one number).
PAPER = {
    "table1_vitra_caption_only": {"mpjpe": 105.37, "wrist": 91.42, "finger_relative": 45.37, "s": 0.4},
    "table1_empire": {"mpjpe": 84.53, "wrist": 73.25, "finger_relative": 38.97, "s": 1.0},
    "table4_caption_only": (124.52, 92.71, 129.73), "table4_plus_plan": (102.26, 90.87, 104.80),
    "table4_plus_depth_cross_attention": (104.71, 110.10, 103.51), "table4_plus_depth_concat": (95.42, 99.33, 94.55),
    "table5_single_stage": 124.52, "table5_two_stage_trainable": 118.44, "table5_two_stage_frozen": 94.67,
    "table6_dit_m": (107.93, 114.15, 106.55), "table6_dit_b": (95.42, 99.33, 94.55),
    "table6_dit_l": (100.08, 95.37, 101.13),
    "table7_gt_plan_part1": 94.67, "table7_predicted_plan_part1": 93.40, "table7_gt_plan_all": 90.22,
    "table7_predicted_plan_all": 84.53,
}
TABLES = {
    "Table 1: main results": ["table1_vitra_caption_only", "table1_empire"],
    "Table 4: model components": ["table4_caption_only", "table4_plus_plan", "table4_plus_depth_cross_attention",
                                  "table4_plus_depth_concat"],
    "Table 5: motion-gradient isolation": ["table5_single_stage", "table5_two_stage_trainable",
                                           "table5_two_stage_frozen"],
    "Table 6: DiT capacity": ["table6_dit_m", "table6_dit_b", "table6_dit_l"],
    "Table 7 (appendix): predicted vs ground-truth plans": ["table7_gt_plan_part1", "table7_predicted_plan_part1",
                                                             "table7_gt_plan_all", "table7_predicted_plan_all"],
}


def key(cfg, sections: tuple[str, ...], *parents: str) -> str:
    """The runs a row needs are named by the config sections they depend on."""
    tree = config_to_dict(cfg)
    blob = json.dumps([parents, {s: tree[s] for s in sections}], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:10]


def row_config(row: str, sidecar: str):
    skip = ("data.",) + (TABLE6_SIZE_FIELDS if row in MINIATURE else ())
    overrides = [f"annotate.sidecar_path={sidecar}", *row_overrides(ROWS / f"{row}.yaml", skip=skip),
                 *MINIATURE.get(row, [])]
    return load_config("tiny", overrides), overrides


def demo_runs(demo: Path, sidecar: str) -> dict[str, tuple[Path, Path]]:
    """The Stage II runs `make demo` already made (EMPIRE and the caption-only baseline), by key."""
    empire = load_config("tiny", [f"annotate.sidecar_path={sidecar}"])
    caption_only = load_config("tiny", [f"annotate.sidecar_path={sidecar}",
                                        *row_overrides(ROWS / "table4_caption_only.yaml", skip=("data.",))])
    s1 = key(empire, ("planner", "stage1", "train"))
    return {s1: (demo / "stage1" / "planner", demo / "plan_cache"),
            key(empire, STAGE2_SECTIONS, s1): (demo / "stage2", demo / "evaluation"),
            key(caption_only, STAGE2_SECTIONS, ""): (demo / "caption_only", demo / "evaluation_caption_only")}


STAGE2_SECTIONS = ("planner", "actor", "stage2", "train")


def run_row(row: str, demo: Path, out: Path, sidecar: str, mano_dir: str, seconds: dict) -> dict:
    """Train (or reuse) what the row needs and evaluate it; -> the evaluation's metrics and paths."""
    cfg, overrides = row_config(row, sidecar)
    dataset, known = demo / "annotated", demo_runs(demo, sidecar)
    s1 = key(cfg, ("planner", "stage1", "train"))
    s2 = key(cfg, STAGE2_SECTIONS, "" if cfg.stage2.single_stage else s1)
    planner = plans = None
    if not cfg.stage2.single_stage:
        planner, plans = known.get(s1, (out / "stage1" / s1 / "planner", out / "plan_cache" / s1))
        if s1 not in known:  # Stage I and its plan cache for a planner the demo did not train
            started = time.time()
            stage1(cfg, dataset, planner.parent)
            plan_cache(cfg, dataset, planner, plans)
            seconds.setdefault(f"stage1 {s1}", time.time() - started)
    stage2_dir, evaluation_dir = known.get(s2, (out / "stage2" / s2, out / "evaluation" / s2))
    started = time.time()
    stage2(cfg, dataset, planner, stage2_dir, plans if cfg.stage2.plan_source == "predicted" else None, mano_dir)
    metrics = evaluate(cfg, dataset, trained_planner(stage2_dir / "actor"), stage2_dir / "actor", mano_dir,
                       evaluation_dir)
    seconds.setdefault(f"stage2+evaluation {s2}", time.time() - started)
    return {"metrics": metrics, "overrides": overrides, "stage2": _shown(stage2_dir), "evaluation": _shown(evaluation_dir),
            "planner": _shown(planner) if planner else "trained with the actor (single stage)"}


def _shown(path) -> str:
    """A path as the reader would type it: relative to the current directory when inside it."""
    path = Path(path)
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def _mm(value) -> str:
    return "-" if value is None else f"{value:.1f}"


def commit(repo: Path = REPO) -> str:
    """`git rev-parse HEAD` of the checkout, with a note when its tracked files have changes
    since; "unknown" outside a git checkout (or without git)."""
    import subprocess

    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=repo).stdout.strip()
        if not head:
            return "unknown"
        changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                 text=True, cwd=repo).stdout.strip()
    except OSError:
        return "unknown"
    return head + (" (with uncommitted changes to tracked files)" if changed else "")


def benchmark_words(demo: Path) -> str:
    """What the demo's synthetic test split holds (its synthetic.json: docs/SYNTHETIC.md)."""
    made = demo / "egodex" / "synthetic.json"
    meta = json.loads(made.read_text()) if made.exists() else {}
    unseen, cut = meta.get("unseen_tasks") or [], meta.get("mid_motion_episodes") or 0.0
    words = (f"The test split holds {', '.join(unseen)}, a task part 1 never holds (the unseen column), beside "
             "tasks part 1 holds. " if unseen else "The test split holds only tasks part 1 also holds: the unseen "
             "column is empty. ")
    if cut:
        words += (f"{cut:.0%} of the episodes are one window cut out of a task, the hands moving at the observation "
                  "and at the horizon; in the others the hands start and end each task at rest, where holding the "
                  "pose still is hard to beat at the final frame (FDE).")
    else:
        words += ("The hands start and end each task at rest, so the constant pose has a near-zero final-frame "
                  "error (FDE) and a strong MPJPE.")
    return words


def results_markdown(results: dict, demo: Path, seconds: dict) -> str:
    def measured(row):
        m = results[row]["metrics"]
        su = m["analysis"]["seen_unseen"]["deployable"]
        return m, su

    lines = ["# Results: the paper's tables in miniature", "",
             "Written by `jobs/paper_tables.py` from evaluation runs (do not edit by hand). Every row is the config "
             "file of `configs/paper/` of that name, run on the `tiny` preset (its own fields on top of tiny; its "
             "`data.*` fields left out, Table 6's sizes scaled to the tiny actor) on the synthetic benchmark of "
             f"`make demo` ({_shown(demo)}), then scored by `jobs/evaluate.py` on the held-out windows with the paper's "
             "sampler (K = 8 samples, 4 Euler steps, no guidance) and, on the same windows, plans and seeds, the "
             "public evaluation script's (10 steps, guidance 5: `eval.protocols`, docs/EVALUATION.md). "
             f"Made from git commit {commit()}.", "",
             "What this is and is not: tiny random-initialised models trained for a few hundred steps on a few dozen "
             "synthetic windows. The numbers test that every row is a real, different configuration that trains "
             "and is scored by the same code; they are not a reproduction of the paper's numbers, which need "
             "EMPIRE-651K and the paper preset on GPUs. " + benchmark_words(demo), "",
             "Columns: `deployable` is the medoid of the K samples (chosen without ground truth); `best-of-K` is "
             "the oracle selection the paper reports (the sample nearest the ground truth); `public` the "
             "deployable MPJPE with the public script's sampler.", ""]
    first = results.get("table1_empire")
    if first and results.get("table1_vitra_caption_only"):
        rows = comparison({"EMPIRE (tiny)": first["metrics"], "caption-only (tiny)":
                           results["table1_vitra_caption_only"]["metrics"]})
        lines += ["## All metrics, EMPIRE vs caption-only vs constant pose", "", markdown(rows), ""]
    for title, rows in TABLES.items():
        lines += [f"## {title}", "", "| row (configs/paper/) | paper (mm) | best-of-K (mm) | deployable (mm) | "
                  "seen, deployable (mm) | unseen, deployable (mm) | public, deployable (mm) |",
                  "|---|---|---|---|---|---|---|"]
        for row in rows:
            if row not in results:
                continue
            m, su = measured(row)
            paper = PAPER[row]
            if isinstance(paper, dict):
                paper = f"{paper['mpjpe']:.2f} (wrist {paper['wrist']}, finger-rel. {paper['finger_relative']}, " \
                        f"{paper['s']} s/window)"
            elif isinstance(paper, tuple):
                paper = f"{paper[0]:.2f} (seen {paper[1]:.2f}, unseen {paper[2]:.2f})"
            else:
                paper = f"{paper:.2f}"
            public = m.get("protocols", {}).get("public", {}).get("deployable", {}).get("mpjpe_mm")
            lines.append(f"| `{row}` | {paper} | {_mm(m['mpjpe_mm'])} | {_mm(m['deployable']['mpjpe_mm'])} | "
                         f"{_mm(su['seen']['mpjpe_mm'])} | {_mm(su['unseen']['mpjpe_mm'])} | {_mm(public)} |")
        lines.append("")
    ours, ref = results.get("table1_empire"), results.get("table1_vitra_caption_only")
    if ours and ref:
        per = lambda r: {t: v["deployable"]["mpjpe_mm"] for t, v in r["metrics"]["per_task"].items()}  # noqa: E731
        d = difficulty(per(ours), per(ref))
        lines += ["## Table 3: planning benefit by task difficulty (deployable; reference: caption-only)", "",
                  "| difficulty (reference MPJPE) | tasks | mean delta (mm) | plan helps |", "|---|---|---|---|"]
        for name in ("easy", "medium", "hard", "all"):
            b = d[name]
            lines.append(f"| {name} | {b['tasks']} | {_mm(b['mean_delta_mm'])} | {b['plan_helps']}/{b['tasks']} |")
        r = d["pearson_reference_vs_delta"]
        lines += ["", f"Pearson r (reference MPJPE vs delta): {'-' if r is None else f'{r:.3f}'} (paper: -0.567).", ""]
    lines += ["## What was run", "", "| row | overrides on `tiny` | Stage II run | evaluation |", "|---|---|---|---|"]
    for row, r in results.items():
        lines.append(f"| `{row}` | `{' '.join(o for o in r['overrides'] if not o.startswith('annotate.'))}` | "
                     f"{r['stage2']} | {r['evaluation']} |")
    lines += ["", "Seconds this invocation spent per run (Stage II with its evaluation; a few seconds where the run "
              "had finished before): "
              + ", ".join(f"{k} {v:.0f}" for k, v in seconds.items()), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--demo", type=Path, default=Path("runs/demo"), help="a finished `make demo` output")
    parser.add_argument("--out", type=Path, default=Path("runs/paper_tables"))
    parser.add_argument("--rows", nargs="*", help="row names (default: every file in configs/paper/)")
    parser.add_argument("--write", type=Path,
                        help="also write the Markdown here (default: only OUT/RESULTS.md; docs/RESULTS.md is the "
                             "tracked copy)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    demo, out = args.demo.resolve(), args.out.resolve()
    summary = demo / "summary.json"
    if not summary.exists() or "evaluation" not in json.loads(summary.read_text()):
        print(f"jobs/paper_tables.py: {demo} is not a finished demo (no summary.json with an evaluation); "
              f"run `make demo` first or pass --demo", file=sys.stderr)
        raise SystemExit(2)
    if not (os.environ.get("MLFLOW_TRACKING_URI")):
        os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{demo / 'mlflow.db'}"
    meta = json.loads(summary.read_text())
    sidecar, mano_dir = meta["data_root"], str(demo / "mano")
    rows = args.rows or sorted(p.stem for p in ROWS.glob("*.yaml"))
    unknown = [r for r in rows if r not in PAPER]
    if unknown:
        print(f"jobs/paper_tables.py: unknown rows {unknown}; rows: {sorted(PAPER)}", file=sys.stderr)
        raise SystemExit(2)
    results, seconds = {}, {}
    for row in rows:
        logger.info("row %s", row)
        results[row] = run_row(row, demo, out, sidecar, mano_dir, seconds)
    text = results_markdown(results, demo, seconds)
    out.mkdir(parents=True, exist_ok=True)
    (out / "RESULTS.md").write_text(text)
    if args.write:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text(text)
    print(text)
    print(f"results: {_shown(out / 'RESULTS.md')}" + (f" and {_shown(args.write)}" if args.write else ""))
    return results


if __name__ == "__main__":
    main()
