"""The evaluation's stages: window rows -> prediction records (`EvaluateStage`, a Ray Data actor
or a plain callable) -> parts written by the worker (`PredictionWriter`).

Loads the models once (`empire.inference.PlanThenAct`); each batch is planned in one `generate`
call and sampled K times per window from its one plan encoding, once per sampler (the configured
one, then each other of `eval.protocols`: empire.eval.protocols). A batch that fails is retried
row by row, so a bad window is quarantined with its reason (the `error` column) and the others
are still scored.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from empire.data.parts import outcomes, predict_or_quarantine, write_summary
from empire.eval.motion import METRICS
from empire.eval.predictions import ARRAYS, SAMPLED, SAMPLED_SCHEMA, SCHEMA, STAGES, records_to_table, window_record
from empire.inference import PlanThenAct, window_seed
from empire.storage import as_store

STAGE_SCHEMA = SCHEMA.append(pa.field("error", pa.string()))
INPUT_COLUMNS = ["window_id", "split", "task", "image_jpeg", "fov", "depth_features", "depth_shape", "caption",
                 "states", "valid", "joints", "arkit_joints"]


class EvaluateStage:
    def __init__(self, planner: str, actor: str, mano_dir: str, depth_model: str | None = None, k: int = 8,
                 steps: int | None = None, cfg_scale: float | None = None, seed: int = 0,
                 leak_future_mask: bool = False, use_gpu: bool = False,
                 bf16: bool = True, threads: int = 0, carry: tuple[str, ...] = (), record: tuple[str, ...] = (),
                 samples_out=None, protocols: dict[str, dict] | None = None):
        import torch

        self.carry = tuple(carry)  # input columns passed through to the output (the job's bookkeeping)
        # Windows whose K samples are kept for their Rerun recording (eval.rerun), under samples_out (OUT).
        self.record, self.samples_out = frozenset(record), samples_out
        if threads:
            torch.set_num_threads(threads)
        device = "cuda" if use_gpu and torch.cuda.is_available() else "cpu"
        self.model = PlanThenAct.load(planner, actor, mano_dir, depth_model, device=device, bf16=bf16)
        self.k, self.steps, self.cfg_scale, self.seed = k, steps, cfg_scale, seed
        self.leak_future_mask = leak_future_mask
        # More samplers on the same plans and seeds (empire.eval.protocols.extra): name -> settings;
        # each adds its SAMPLED columns as `<name>.<column>` to the output.
        self.protocols = {n: (p["euler_steps"], p["cfg_scale"]) for n, p in (protocols or {}).items()}

    def predict(self, rows: list[dict]) -> list[dict]:
        forecast = self.model(rows, k=self.k, steps=self.steps, cfg_scale=self.cfg_scale,
                              seeds=[window_seed(self.seed, r["window_id"]) for r in rows],
                              leak_future_mask=self.leak_future_mask, also=self.protocols)
        seconds = [forecast.seconds.get(stage, 0.0) / len(rows) for stage in STAGES]
        # Another sampler's share: the same preprocessing, depth and plan, its own actor (joints included).
        shared = {stage: forecast.seconds.get(stage, 0.0) / len(rows) for stage in ("preprocess", "depth", "plan")}
        for i, row in enumerate(rows):
            if row["window_id"] in self.record:
                from empire.viz.rerun import save_samples

                save_samples(as_store(self.samples_out), row["window_id"], forecast.joints[i])

        def also(i: int, row: dict) -> dict:
            out = {}
            for name, (joints, deployable, spent) in forecast.also.items():
                share = [shared.get(stage, spent / len(rows) if stage == "actor" else 0.0) for stage in STAGES]
                out[name] = window_record(row, forecast.plans[i], forecast.closed[i], joints[i], int(deployable[i]),
                                          share)
            return out

        return [{**window_record(row, forecast.plans[i], forecast.closed[i], forecast.joints[i],
                                 int(forecast.deployable[i]), seconds), "error": "", "also": also(i, row)}
                for i, row in enumerate(rows)]

    def __call__(self, table: pa.Table) -> pa.Table:
        records = predict_or_quarantine(table.drop_columns(list(self.carry)).to_pylist(), self.predict, quarantined)
        out = records_to_table(records).append_column("error", pa.array([r["error"] for r in records], pa.string()))
        for name in self.protocols:  # a quarantined window's placeholder stands in for each sampler's record
            sampled = records_to_table([r.get("also", {}).get(name, r) for r in records])
            for column in SAMPLED:
                out = out.append_column(f"{name}.{column}", sampled.column(column))
        for name in self.carry:  # the records keep the input's row order
            out = out.append_column(name, table.column(name))
        return out


PREDICTION_FILES = "predictions.parquet/*.parquet"
PROTOCOL_FILES = "protocols/*/predictions.parquet/*.parquet"  # the other samplers' (empire.eval.protocols)


def protocol_folder(name: str) -> str:
    """OUT's folder of another sampler's predictions (SAMPLED columns, by window id)."""
    return f"protocols/{name}/predictions.parquet"


class PredictionWriter:
    """The evaluation's last stage (Ray Data, one actor): a batch of `EvaluateStage` rows, with
    the `path` of the window shard each came from -> one part (`empire.data.parts`):
    OUT/predictions.parquet/part-<id>.parquet (the scored windows), then OUT/parts/<id>.json
    with the protocol, the window ids scored per shard and the quarantine. Returns one small
    row per part."""

    def __init__(self, out, protocol: dict):
        self.out, self.protocol = as_store(out), protocol  # a folder or a filesystem URI
        self.also = tuple(protocol.get("protocols", {}))  # the other samplers' tables (EvaluateStage.protocols)

    def __call__(self, table: pa.Table) -> pa.Table:
        done = outcomes(table)
        files = {}
        if done.ok:
            files["predictions"] = f"predictions.parquet/part-{done.part}.parquet"
            ok = table.take(pa.array(done.ok, pa.int64()))
            self.out.write_table(ok.select(SCHEMA.names).cast(SCHEMA), files["predictions"])
            for name in self.also:
                files[f"predictions.{name}"] = f"{protocol_folder(name)}/part-{done.part}.parquet"
                sampled = ok.select(["window_id", *(f"{name}.{c}" for c in SAMPLED)])
                self.out.write_table(sampled.rename_columns(SAMPLED_SCHEMA.names).cast(SAMPLED_SCHEMA),
                                     files[f"predictions.{name}"])
        write_summary(self.out, {"part": done.part, "protocol": self.protocol, "files": files, "windows": done.windows,
                                 "quarantined": done.quarantined})
        return pa.table({"part": [done.part], "scored": [len(done.ok)], "quarantined": [len(done.quarantined)]})


def quarantined(row: dict, reason: str) -> dict:
    """A placeholder record for a window that could not be scored (dropped before writing)."""
    return {"window_id": row.get("window_id", ""), "task": row.get("task", ""), "split": row.get("split", ""),
            "plan": "", "closed": False, **{name: np.zeros(shape) for name, shape in ARRAYS.items()},
            **{f"sample_{m}": np.zeros(0) for m in METRICS}, "oracle": 0, "deployable": 0, "stage_seconds": np.zeros(len(STAGES)),
            "error": reason}
