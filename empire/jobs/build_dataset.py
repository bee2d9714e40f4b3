"""Build the window dataset (EMPIRE-651K at full scale) with Ray Data.

    python jobs/build_dataset.py --config paper --data-root /data/egodex --out /data/empire651k \
        --mano-dir /models/mano --depth-model /models/depth-anything-v2-metric-large [key=value ...]
    .venv/bin/ray job submit --working-dir . -- "$PWD/.venv/bin/python" jobs/build_dataset.py ...

One streaming Ray Data execution over every recording not yet built: read and window (tasks)
-> MANO fit (actor pool, batched, the model loaded once per actor) -> depth features (actor
pool) -> parts written by the workers: OUT/windows/<split>/part-<id>.parquet, then
OUT/parts/<id>.json, which marks the part's rows done. The driver sees one small row per part,
never a window. A rerun skips what the summaries mark done, so a killed build resumes where it
stopped, each window once. At the end OUT/manifest.json and OUT/statistics.json are written
from the summaries (docs/DATA_SCHEMA.md).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from empire.cli import job_config, job_parser, start_ray
from empire.config import config_to_dict, config_yaml
from empire.data import recording_names
from empire.data.build import (
    LAYOUT_VERSION,
    DepthStage,
    FitStage,
    WINDOW_FILES,
    PartWriter,
    completion,
    error_stats,
    normalisation_statistics,
    source_files,
    recording_rows,
)
from empire.data.parts import read_parts, summaries
from empire.data.schema import SCHEMA_VERSION

from empire.cluster import actor_pool, job_demands, preflight, require
from empire.errors import Checks, UserError, user_errors
from empire.storage import Store, as_store
from empire.tracking import flatten, log_manifest
from empire.provenance import asset, config_with_assets, data_source, mano_asset

logger = logging.getLogger("empire.build_dataset")


def _stream(todo: list[tuple[str, frozenset]], root: Store, cfg, out: Store, mano_dir: str, depth_model: str):
    """The whole build as one streaming Ray Data execution: actor pools that live for the run
    (each loads its model once), parts written by the workers; yields one small row per part."""
    import ray

    data = cfg.data
    items = [{"path": name, "done": sorted(done)} for name, done in todo]
    ds = ray.data.from_items(items, override_num_blocks=len(items))
    ds = ds.flat_map(lambda item: recording_rows(root.uri, item["path"], data, frozenset(item["done"])),
                     num_cpus=data.cpus_per_actor)
    ds = ds.map_batches(FitStage, fn_constructor_kwargs={"mano_dir": mano_dir, "hands_cfg": cfg.hands, "threads": 1},
                        batch_size=data.fit_batch_windows, compute=actor_pool(data.fit_workers, data.fit_workers_max),
                        num_cpus=data.cpus_per_actor, batch_format="numpy")
    ds = ds.map_batches(DepthStage, fn_constructor_kwargs={"encoder_path": depth_model, "grid": cfg.planner.depth_grid,
                                                           "layer": cfg.planner.depth_layer, "threads": 1,
                                                           "use_gpu": data.depth_gpus > 0},
                        batch_size=data.depth_batch_windows, compute=actor_pool(data.depth_workers, data.depth_workers_max),
                        num_cpus=data.cpus_per_actor, num_gpus=data.depth_gpus, batch_format="numpy")
    ds = ds.map_batches(PartWriter, fn_constructor_kwargs={"out": out}, batch_size=data.part_windows,
                        compute=ray.data.ActorPoolStrategy(size=1), num_cpus=0, batch_format="numpy")
    yield from ds.iter_rows()


def build(cfg, data_root: Store | Path | str, out: Store | Path | str, mano_dir: str, depth_model: str) -> dict:
    """Build (or resume) the dataset from the recordings under DATA_ROOT into OUT (each a local
    folder or a filesystem URI: empire.storage); returns the manifest."""
    out, data_root = as_store(out), as_store(data_root)
    if out.is_dir("shards"):
        raise UserError(f"{out} was built by an older version (shards/, one Ray Data execution per shard); "
                        f"build into a new --out")
    provenance = {"source": data_source(data_root), "mano": mano_asset(mano_dir), "depth_encoder": asset(depth_model)}
    cfg = config_with_assets(cfg, provenance)
    paths, todo = to_build(data_root, out)
    if todo:  # a rerun with every recording built starts no Ray: it rewrites config.yaml, the manifest and the statistics
        start_ray(progress_bars=True)  # the read tasks, the fit pool and the depth pool run at once
        require(job_demands("build_dataset", cfg), "jobs/build_dataset.py")
    out.make_dirs()  # once every check has passed
    out.write_text("config.yaml", config_yaml(cfg))
    complete, written = completion(read_parts(out, WINDOW_FILES))  # an interrupted write's files deleted
    todo = [(name, frozenset(written.get(name, ()))) for name in paths if name not in complete]
    logger.info("%d recording%s to build, %d already built (of %d)", len(todo), "" if len(todo) == 1 else "s",
                len(paths) - len(todo), len(paths))
    started, windows, parts = time.time(), 0, 0
    if todo:
        for part in _stream(todo, data_root, cfg, out, mano_dir, depth_model):
            parts, windows = parts + 1, windows + int(part["windows"])
            logger.info("part %s written: %d windows, %d quarantined (%d windows in %d parts so far, %.0f s)",
                        part["part"], part["windows"], part["quarantined"], windows, parts, time.time() - started)
    return _write_manifest(cfg, data_root, out, paths, provenance)


def to_build(data_root: Store | Path | str, out: Store | Path | str) -> tuple[list[str], list[tuple[str, frozenset]]]:
    """(the recordings under DATA_ROOT, those whose rows OUT's part summaries do not all hold,
    each with the row keys already written), from the summaries alone: nothing in OUT changes."""
    paths = recordings(data_root)
    complete, written = completion(summaries(out))
    return paths, [(name, frozenset(written.get(name, ()))) for name in paths if name not in complete]


def recordings(data_root: Store | Path | str) -> list[str]:
    """The recordings under a data root (a folder or a filesystem URI), as paths relative to it;
    none (or no such folder) is the user's mistake."""
    store = as_store(data_root)
    if not store.is_dir():
        raise UserError(f"--data-root {data_root} does not exist")
    paths = recording_names(store)
    if not paths:
        raise UserError(f"--data-root {data_root} holds no recordings: EgoDex's layout is "
                        f"<root>/<split>/<task>/<index>.hdf5 beside <index>.mp4 (the split is the first folder name)")
    return paths


