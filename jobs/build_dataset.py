"""Build the window dataset (EMPIRE-651K at full scale) with Ray Data.

    python jobs/build_dataset.py --config paper --data-root /data/egodex --out /data/empire651k \
        --mano-dir /models/mano --depth-model /models/depth-anything-v2-metric-large [key=value ...]
    .venv/bin/ray job submit --working-dir . -- "$PWD/.venv/bin/python" jobs/build_dataset.py ...

Pipeline per shard of recordings: read and window (tasks) -> MANO fit (actor pool, batched)
-> depth features (actor pool) -> Parquet under OUT/windows/<split>/shard-XXXXX.parquet.
A finished shard leaves OUT/shards/shard-XXXXX.json (its counts and quarantine); a rerun skips
those shards, so a killed build resumes where it stopped. At the end OUT/manifest.json and
OUT/statistics.json are written (docs/DATA_SCHEMA.md).
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from empire.cli import job_config, job_parser, start_ray  # noqa: E402
from empire.config import config_to_dict, save_config  # noqa: E402
from empire.data import list_recordings  # noqa: E402
from empire.data.build import (  # noqa: E402
    DepthStage,
    FitStage,
    finish_rows,
    normalisation_statistics,
    shard_ranges,
    source_files,
    window_rows,
)
from empire.data.schema import SCHEMA_VERSION, encode_rows, load_windows, write_table  # noqa: E402

from empire.cluster import Demand, require  # noqa: E402
from empire.errors import UserError, user_errors  # noqa: E402
from empire.tracking import flatten, mlflow_run  # noqa: E402
from empire.provenance import asset, config_with_assets, data_source, mano_asset  # noqa: E402

logger = logging.getLogger("empire.build_dataset")


def _run_shard(paths: list[Path], root: Path, cfg, mano_dir: str, depth_model: str) -> list[dict]:
    import ray

    data = cfg.data
    ds = ray.data.from_items([{"path": str(p)} for p in paths], override_num_blocks=len(paths))
    ds = ds.flat_map(lambda item: window_rows(item["path"], str(root), data), num_cpus=data.cpus_per_actor)
    ds = ds.map_batches(FitStage, fn_constructor_kwargs={"mano_dir": mano_dir, "hands_cfg": cfg.hands, "threads": 1},
                        batch_size=data.fit_batch_windows, concurrency=data.fit_workers,
                        num_cpus=data.cpus_per_actor, batch_format="numpy")
    ds = ds.map_batches(DepthStage, fn_constructor_kwargs={"encoder_path": depth_model, "grid": cfg.planner.depth_grid,
                                                           "layer": cfg.planner.depth_layer, "threads": 1},
                        batch_size=16, concurrency=data.depth_workers, num_cpus=data.cpus_per_actor,
                        batch_format="numpy")
    return ds.take_all()


def build(cfg, data_root: Path, out: Path, mano_dir: str, depth_model: str) -> dict:
    """Build (or resume) the dataset; returns the manifest."""
    out.mkdir(parents=True, exist_ok=True)
    provenance = {"source": data_source(data_root), "mano": mano_asset(mano_dir), "depth_encoder": asset(depth_model)}
    cfg = config_with_assets(cfg, provenance)
    save_config(cfg, out / "config.yaml")
    paths = recordings(data_root)
    start_ray(progress_bars=True)
    data = cfg.data  # the read tasks, the fit pool and the depth pool run at once
    require([Demand("the read tasks", 1, data.cpus_per_actor, 0, ("", "data.cpus_per_actor", "")),
             Demand("the MANO fit pool", data.fit_workers, data.cpus_per_actor, 0,
                    ("data.fit_workers", "data.cpus_per_actor", "")),
             Demand("the depth pool", data.depth_workers, data.cpus_per_actor, 0,
                    ("data.depth_workers", "data.cpus_per_actor", ""))], "jobs/build_dataset.py")
    shards_dir = out / "shards"
    shards_dir.mkdir(exist_ok=True)
    ranges = shard_ranges(len(paths), cfg.data.recordings_per_shard)
    for index, (a, b) in enumerate(ranges):
        marker = shards_dir / f"shard-{index:05d}.json"
        shard_paths = paths[a:b]
        names = [str(p.relative_to(data_root)) for p in shard_paths]
        if marker.exists() and json.loads(marker.read_text())["recordings"] == names:
            logger.info("shard %d/%d already written; skipped", index + 1, len(ranges))
            continue
        started = time.time()
        rows = _run_shard(shard_paths, data_root, cfg, mano_dir, depth_model)
        windows, quarantine, errors = finish_rows(rows)
        by_split: dict[str, list[dict]] = {}
        for w in windows:
            by_split.setdefault(w["split"], []).append(w)
        for split, split_rows in by_split.items():
            write_table(encode_rows(split_rows), out / "windows" / split / f"shard-{index:05d}.parquet")
        summary = {
            "recordings": names,
            "recordings_used": sorted({w["recording"] for w in windows}),
            "windows": {s: len(r) for s, r in by_split.items()},
            "quarantined": quarantine,
            "fit_error_mm": {side: _error_stats(e) for side, e in errors.items()},
            "fit_errors_sample": {side: np.concatenate(e).tolist()[:20000] if e else [] for side, e in errors.items()},
            "seconds": time.time() - started,
        }
        marker.write_text(json.dumps(summary))
        logger.info("shard %d/%d: %d recordings -> %d windows, %d quarantined (%.0f s)", index + 1, len(ranges),
                    len(names), len(windows), len(quarantine), summary["seconds"])
    return _write_manifest(cfg, data_root, out, paths, len(ranges), provenance)


def recordings(data_root: Path) -> list[Path]:
    """The recordings under a data root; none (or no such folder) is the user's mistake."""
    if not Path(data_root).exists():
        raise UserError(f"--data-root {data_root} does not exist")
    paths = list_recordings(data_root)
    if not paths:
        raise UserError(f"--data-root {data_root} holds no recordings: EgoDex's layout is "
                        f"<root>/<split>/<task>/<index>.hdf5 beside <index>.mp4 (the split is the first folder name)")
    return paths


