"""The plan cache (paper, Stage II): the frozen Stage-I planner's predicted plan per window.

"Before Actor training, the Stage-I Planner generates a predicted plan for each training window
which is cached offline as the planning condition": Stage II conditions on these predictions,
never on the annotated plans, so that training sees what deployment sees. `jobs/plan_cache.py`
runs `empire.inference.PlanStage` over the dataset as a Ray Data actor pool and `PlanWriter`
writes the parts; the format is in docs/PLAN_CACHE.md. One schema and one layout here for the
writer, Stage II's join and `load_plans`.

Each cached plan holds its text, its token ids (Stage II re-encodes prefix + plan with the
frozen planner to get H_plan, the paper's equation for H) and, optionally, H_plan itself as
float16 (the planner's one-pass states; it spares Stage II the frozen forward at the cost of
disk: 2304 x 2 bytes a plan token at paper scale, up to 440 KB a window).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from empire.data.parts import outcomes, write_summary

PLAN_SCHEMA_VERSION = 1
LAYOUT_VERSION = 2  # the cache folder's: 1 had shards/ (one execution per shard), 2 has parts/
# A window shard windows/<split>/<stem>.parquet has its plans in plans/<split>/<stem>/*.parquet
# (one file per part that held some of its windows): Stage II joins shard by shard.
PLAN_FILES = "plans/*/*/*.parquet"
# The window columns the planner reads (its prefix: image, depth tokens, FoV, caption).
INPUT_COLUMNS = ["window_id", "image_jpeg", "fov", "depth_features", "depth_shape", "caption"]

PLAN_SCHEMA = pa.schema(
    [
        pa.field("window_id", pa.string()),
        pa.field("plan", pa.string()),  # the decoded plan, `<cot>` ... `</cot>` when closed
        pa.field("token_ids", pa.list_(pa.int32())),  # the plan tokens as generated (EOS excluded)
        pa.field("closed", pa.bool_()),  # generation reached `</cot>` (else EOS or the token limit)
        pa.field("hidden", pa.list_(pa.float16())),  # H_plan flattened (len(token_ids), hidden_dim), or null
        pa.field("hidden_dim", pa.int32()),
    ],
    metadata={b"empire_plan_schema_version": str(PLAN_SCHEMA_VERSION).encode()},
)
# PlanStage's output: the cached columns plus `error` ("" = ok), which the job turns into the
# quarantine; quarantined rows are not written to the cache.
STAGE_SCHEMA = PLAN_SCHEMA.append(pa.field("error", pa.string()))


def records_to_table(records: list[dict], schema: pa.Schema = PLAN_SCHEMA) -> pa.Table:
    columns = {}
    for field in schema:
        values = [r[field.name] for r in records]
        if field.name == "hidden":
            values = [None if v is None else np.asarray(v, np.float16).reshape(-1) for v in values]
        columns[field.name] = pa.array(values, type=field.type)
    return pa.table(columns, schema=schema)


def plan_files(cache: Path | str, source: str) -> list[Path]:
    """The plan files of the window shard `<split>/<stem>`."""
    return sorted((Path(cache) / "plans" / source).glob("*.parquet"))


def read_plan_files(files: list[Path], columns: list[str] | None = None) -> pa.Table:
    """The plan files as one table (the plan schema when there are none)."""
    schema = PLAN_SCHEMA if columns is None else pa.schema([PLAN_SCHEMA.field(c) for c in columns])
    tables = [pq.read_table(f, columns=columns) for f in files]
    return pa.concat_tables(tables) if tables else schema.empty_table()


class PlanWriter:
    """The plan cache's last stage (Ray Data): a batch of `PlanStage` records, with the `path`
    of the window shard each came from -> one part (`empire.data.parts`):
    `OUT/plans/<split>/<stem>/part-<id>.parquet` per shard present, then `OUT/parts/<id>.json`
    with the planner's fingerprint, the window ids written and quarantined per shard, and the
    counts. Returns one small row per part."""

    def __init__(self, out: str, planner: str):
        self.out, self.planner = Path(out), planner

    def __call__(self, table: pa.Table) -> pa.Table:
        from empire.data.schema import write_table

        done = outcomes(table)
        files = {}
        for source, rows in sorted(done.rows.items()):
            files[source] = f"plans/{source}/part-{done.part}.parquet"
            plans = table.take(pa.array(rows, pa.int64())).select(PLAN_SCHEMA.names).cast(PLAN_SCHEMA)
            write_table(plans, self.out / files[source])
        closed, tokens = table.column("closed").to_pylist(), table.column("token_ids").to_pylist()
        write_summary(self.out, {
            "part": done.part, "planner": self.planner, "files": files, "windows": done.windows,
            "quarantined": done.quarantined, "closed": sum(bool(closed[i]) for i in done.ok),
            "plan_tokens": sum(len(tokens[i]) for i in done.ok),
        })
        return pa.table({"part": [done.part], "plans": [len(done.ok)], "quarantined": [len(done.quarantined)]})


def load_plans(path: Path | str, split: str | None = None, hidden: bool = True) -> Iterator[dict]:
    """Cached plans of a plan-cache folder (or one of its Parquet files) as dicts:
    window_id, plan, token_ids (int32 array), closed and hidden: (len, d) float16, or None when not
    cached or `hidden=False`. A `split` the cache does not hold is an error naming those it holds."""
    path = Path(path)
    files = [path] if path.is_file() else sorted(path.glob(PLAN_FILES))
    if not files:
        raise FileNotFoundError(f"no plan files under {path} (expected {path}/{PLAN_FILES})")
    if split is not None and not path.is_file():
        cached = sorted({f.parent.parent.name for f in files})
        files = [f for f in files if f.parent.parent.name == split]
        if not files:
            raise FileNotFoundError(f"no cached plans of split '{split}' under {path} (splits cached: {cached}); "
                                    f"cache it with jobs/plan_cache.py plan_cache.splits=[{split}]")
    columns = None if hidden else [f.name for f in PLAN_SCHEMA if f.name not in ("hidden", "hidden_dim")]
    for file in files:
        table = pq.read_table(file, columns=columns)
        version = (pq.read_schema(file).metadata or {}).get(b"empire_plan_schema_version", b"?").decode()
        if version != str(PLAN_SCHEMA_VERSION):
            raise ValueError(f"{file} has plan schema version {version}; this code reads {PLAN_SCHEMA_VERSION}")
        for row in table.to_pylist():
            row["token_ids"] = np.asarray(row["token_ids"], np.int32)
            h, d = row.pop("hidden", None), row.pop("hidden_dim", 0)
            row["hidden"] = None if h is None else np.asarray(h, np.float16).reshape(-1, d)  # None: not read/cached
            yield row
