"""Parts: how the batch jobs' workers write their output and record what is done.

The dataset build, the annotation and the plan cache each run as one streaming Ray Data
execution whose last stage writes *parts*: a batch of rows -> its data files, then
`OUT/parts/<id>.json`, the part's summary (which rows it holds, what was quarantined and why,
the part's counts). Each file is written under a temporary name and renamed, and the summary
comes last, so the summary is what marks the part's rows done: a job killed between the two
writes leaves data files that no summary names, and `read_parts` deletes them (their rows are
done again). `<id>` is a digest of the part's row keys, so a part's name follows from its
content. A rerun reads the summaries and leaves out every row they hold (docs/DATA_SCHEMA.md,
"Parts").
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

logger = logging.getLogger(__name__)

PARTS_DIR = "parts"


def part_id(keys) -> str:
    """The part's name: 16 hex digits of SHA-256 over its sorted row keys."""
    return hashlib.sha256("\n".join(sorted(keys)).encode()).hexdigest()[:16]


def write_summary(out: Path, summary: dict) -> Path:
    """OUT/parts/<summary['part']>.json, atomically: the part is done once this returns."""
    target = Path(out) / PARTS_DIR / f"{summary['part']}.json"
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(summary))
    tmp.replace(target)
    return target


def read_parts(out: Path, *outputs: str) -> list[dict]:
    """The finished parts of OUT. Data files matching the globs `outputs` (relative to OUT) that
    no summary's `files` names, a run killed between the two writes, and temporary files are
    deleted, so their rows are done again."""
    out = Path(out)
    parts = [json.loads(p.read_text()) for p in sorted((out / PARTS_DIR).glob("*.json"))]
    named = {f for p in parts for f in p["files"].values()}
    stale = [f for pattern in outputs for f in out.glob(pattern) if str(f.relative_to(out)) not in named]
    stale += [f for pattern in outputs for f in out.glob(pattern + ".tmp")] + list((out / PARTS_DIR).glob("*.tmp"))
    for f in stale:
        logger.warning("deleting %s: an interrupted write (its rows are done again)", f)
        f.unlink()
    return parts


@dataclass
class Outcomes:
    """A batch stage's rows (`window_id`, `path` of their window shard, `error`: "" = done) as a
    part sees them: its id, the rows without an error per shard, and the quarantine."""

    part: str
    rows: dict[str, list[int]]  # `source_of(path)` -> the indices of its rows without an error
    windows: dict[str, list[str]]  # the same, as window ids (the summary's `windows`)
    quarantined: list[dict]  # window_id, source, reason

    @property
    def ok(self) -> list[int]:
        return sorted(i for rows in self.rows.values() for i in rows)


def outcomes(table: pa.Table) -> Outcomes:
    ids = table.column("window_id").to_pylist()
    sources = [source_of(p) for p in table.column("path").to_pylist()]
    errors = table.column("error").to_pylist()
    rows: dict[str, list[int]] = {}
    for i, (source, error) in enumerate(zip(sources, errors)):
        if not error:
            rows.setdefault(source, []).append(i)
    return Outcomes(part_id(ids), rows, {s: [ids[i] for i in r] for s, r in rows.items()},
                    [{"window_id": w, "source": s, "reason": e} for w, s, e in zip(ids, sources, errors) if e])


# --------------------------------------------------------------------------- reading window shards
def source_of(path: str) -> str:
    """`<split>/<stem>` of a window shard's path: what a part records its rows under."""
    path = Path(str(path))
    return f"{path.parent.name}/{path.stem}"


def done_by_source(parts: list[dict]) -> dict[str, set[str]]:
    """The window ids the parts hold (done, whatever their outcome), per window shard."""
    done: dict[str, set[str]] = {}
    for p in parts:
        for source, ids in p["windows"].items():
            done.setdefault(source, set()).update(ids)
        for q in p.get("quarantined", ()):
            done.setdefault(q["source"], set()).add(q["window_id"])
    return done


def shards_to_do(shards: list[Path], parts: list[dict]) -> tuple[list[Path], set[str], dict[str, int]]:
    """(the window shards with windows no part holds, the done windows of those shards, the
    windows of every shard by `source_of`), from the shards' Parquet footers."""
    windows_in = {source_of(s): pq.read_metadata(s).num_rows for s in shards}
    done = done_by_source(parts)
    todo = [s for s in shards if len(done.get(source_of(s), ())) < windows_in[source_of(s)]]
    return todo, {w for s in todo for w in done.get(source_of(s), ())}, windows_in


def read_shards(batch: pa.Table, columns: list[str] | None = None, skip: list[str] = ()) -> pa.Table:
    """Ray Data map (one task per shard): a batch of window-shard paths -> their rows (`columns`,
    all when None, and the shard's `path`), less the windows in `skip` (a half-done shard's).

    A shard per block, not Ray's Parquet reader: that reader merges small files into one
    block, and a map's output leaves its task only at the block's end, so nothing would reach a
    job's writer until most of its work was done."""
    tables = []
    for path in batch.column("path").to_pylist():
        table = pq.read_table(path, columns=columns)
        if skip:
            table = table.filter(pc.invert(pc.is_in(table.column("window_id"), pa.array(skip, pa.string()))))
        tables.append(table.append_column("path", pa.array([path] * table.num_rows, pa.string())))
    return pa.concat_tables(tables)


def shard_stream(shards: list[Path], columns: list[str] | None, skip: set[str], num_cpus: float):
    """A Ray Dataset of the shards' rows, a block per shard (`read_shards`)."""
    import ray

    ds = ray.data.from_items([{"path": str(s)} for s in shards], override_num_blocks=len(shards))
    return ds.map_batches(read_shards, fn_kwargs={"columns": columns, "skip": sorted(skip)}, batch_size=1,
                          batch_format="pyarrow", num_cpus=num_cpus)