def quarantine_line(counts: dict) -> str:
    """The quarantine in words: what was lost (recordings, windows) apart from what was never data."""
    return (f"{counts['recordings_quarantined']} recordings and {counts['windows_quarantined']} windows quarantined, "
            f"{counts['spans_left_out']} frame spans in no episode")


def _error_stats(errors: list[np.ndarray]) -> dict:
    e = np.concatenate(errors) * 1000 if errors else np.zeros(0)
    if not e.size:
        return {"mean": None, "p95": None, "joints": 0}
    return {"mean": float(e.mean()), "p95": float(np.percentile(e, 95)), "joints": int(e.size)}


def _write_manifest(cfg, data_root: Path, out: Path, paths: list[Path], num_shards: int, provenance: dict) -> dict:
    shards = [json.loads((out / "shards" / f"shard-{i:05d}.json").read_text()) for i in range(num_shards)]
    windows_by_split: dict[str, int] = {}
    for s in shards:
        for split, n in s["windows"].items():
            windows_by_split[split] = windows_by_split.get(split, 0) + n
    quarantined = [q for s in shards for q in s["quarantined"]]
    errors = {side: [np.asarray(s["fit_errors_sample"][side]) for s in shards if s["fit_errors_sample"][side]]
              for side in ("left", "right")}
    windows_written = sum(windows_by_split.values())
    window_quarantine = [q for q in quarantined if q["window_id"]]
    used = {r for s in shards for r in s["recordings_used"]}
    # A whole-recording entry names a recording that gave no window (unreadable, no video, too
    # short); the others of a used recording are frame spans in no episode (nothing lost).
    whole = [q for q in quarantined if not q["window_id"]]
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "config": config_to_dict(cfg),
        "data_root": str(data_root.resolve()),  # absolute: read from other working directories
        "provenance": provenance,
        "source_files": source_files(paths, data_root),
        "counts": {
            "recordings_seen": len(paths),
            "recordings_used": len(used),
            "windows_in": windows_written + len(window_quarantine),
            "windows_written": windows_written,
            "windows_quarantined": len(window_quarantine),
            "windows_by_split": dict(sorted(windows_by_split.items())),
            "inputs_quarantined": len(quarantined),
            "recordings_quarantined": len({q["source"] for q in whole} - used),
            "spans_left_out": sum(1 for q in whole if q["source"] in used),
        },
        "fit_error_mm": {side: _error_stats(e) for side, e in errors.items()},
        "quarantined": quarantined,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))

    train = [s for s in cfg.data.train_splits if s in windows_by_split] or sorted(windows_by_split)
    states, valid = [], []
    for split in train:
        for w in load_windows(out, split=split, columns=["states", "valid", "depth_shape"]):
            states.append(w["states"])
            valid.append(w["valid"])
    if states:
        statistics = {"splits": train, "windows": len(states),
                      **normalisation_statistics(np.stack(states), np.stack(valid))}
        (out / "statistics.json").write_text(json.dumps(statistics, indent=2))
    return manifest


@user_errors("jobs/build_dataset.py")
def main(argv: list[str] | None = None) -> dict:
    parser = job_parser(__doc__)
    parser.add_argument("--data-root", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--mano-dir", help="folder with MANO_RIGHT.pkl and MANO_LEFT.pkl (default: hands.mano_dir)")
    parser.add_argument("--depth-model", help="depth encoder checkpoint (default: planner.depth_encoder)")
    args = parser.parse_args(argv)
    cfg = job_config(args)
    mano_dir = args.mano_dir or cfg.hands.mano_dir
    depth_model = args.depth_model or cfg.planner.depth_encoder
    if not mano_dir:
        parser.error("--mano-dir is required (or hands.mano_dir); python -m empire.standins.mano makes a stand-in")
    if not depth_model:
        parser.error("--depth-model is required (or planner.depth_encoder)")
    from empire.depth.encoder import check_depth_model
    from empire.hands.mano import SIDE_FILES, find_mano_file

    recordings(args.data_root)
    check_depth_model(depth_model)
    try:
        for side in SIDE_FILES:
            find_mano_file(mano_dir, side)
    except Exception as e:  # noqa: BLE001 - the loader's message names the file and the fix
        raise UserError(f"--mano-dir: {e}") from None
    manifest = build(cfg, args.data_root, args.out, mano_dir, depth_model)
    counts = manifest["counts"]
    with mlflow_run(config_with_assets(cfg, manifest["provenance"]), args.out, run_name="build_dataset"):
        import mlflow

        mlflow.log_metrics({k: v for k, v in counts.items() if isinstance(v, int)})
        mlflow.log_metrics({f"fit_error_mm.{side}.{k}": v for side, e in manifest["fit_error_mm"].items()
                            for k, v in e.items() if v is not None})
        mlflow.set_tags(flatten({"provenance": manifest["provenance"]}))
        mlflow.log_artifact(str(args.out / "manifest.json"))
    print(f"{counts['recordings_seen']} recordings -> {counts['windows_written']} windows "
          f"{counts['windows_by_split']}; {quarantine_line(counts)}; "
          f"fit error mm {json.dumps(manifest['fit_error_mm'])}")
    return manifest


if __name__ == "__main__":
    main()
