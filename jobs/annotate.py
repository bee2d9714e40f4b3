"""Annotate a built window dataset with captions and `<cot>` plans, keep the consistent pairs.

    python jobs/annotate.py --config tiny --dataset DATASET --out OUT [key=value ...]

For every window of DATASET (jobs/build_dataset.py's output): caption -> plan -> consistency
label, each answer validated and retried (empire.annotate.pipeline). Writes
  OUT/annotations/part-XXXXX.parquet  every window's answers, status and reject reason
  OUT/windows/<split>/*.parquet       the dataset's rows with caption and plan, CONSISTENT only
  OUT/manifest.json, OUT/statistics.json (copied), OUT/config.yaml
and logs the counts to MLflow. Resumable and idempotent: a rerun annotates only windows that
have no record yet, and rebuilds the merged dataset from the table.
"""

from __future__ import annotations

import json
import logging
import shutil
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from empire.cli import job_config, job_parser  # noqa: E402
from empire.errors import user_errors  # noqa: E402
from empire.annotate.backends import Clip, make_backend  # noqa: E402
from empire.annotate.pipeline import annotate_clips  # noqa: E402
from empire.annotate.table import read_annotations, write_part  # noqa: E402
from empire.config import config_to_dict, save_config  # noqa: E402
from empire.data import read_recording  # noqa: E402
from empire.data.schema import ARROW_SCHEMA, load_windows, write_table  # noqa: E402
from empire.tracking import mlflow_run  # noqa: E402
from empire.provenance import config_with_assets, dataset_provenance  # noqa: E402

logger = logging.getLogger("empire.annotate")


def clip_frames(data_root: Path, window: dict, cfg) -> list:
    """The window's frames at annotate.frames_fps (5 s from the observation), resized."""
    import cv2

    step = cfg.data.source_fps // cfg.annotate.frames_fps
    frames = []
    with read_recording(data_root / window["recording"]) as rec:
        for t in range(window["start_frame"], window["start_frame"] + cfg.data.window_frames, step):
            image = rec.frame(min(t, rec.num_frames - 1))
            height = int(round(image.shape[0] * cfg.annotate.frame_width / image.shape[1]))
            frames.append(cv2.resize(image, (cfg.annotate.frame_width, height), interpolation=cv2.INTER_AREA))
    return frames


def annotate(cfg, dataset: Path, out: Path, data_root: Path | None = None) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.yaml")
    backend = make_backend(cfg)
    table_dir = out / "annotations"
    windows = {w["window_id"]: w for w in load_windows(dataset, columns=["window_id", "recording", "start_frame"])}
    window_ids = list(windows)
    if backend.needs_frames and data_root is None:
        data_root = Path(json.loads((dataset / "manifest.json").read_text())["data_root"])
    done = read_annotations(table_dir)
    todo = [w for w in window_ids if w not in done]
    logger.info("%d windows, %d already annotated, %d to go", len(window_ids), len(window_ids) - len(todo), len(todo))
    step = cfg.annotate.part_windows
    for start in range(0, len(todo), step):
        chunk = todo[start:start + step]
        clips = [Clip(w, clip_frames(data_root, windows[w], cfg) if backend.needs_frames else []) for w in chunk]
        records = annotate_clips(backend, clips, cfg.annotate.max_retries, cfg.annotate.prompt_version)
        path = write_part(table_dir, records)
        logger.info("annotated %d/%d windows (%s)", start + len(chunk), len(todo), path.name)

    annotations = read_annotations(table_dir)
    kept = _merge(dataset, out, annotations)
    if (dataset / "statistics.json").exists():
        shutil.copy(dataset / "statistics.json", out / "statistics.json")
    records = [annotations[w] for w in window_ids]
    status = Counter(r["status"] for r in records)
    rejected = Counter(r["reject_reason"].split(":")[0] for r in records if r["status"] == "rejected")
    manifest = {
        "dataset": str(dataset.resolve()),  # absolute: read from other working directories (Ray workers)
        "provenance": dataset_provenance(dataset),  # what the windows were made from
        "backend": cfg.annotate.backend,
        "models": backend.model_ids,
        "prompt_versions": records[0]["prompt_versions"] if records else "",
        "counts": {
            "windows_in": len(window_ids),
            "annotated": sum(status.values()),
            "consistent": status.get("consistent", 0),
            "inconsistent": status.get("inconsistent", 0),
            "rejected": status.get("rejected", 0),
            "rejected_by_step": dict(rejected),
            "windows_written": kept,
        },
        "rejected": [{"window_id": r["window_id"], "reason": r["reject_reason"]} for r in records
                     if r["status"] == "rejected"],
        "config": config_to_dict(cfg),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest


def _merge(dataset: Path, out: Path, annotations: dict[str, dict]) -> int:
    """Dataset rows with caption and plan filled, CONSISTENT windows only, shard by shard."""
    kept = 0
    for shard in sorted(dataset.glob("windows/*/*.parquet")):
        table = pq.read_table(shard)
        ids = table.column("window_id").to_pylist()
        keep = [i for i, w in enumerate(ids) if annotations.get(w, {}).get("status") == "consistent"]
        table = table.take(pa.array(keep, pa.int64()))
        kept_ids = [ids[i] for i in keep]
        for name in ("caption", "plan"):
            column = pa.array([annotations[w][name] for w in kept_ids], pa.string())
            table = table.set_column(table.schema.get_field_index(name), name, column)
        target = out / "windows" / shard.parent.name / shard.name
        write_table(table.cast(ARROW_SCHEMA), target)
        kept += len(keep)
    return kept


@user_errors("jobs/annotate.py")
def main(argv: list[str] | None = None) -> dict:
    parser = job_parser(__doc__)
    parser.add_argument("--dataset", type=Path, required=True, help="output of jobs/build_dataset.py")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--data-root", type=Path, help="EgoDex root for the videos (default: the dataset manifest's)")
    args = parser.parse_args(argv)
    cfg = config_with_assets(job_config(args), dataset_provenance(args.dataset))
    manifest = annotate(cfg, args.dataset, args.out, args.data_root)
    with mlflow_run(cfg, args.out, run_name="annotate"):
        import mlflow

        mlflow.log_metrics({k: v for k, v in manifest["counts"].items() if isinstance(v, int)})
        mlflow.log_artifact(str(args.out / "manifest.json"))
    c = manifest["counts"]
    print(f"{c['windows_in']} windows: {c['consistent']} consistent, {c['inconsistent']} inconsistent, "
          f"{c['rejected']} rejected {c['rejected_by_step']}; {c['windows_written']} written to {args.out}")
    return manifest


if __name__ == "__main__":
    main()