def quarantine_line(counts: dict) -> str:
    """The quarantine in words: what was lost (recordings, windows) apart from what was never data."""
    return (f"{counts['recordings_quarantined']} recordings and {counts['windows_quarantined']} windows quarantined, "
            f"{counts['spans_left_out']} frame spans in no episode")


def _write_manifest(cfg, data_root: Store, out: Store, paths: list[str], provenance: dict) -> dict:
    """manifest.json and statistics.json from the parts on disk (this run's and earlier ones')."""
    parts = read_parts(out, WINDOW_FILES)
    windows_by_split: dict[str, int] = {}
    for p in parts:
        for split, ids in p["windows"].items():
            windows_by_split[split] = windows_by_split.get(split, 0) + len(ids)
    quarantined = sorted((q for p in parts for q in p["quarantined"]), key=lambda q: (q["source"], q["window_id"] or ""))
    windows_written = sum(windows_by_split.values())
    window_quarantine = [q for q in quarantined if q["window_id"]]
    used = {r for p in parts for r in p["recordings_used"]}
    # A whole-recording entry names a recording that gave no window (unreadable, no video, too
    # short); the others of a used recording are frame spans in no episode (nothing lost).
    whole = [q for q in quarantined if not q["window_id"]]
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "layout_version": LAYOUT_VERSION,
        "config": config_to_dict(cfg),
        "data_root": data_root.uri,  # absolute (or a URI): read from other working directories
        "provenance": provenance,
        "source_files": source_files(paths, data_root),
        "parts": len(parts),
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
        "fit_error_mm": {side: error_stats([p["fit_error_mm"][side] for p in parts]) for side in ("left", "right")},
        "quarantined": quarantined,
    }
    out.write_json("manifest.json", manifest, indent=2)

    train = [s for s in cfg.data.train_splits if s in windows_by_split] or sorted(windows_by_split)
    moments = [p["moments"][s] for p in parts for s in train if s in p["moments"]]
    if moments:
        statistics = {"splits": train, "windows": sum(windows_by_split[s] for s in train),
                      **normalisation_statistics(moments)}
        out.write_json("statistics.json", statistics, indent=2)
    return manifest


@user_errors("jobs/build_dataset.py")
def main(argv: list[str] | None = None) -> dict:
    parser = job_parser(__doc__)
    parser.add_argument("--data-root", required=True, help="the EgoDex recordings: a folder or a filesystem URI")
    parser.add_argument("--out", required=True, help="a folder, or a filesystem URI (s3://bucket/prefix)")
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
    from empire.hands.mano import check_mano_dir

    checks = Checks()  # every shortfall in one message
    todo = []
    with checks:
        todo = to_build(args.data_root, args.out)[1]
    # The depth pool's and the fit pool's actors load these, where an error would come back wrapped.
    with checks:
        check_depth_model(depth_model, "--depth-model" if args.depth_model else "planner.depth_encoder")
    with checks:
        check_mano_dir(mano_dir, "--mano-dir" if args.mano_dir else "hands.mano_dir")
    # The read tasks, the fit pool and the depth pool at once, when there is something to build.
    preflight(checks, "build_dataset", cfg, needed=bool(todo))
    out = as_store(args.out)
    manifest = build(cfg, args.data_root, out, mano_dir, depth_model)
    counts = manifest["counts"]
    log_manifest(config_with_assets(cfg, manifest["provenance"]), out, manifest, "build_dataset",
                 metrics={f"fit_error_mm.{side}.{k}": v for side, e in manifest["fit_error_mm"].items()
                          for k, v in e.items() if v is not None},
                 tags=flatten({"provenance": manifest["provenance"]}))
    print(f"{counts['recordings_seen']} recordings -> {counts['windows_written']} windows "
          f"{counts['windows_by_split']}; {quarantine_line(counts)}; "
          f"fit error mm {json.dumps(manifest['fit_error_mm'])}")
    return manifest


if __name__ == "__main__":
    main()
