"""The `vllm` and `ray_http` backends inside the annotation's one streaming execution.

Their models are Ray Data LLM processors (`empire.annotate.backends.RayLLMBackend`), Ray Data
pipelines themselves: they cannot be called from inside a stage, so the three steps become
three processors in the job's dataset, each followed by the step's validation:

    window rows --clip_requests--> (window_id, window, images, record)
      --caption processor--> Settle(caption) --plan processor--> Settle(plan)
      --consistency processor--> Settle(label) --windows_with_records--> AnnotationWriter

What rides along, as columns every processor carries through to its postprocess:
- `window`: the window's row (every dataset column and its shard's `path`) as Arrow IPC bytes,
  opaque to the processors, decoded once at the end for the part's window files;
- `images`: the frames as JPEG data URLs (JSON), for the caption and plan requests;
- `record`: the window's annotation record (JSON), the same fields and the same step functions
  (`empire.annotate.pipeline`) as the other backends use.

A window already decided (frames unreadable, or rejected by an earlier step) asks nothing of
the later processors: its row passes them untouched (`SKIPPED`).

One attempt per step, where the other backends re-ask `annotate.max_retries` times: the
requests are greedy (temperature 0), so the same prompt gets the same answer, and a retry per
step would be another processor (for vllm, another pool of engines). Transport failures are the
processor's to retry: `ray_http` retries 408/429/5xx and connection errors `annotate.http_retries`
times and then fails its task, which ends the job (a rerun resumes from the written parts); a
vLLM request that fails rejects its window with the error.
"""

from __future__ import annotations

import json

import pyarrow as pa

from empire.annotate.backends import SKIPPED, image_urls, with_images
from empire.annotate.pipeline import STEPS, conclude, new_record, settle, step_prompt
from empire.annotate.stage import CLIP_COLUMNS, window_frames, with_annotations

CARRIED = ("window_id", "window", "images", "record")
# The CPUs of each task that only moves a row's JSON and bytes between the processors: small,
# so that on a small node they run beside the read and frame tasks and the parts stream.
ROW_CPUS = 0.1


def _row_bytes(table: pa.Table, i: int) -> bytes:
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table.slice(i, 1))
    return sink.getvalue().to_pybytes()


def clip_requests(table: pa.Table, cfg, data_root: str | None, model_ids: dict[str, str]) -> pa.Table:
    """Window rows (pyarrow) -> one row per window with the CARRIED columns: the frames read
    (each recording opened once), a new record, rejected with `frames: ...` when they cannot be."""
    windows = table.select(CLIP_COLUMNS).to_pylist()
    frames, unreadable = window_frames(windows, cfg, data_root)
    records, images = [], []
    for w in windows:
        record = new_record(w["window_id"], model_ids, cfg.annotate.prompt_version)
        if w["window_id"] in unreadable:
            record.update(status="rejected", reject_reason=f"frames: {unreadable[w['window_id']]}")
        records.append(json.dumps(record))
        images.append(json.dumps(image_urls(frames[w["window_id"]])))
    return pa.table({"window_id": [w["window_id"] for w in windows],
                     "window": pa.array([_row_bytes(table, i) for i in range(table.num_rows)], pa.binary()),
                     "images": images, "record": records})


def messages(step: str, prompt_version: int):
    """The chat messages of `step` for a row, or None when its window is already decided."""
    def of(row: dict):
        record = json.loads(row["record"])
        if record["status"]:
            return None
        text = step_prompt(step, record, prompt_version)
        content = text if step == "label" else with_images(json.loads(row["images"]), text)
        return [{"role": "user", "content": content}]
    return of


def answered(row: dict, answer: str, error: str) -> dict:
    """A processor's postprocess: the carried columns, with the answer (or the request's error)."""
    return {**{k: row[k] for k in CARRIED}, "answer": answer, "error": error}


class Settle:
    """After a step's processor: its answer validated into the record (`settle`); a window
    whose answer fails is rejected, one that passes the last step takes its label."""

    def __init__(self, step: str):
        self.step = step

    def __call__(self, row: dict) -> dict:
        record = json.loads(row["record"])
        # A row the processor passed through (ours, or a vLLM request that failed) has no answer.
        inference_error = row.get("__inference_error__") or ""
        if inference_error != SKIPPED:
            error = inference_error or row.get("error") or ""
            raw = RuntimeError(error) if error else (row.get("answer") or "")
            if not settle(self.step, record, raw):
                record["status"] = "rejected"
            elif self.step == STEPS[-1]:
                conclude(record)
        # The frames are not needed after the plan.
        images = row["images"] if self.step == "caption" else "[]"
        return {"window_id": row["window_id"], "window": row["window"], "images": images,
                "record": json.dumps(record)}


def windows_with_records(batch: pa.Table) -> pa.Table:
    """The chain's rows -> the window rows with their annotation columns, as AnnotateStage gives them."""
    windows = pa.concat_tables([pa.ipc.open_stream(b).read_all() for b in batch.column("window").to_pylist()])
    return with_annotations(windows, [json.loads(r) for r in batch.column("record").to_pylist()])


def annotate_with_processors(ds, backend, cfg, data_root: str | None, cpus: float):
    """The annotation of a Ray dataset of window rows by a RayLLMBackend's processors: the
    window rows with their annotation columns (lazy). The frame tasks take `cpus` each."""
    version = cfg.annotate.prompt_version
    ds = ds.map_batches(clip_requests, fn_kwargs={"cfg": cfg, "data_root": data_root, "model_ids": backend.model_ids},
                        batch_size=cfg.annotate.batch_size, num_cpus=cpus, batch_format="pyarrow")
    for step in STEPS:
        ds = backend.processor(step, messages(step, version), answered, ROW_CPUS)(ds)
        ds = ds.map(Settle(step), num_cpus=ROW_CPUS)
    return ds.map_batches(windows_with_records, batch_size=cfg.annotate.batch_size, num_cpus=ROW_CPUS,
                          batch_format="pyarrow")
