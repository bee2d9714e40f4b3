"""The annotation table (docs/ANNOTATIONS.md): append-only Parquet parts keyed by window_id."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from empire.data.schema import write_table

ANNOTATION_SCHEMA = pa.schema([
    ("window_id", pa.string()), ("status", pa.string()), ("reject_reason", pa.string()), ("attempts", pa.int32()),
    ("caption", pa.string()), ("plan", pa.string()), ("label", pa.string()),
    ("caption_raw", pa.string()), ("plan_raw", pa.string()), ("label_raw", pa.string()),
    ("caption_model", pa.string()), ("plan_model", pa.string()), ("consistency_model", pa.string()),
    ("prompt_versions", pa.string()),
])


def read_annotations(folder: Path) -> dict[str, dict]:
    """Every annotated window, the latest part winning (parts are never rewritten)."""
    out: dict[str, dict] = {}
    for part in sorted(Path(folder).glob("part-*.parquet")):
        for row in pq.read_table(part).to_pylist():
            out[row["window_id"]] = row
    return out


def write_part(folder: Path, records: list[dict]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    index = len(list(folder.glob("part-*.parquet")))
    path = folder / f"part-{index:05d}.parquet"
    write_table(pa.Table.from_pylist(records, schema=ANNOTATION_SCHEMA), path)
    return path
