"""Cache the frozen Stage-I planner's predicted plan for every training window (Ray Data).

    python jobs/plan_cache.py --config tiny --dataset ANNOTATED --planner RUN/planner --out OUT [key=value ...]
    .venv/bin/ray job submit --working-dir . -- "$PWD/.venv/bin/python" jobs/plan_cache.py ...

Stage II conditions on the planner's own predictions, not on the annotated plans (paper,
Stage II). Per input shard (DATASET/windows/<split>/*.parquet, splits plan_cache.splits or
data.train_splits): read -> a pool of plan_cache.resources.workers planner actors (batched greedy
decoding, plan_cache.resources.gpus GPUs and .cpus CPUs each) -> OUT/plans/<split>/<shard>.parquet and a
marker OUT/shards/<split>/<shard>.json (counts, quarantine). A rerun skips finished shards,
so a killed job resumes; a different planner bundle in the same OUT is refused. At the end
OUT/manifest.json counts windows in = plans written + quarantined (docs/PLAN_CACHE.md).
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pyarrow as pa  # noqa: E402
import pyarrow.compute as pc  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from empire.cli import job_config, job_parser, start_ray  # noqa: E402
from empire.config import config_to_dict, save_config  # noqa: E402
from empire.data.plan_cache import (  # noqa: E402
    INPUT_COLUMNS,
    PLAN_SCHEMA,
    PLAN_SCHEMA_VERSION,
    STAGE_SCHEMA,
    records_to_table,
)
from empire.data.schema import write_table  # noqa: E402
from empire.inference import PlanStage  # noqa: E402
from empire.models.bundle import planner_fingerprint  # noqa: E402
from empire.tracking import mlflow_run  # noqa: E402

from empire.cluster import job_demands, require  # noqa: E402
from empire.errors import UserError, user_errors  # noqa: E402

logger = logging.getLogger("empire.plan_cache")


def input_shards(dataset: Path, splits) -> list[Path]:
    shards = [f for s in splits for f in sorted((dataset / "windows" / s).glob("*.parquet"))]
    if not shards:
        raise FileNotFoundError(f"no window shards of splits {list(splits)} under {dataset}/windows/")
    return shards


def _run_shard(shard: Path, cfg, bundle: str) -> pa.Table:
    import ray

    opts, resources = cfg.plan_cache, cfg.plan_cache.resources
    threads = 0 if resources.use_gpu else max(1, int(resources.cpus))  # on CPU: the actor's CPUs
    stage = {"bundle": bundle, "keep_hidden": opts.keep_hidden, "use_gpu": resources.use_gpu, "bf16": opts.bf16,
             "threads": threads}
    ds = ray.data.read_parquet(str(shard), columns=INPUT_COLUMNS)
    ds = ds.map_batches(PlanStage, fn_constructor_kwargs=stage, batch_size=opts.batch_size, concurrency=resources.workers,
                        num_cpus=resources.cpus, num_gpus=resources.gpus, batch_format="pyarrow")
    tables = [ray.get(ref) for ref in ds.to_arrow_refs()]
    return pa.concat_tables([t.cast(STAGE_SCHEMA) for t in tables]) if tables else records_to_table([], STAGE_SCHEMA)


def plan_cache(cfg, dataset: Path, bundle: Path, out: Path) -> dict:
    """Cache (or resume caching) the plans; returns the manifest."""
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.yaml")
    bundle = Path(bundle).resolve()  # the actors may run in another working directory
    fingerprint = planner_fingerprint(bundle)
    splits = cfg.plan_cache.splits or cfg.data.train_splits
    splits = [s for s in splits if (dataset / "windows" / s).is_dir()]
    shards = input_shards(dataset, splits)
    for marker in sorted((out / "shards").glob("*/*.json")):  # before any work: never mix two planners
        planner = json.loads(marker.read_text())["planner"]
        if planner != fingerprint:
            raise UserError(f"{out} holds plans of planner {planner} ({marker}); this run's planner "
                             f"{bundle} is {fingerprint}: use a new --out")
    start_ray()
    require(job_demands("plan_cache", cfg), "jobs/plan_cache.py")
    for index, shard in enumerate(shards):
        split = shard.parent.name
        marker = out / "shards" / split / f"{shard.stem}.json"
        windows_in = pq.read_metadata(shard).num_rows
        if marker.exists() and json.loads(marker.read_text())["windows_in"] == windows_in:
            logger.info("shard %d/%d (%s/%s) already cached; skipped", index + 1, len(shards), split, shard.name)
            continue
        started = time.time()
        table = _run_shard(shard, cfg, str(bundle))
        errors = table.column("error").to_pylist()
        ids = table.column("window_id").to_pylist()
        quarantined = [{"window_id": w, "reason": e} for w, e in zip(ids, errors) if e]
        ok = table.filter(pc.equal(table.column("error"), "")).drop_columns(["error"])
        write_table(ok.cast(PLAN_SCHEMA), out / "plans" / split / shard.name)
        closed = ok.column("closed").to_pylist()
        summary = {"planner": fingerprint, "shard": f"{split}/{shard.name}", "windows_in": windows_in,
                   "plans_written": ok.num_rows, "closed": sum(closed),
                   "plan_tokens": sum(len(t) for t in ok.column("token_ids").to_pylist()),
                   "quarantined": quarantined, "seconds": time.time() - started}
        if windows_in != ok.num_rows + len(quarantined):
            raise RuntimeError(f"shard {shard}: {windows_in} windows in, {ok.num_rows} plans + "
                               f"{len(quarantined)} quarantined out")
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text(json.dumps(summary, indent=2))
        logger.info("shard %d/%d (%s/%s): %d windows -> %d plans, %d quarantined (%.1f s, %.2f windows/s)",
                    index + 1, len(shards), split, shard.name, windows_in, ok.num_rows, len(quarantined),
                    summary["seconds"], windows_in / max(summary["seconds"], 1e-9))
    return _write_manifest(cfg, dataset, bundle, fingerprint, out, shards)


def _write_manifest(cfg, dataset: Path, bundle: Path, fingerprint: str, out: Path, shards: list[Path]) -> dict:
    summaries = [json.loads((out / "shards" / s.parent.name / f"{s.stem}.json").read_text()) for s in shards]
    written = sum(s["plans_written"] for s in summaries)
    quarantined = [q for s in summaries for q in s["quarantined"]]
    by_split: dict[str, int] = {}
    for s in summaries:
        split = s["shard"].split("/")[0]
        by_split[split] = by_split.get(split, 0) + s["plans_written"]
    manifest = {
        "plan_schema_version": PLAN_SCHEMA_VERSION,
        "dataset": str(dataset.resolve()),  # absolute: read from other working directories (Ray workers)
        "planner": str(bundle),
        "planner_fingerprint": fingerprint,
        "hidden": cfg.plan_cache.keep_hidden,
        "counts": {
            "windows_in": sum(s["windows_in"] for s in summaries),
            "plans_written": written,
            "windows_quarantined": len(quarantined),
            "plans_by_split": dict(sorted(by_split.items())),
            "closed": sum(s["closed"] for s in summaries),
            "mean_plan_tokens": sum(s["plan_tokens"] for s in summaries) / max(written, 1),
        },
        "quarantined": quarantined,
        "config": config_to_dict(cfg),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest


@user_errors("jobs/plan_cache.py")
def main(argv: list[str] | None = None) -> dict:
    parser = job_parser(__doc__)
    parser.add_argument("--dataset", type=Path, required=True, help="annotated dataset (jobs/annotate.py's output)")
    parser.add_argument("--planner", type=Path, required=True, help="Stage I planner bundle (jobs/stage1.py: OUT/planner)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    cfg = job_config(args)
    manifest = plan_cache(cfg, args.dataset, args.planner, args.out)
    counts = manifest["counts"]
    with mlflow_run(cfg, args.out, run_name="plan_cache"):
        import mlflow

        mlflow.log_metrics({k: float(v) for k, v in counts.items() if isinstance(v, (int, float))})
        mlflow.log_artifact(str(args.out / "manifest.json"))
    print(f"{counts['windows_in']} windows -> {counts['plans_written']} plans {counts['plans_by_split']} "
          f"({counts['closed']} closed, {counts['mean_plan_tokens']:.1f} tokens on average); "
          f"{counts['windows_quarantined']} quarantined; {args.out}")
    return manifest


if __name__ == "__main__":
    main()
