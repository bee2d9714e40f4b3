"""The annotation table (docs/ANNOTATIONS.md): Parquet parts keyed by window_id, written by
`empire.annotate.stage.write_annotation_part`."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

ANNOTATION_SCHEMA = pa.schema([
    ("window_id", pa.string()), ("status", pa.string()), ("reject_reason", pa.string()), ("attempts", pa.int32()),
    ("caption", pa.string()), ("plan", pa.string()), ("label", pa.string()),
    ("caption_raw", pa.string()), ("plan_raw", pa.string()), ("label_raw", pa.string()),
    ("caption_model", pa.string()), ("plan_model", pa.string()), ("consistency_model", pa.string()),
    ("prompt_versions", pa.string()),
])


def read_annotations(folder: Path) -> dict[str, dict]:
    """Every annotated window of the parts in `folder` (OUT/annotations), by window id."""
    out: dict[str, dict] = {}
    for part in sorted(Path(folder).glob("part-*.parquet")):
        for row in pq.read_table(part).to_pylist():
            out[row["window_id"]] = row
    return out
