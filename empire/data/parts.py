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
import logging
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from empire.storage import Store, as_store, num_rows, read_table, without_options

logger = logging.getLogger(__name__)

PARTS_DIR = "parts"


def part_id(keys) -> str:
    """The part's name: 16 hex digits of SHA-256 over its sorted row keys."""
    return hashlib.sha256("\n".join(sorted(keys)).encode()).hexdigest()[:16]


def write_summary(out: Store | Path | str, summary: dict) -> str:
    """OUT/parts/<summary['part']>.json, whole or not at all: the part is done once this returns."""
    return as_store(out).write_json(f"{PARTS_DIR}/{summary['part']}.json", summary)


def summaries(out: Store | Path | str) -> list[dict]:
    """The part summaries in OUT, read only (none where OUT does not exist): what a job's checks
    read to know whether it has work to do, before anything is written or deleted."""
    store = as_store(out)
    return [store.read_json(p) for p in store.list(PARTS_DIR, ".json")]


def read_parts(out: Store | Path | str, *outputs: str) -> list[dict]:
    """The finished parts of OUT. Data files matching the globs `outputs` (relative to OUT) that
    no summary's `files` names, a run killed between the two writes, and temporary files are
    deleted, so their rows are done again."""
    store = as_store(out)
    parts = summaries(store)
    named = {f for p in parts for f in p["files"].values()}
    stale = [f for pattern in outputs for f in store.glob(pattern) if f not in named]
    stale += [f for pattern in outputs for f in store.glob(pattern + "*.tmp")] + store.list(PARTS_DIR, ".tmp")
    for f in stale:
        logger.warning("deleting %s/%s: an interrupted write (its rows are done again)", store, f)
        store.delete(f)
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


def predict_or_quarantine(raw: list[dict], predict, quarantined) -> list[dict]:
    """A batch stage's records for raw Parquet rows: `predict(decoded rows)` on the whole batch,
    and when it fails, row by row, so that a bad window becomes `quarantined(raw row, reason)`
    (its record with an `error`) while the others are still predicted."""
    from empire.data.schema import decode_row

    try:
        return predict([decode_row(r) for r in raw])
    except Exception:  # noqa: BLE001 - find the bad rows one by one
        records = []
        for r in raw:
            try:
                records += predict([decode_row(r)])
            except Exception as e:  # noqa: BLE001 - quarantined with its reason
                records.append(quarantined(r, f"{type(e).__name__}: {e}"))
        return records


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
    """`<split>/<stem>` of a window shard's path or URI: what a part records its rows under."""
    path = Path(without_options(str(path)))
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


def shards_to_do(shards: list[str], parts: list[dict]) -> tuple[list[str], set[str], dict[str, int]]:
    """(the window shards with windows no part holds, the done windows of those shards, the
    windows of every shard by `source_of`), from the shards' Parquet footers. A shard is a
    local path or a file URI (`Store.file_uri`)."""
    windows_in = {source_of(s): num_rows(str(s)) for s in shards}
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
        table = read_table(path, columns=columns)
        if skip:
            table = table.filter(pc.invert(pc.is_in(table.column("window_id"), pa.array(skip, pa.string()))))
        tables.append(table.append_column("path", pa.array([path] * table.num_rows, pa.string())))
    return pa.concat_tables(tables)


def shard_stream(shards: list[str], columns: list[str] | None, skip: set[str], num_cpus: float):
    """A Ray Dataset of the shards' rows (local paths or file URIs), a block per shard (`read_shards`)."""
    import ray

    ds = ray.data.from_items([{"path": str(s)} for s in shards], override_num_blocks=len(shards))
    return ds.map_batches(read_shards, fn_kwargs={"columns": columns, "skip": sorted(skip)}, batch_size=1,
                          batch_format="pyarrow", num_cpus=num_cpus)
