"""The main job, end to end on the embedded default: `make demo` runs it.

    python jobs/demo.py --config tiny --out runs/demo [--data-root EGODEX_ROOT] [key=value ...]

Steps (each resumable: a rerun reuses what is already written):
  1. synthetic EgoDex-format recordings (skipped when --data-root points at real EgoDex data);
  2. 5-second forecasting windows of every recording, with every skipped input and its reason;
  3. a summary (`summary.json`) and an MLflow run with the counts.
Later stages (dataset build, annotation, Stage I/II, evaluation, serving) extend this job.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install

from empire.config import config_to_dict, load_config
from empire.data import list_recordings
from empire.data.synthetic import generate, load_annotations
from empire.data.windows import iter_windows, summarize
from empire.tracking import mlflow_run

logger = logging.getLogger("empire.demo")


def synthetic_data(cfg, out: Path) -> Path:
    """Generate the synthetic recordings once; a rerun with the same settings reuses them."""
    root = out / "egodex"
    marker = root / "synthetic.json"
    wanted = config_to_dict(cfg.data.synthetic)
    if marker.exists() and json.loads(marker.read_text()).get("config") == wanted:
        logger.info("synthetic data already in %s", root)
        return root
    summary = generate(root, cfg.data.synthetic, cfg.data)
    marker.write_text(json.dumps({**summary, "config": wanted}, indent=2))
    return root


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="tiny", help="preset name or YAML path")
    parser.add_argument("--out", type=Path, default=Path("runs/demo"))
    parser.add_argument("--data-root", type=Path, help="real EgoDex data instead of synthetic")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    cfg = load_config(args.config, args.overrides)
    args.out.mkdir(parents=True, exist_ok=True)

    root = args.data_root or synthetic_data(cfg, args.out)
    paths = list_recordings(root)
    logger.info("windowing %d recordings under %s", len(paths), root)
    results = list(iter_windows(paths, cfg.data, root=root))
    summary = {"data_root": str(root), **summarize(results)}
    if args.data_root is None:  # the synthetic ground truth names every window it made
        expected = set(load_annotations(root))
        made = {w.window_id for r in results for w in r.windows}
        summary["annotated_windows_missing"] = sorted(expected - made)
        summary["unannotated_windows"] = sorted(made - expected)

    with mlflow_run(cfg, args.out, run_name="demo") as run:
        import mlflow

        mlflow.log_metrics({k: summary[k] for k in ("recordings_seen", "recordings_used", "episodes",
                                                    "windows", "recordings_skipped", "windows_skipped")})
        summary["mlflow_run_id"] = run.info.run_id
        (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
        mlflow.log_artifact(str(args.out / "summary.json"))

    print(f"{summary['recordings_seen']} recordings -> {summary['windows']} windows "
          f"({summary['windows_by_split']}); {len(summary['skipped'])} skipped")
    for s in summary["skipped"]:
        print(f"  skipped {s['window_id'] or s['source']}: {s['reason']}")
    print(f"summary: {args.out / 'summary.json'}; MLflow run {summary['mlflow_run_id']}")
    return summary


if __name__ == "__main__":
    main()
