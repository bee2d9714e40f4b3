"""The training engine both stages run on: Ray Train workers, each a DeepSpeed engine.

A stage is a `Task`: its trainable module and parameter groups, its batch, its loss, its
held-out measure and its export (the job gives it its Ray Data stream). Everything else is here, written once:

- worker set-up (ranks, device, dtype) and `deepspeed.initialize` (ZeRO `train.zero_stage`,
  AdamW over the task's parameter groups, clipping, the accumulation the global batch needs);
- the loop: epochs or `max_steps` optimizer steps over the Ray Data shard, gradient
  accumulation, MLflow on rank 0 (loss and its parts, lr, windows/s, `resumed_at_step`,
  the held-out measure every `eval_every_steps`);
- checkpoints through `ray.train.report` (every rank's DeepSpeed state and the data position,
  `trainer_state.json`), resume from the newest one, and the ZeRO-3 gathered export.

The driver's side (one MLflow run across resumptions, the TorchTrainer with the stage's
resources, the newest checkpoint) is empire/train/driver.py.

The checkpoint layout is documented in docs/CHECKPOINTS.md.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from empire.config import config_to_dict
from empire.data.schema import decode_row
from empire.device import device_and_dtype
from empire.errors import UserError
from empire.storage import RunFolder, Store, push
from empire.train.deepspeed import (deepspeed_config, import_deepspeed, import_muon_uncompiled,
                                    skip_cpu_inference_ops)

logger = logging.getLogger("empire.train")
STATE_FILE = "trainer_state.json"
DS_TAG = "deepspeed"


@dataclass
class WorkerContext:
    rank: int
    world: int
    local_rank: int
    device: Any  # torch.device
    dtype: Any  # torch.bfloat16 on GPU with train.bf16, else None (fp32)

    @property
    def on_gpu(self) -> bool:
        return self.device.type == "cuda"


class Task:
    """What a stage supplies to the engine. Methods run on every worker unless they say not."""

    name = "task"  # also the Ray Train run name: OUT/ray/<name>/
    remote: str | None = None  # a URI `--out` that OUT (the local copy) mirrors: empire.storage.RunFolder

    def __init__(self, cfg, out: Path):
        self.cfg, self.out = cfg, Path(out)

    @property
    def stage(self):
        """The stage's config section (`cfg.stage1`, `cfg.stage2`)."""
        return getattr(self.cfg, self.name)

    def bundle_path(self) -> Path:
        """Where `export` puts the stage's result (OUT/planner, OUT/actor)."""
        raise NotImplementedError

    def finished(self) -> bool:
        """The driver's check: the run is complete, nothing to train (rank-independent)."""
        raise NotImplementedError

    def build(self, ctx: WorkerContext):
        """-> (the module DeepSpeed trains, parameter groups for AdamW)."""
        raise NotImplementedError

    def setup(self, ctx: WorkerContext, engine) -> None:
        """After deepspeed.initialize and resume: anything else the worker needs."""

    def train_tables(self):
        """The whole train set as Arrow tables, read by each worker itself (`stage.cache_shard`)."""
        raise NotImplementedError

    def batch(self, rows: list[dict], ctx: WorkerContext, train: bool = True) -> dict:
        """Decoded window rows -> the loss's inputs on ctx.device."""
        raise NotImplementedError

    def loss(self, engine, batch: dict) -> tuple[Any, dict[str, float]]:
        """-> (the scalar to back-propagate, named parts to log)."""
        raise NotImplementedError

    def evaluate(self, engine, ctx: WorkerContext, step: int) -> dict[str, float]:
        """The held-out measure, run on every rank in step (ZeRO-3 needs them all); rank 0's
        result is logged as `heldout.<name>`. Empty: nothing held out."""
        return {}

    def export(self, module, out: Path) -> None:
        """Rank 0 only, with the full weights gathered: write the bundle to `out`."""
        raise NotImplementedError

    def finish(self, engine, ctx: WorkerContext) -> None:
        """Every rank, after the export: the final evaluation (rank 0 writes it)."""

    def bundle_meta(self) -> Path:
        """The exported bundle's metadata file, which records the run's config."""
        raise NotImplementedError

    def check_finished_run(self) -> bool:
        """True when OUT holds this run finished; a finished run trained with other settings is the
        user's mistake (it is never trained again): the fields that differ and the fix."""
        if not self.finished():
            return False

        saved = json.loads(self.bundle_meta().read_text()).get("config", {})
        now = config_to_dict(self.cfg)
        ignored = {"resources", "log_every_steps", "checkpoint_every_steps", "eval_every_steps", "cache_shard"}
        changed = [f"{section}.{key}={saved[section][key]!r} -> {value!r}"
                   for section in ("train", self.name, "actor" if self.name == "stage2" else "planner")
                   for key, value in now[section].items()
                   if key not in ignored and section in saved and key in saved[section] and saved[section][key] != value
                   and not (section == "train" and key in ("max_failures",))]
        if changed:
            raise UserError(f"{self.out} holds a finished {self.name} run with other settings ({'; '.join(changed)}); "
                            f"a finished run is not trained again: use a new --out (or the old settings)")
        return True

    def finished_result(self) -> dict | None:
        """A rerun of a finished run: its eval.json, and a line saying so (`check_finished_run`
        refuses other settings); None when OUT holds no finished run."""
        if not self.check_finished_run():
            return None
        stage = {"stage1": "Stage I", "stage2": "Stage II"}.get(self.name, self.name)
        logging.getLogger(f"empire.{self.name}").info("%s already finished in %s", stage, self.out)
        return json.loads((self.out / "eval.json").read_text())


# --------------------------------------------------------------------------- parameter groups
def parameter_groups(named: list[tuple[str, Any]], lr: float, weight_decay: float, no_decay_1d: bool,
                     special: dict[str, float] | None = None) -> list[dict]:
    """AdamW groups: parameters whose name starts with a key of `special` at that lr, the rest
    at `lr`; with `no_decay_1d`, biases and 1-D weights (norms, embeddings' scales) without
    weight decay. Frozen parameters are left out; empty groups are dropped."""
    groups: dict[tuple[float, bool], list] = {}
    for name, p in named:
        if not p.requires_grad:
            continue
        group_lr = next((v for k, v in (special or {}).items() if name.startswith(k) and v), lr)
        decay = not (no_decay_1d and (p.ndim < 2 or name.endswith(".bias")))
        groups.setdefault((group_lr, decay), []).append(p)
    return [{"params": ps, "lr": glr, "weight_decay": weight_decay if decay else 0.0}
            for (glr, decay), ps in groups.items()]


# --------------------------------------------------------------------------- the worker loop
def arrow_rows(batch) -> list[dict]:
    return [decode_row(r) for r in batch.to_pylist()]


def windows_of_rank(batches, rank: int, world: int) -> list[dict]:
    """The whole train set (every worker reads it once, `stage.cache_shard`: a few hundred
    windows, for which a Ray Data execution per worker costs more than the read) -> this rank's share:
    sorted by window id, every world-th window, cut to the same count on every rank (ranks must
    take the same number of steps). Which worker trains on which windows then follows from the
    data alone, not from the placement or Ray Data's dynamic split: with the same config a run
    gives the same weights on one node or several (tests/test_multinode.py)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    batches = list(batches)
    if not batches:
        return []
    table = pa.concat_tables(batches)
    order = pc.sort_indices(table, sort_keys=[("window_id", "ascending")]).to_numpy()
    return arrow_rows(table.take(order[rank::world][:len(order) // world]))


def _epoch_from_memory(rows: list[dict], micro_batch: int, seed: int):
    import numpy as np

    order = np.random.default_rng(seed).permutation(len(rows))
    for start in range(0, len(order) - micro_batch + 1, micro_batch):  # drop_last, as the stream does
        yield [rows[i] for i in order[start:start + micro_batch]]


def worker_context(train, use_gpu: bool) -> WorkerContext:
    import ray.train
    import torch

    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    for key, value in {"RANK": rank, "LOCAL_RANK": ctx.get_local_rank(), "WORLD_SIZE": world}.items():
        os.environ.setdefault(key, str(value))  # DeepSpeed reads these; the process group exists already
    on_gpu = use_gpu and torch.cuda.is_available()
    device, dtype = device_and_dtype(torch.device("cuda", ctx.get_local_rank()) if on_gpu else "cpu", train.bf16)
    return WorkerContext(rank, world, ctx.get_local_rank(), device, dtype)


def train_loop_per_worker(loop: dict) -> None:
    import ray.train
    import torch

    deepspeed = import_deepspeed()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    task: Task = loop["task"]
    train, stage = task.cfg.train, task.stage
    ctx = worker_context(train, stage.resources.use_gpu)
    rank = ctx.rank
    if rank == 0:  # the one rank that logs to the run (the others skip importing MLflow)
        import mlflow
    torch.manual_seed(train.seed)  # the same initialisation on every rank
    model, groups = task.build(ctx)
    optimizer = torch.optim.AdamW(groups, lr=stage.lr, betas=tuple(train.betas), weight_decay=train.weight_decay)
    ds_config = deepspeed_config(train, stage.global_batch_size, stage.micro_batch, ctx.world, ctx.on_gpu)
    started = time.time()
    if not ctx.on_gpu:
        skip_cpu_inference_ops()
    import_muon_uncompiled()
    engine, _, _, _ = deepspeed.initialize(model=model, optimizer=optimizer, config=ds_config)
    if rank == 0:
        logger.info("%s: DeepSpeed ZeRO-%d engine on %d workers in %.1f s (accumulation %d)", task.name,
                    train.zero_stage, ctx.world, time.time() - started, ds_config["gradient_accumulation_steps"])

    state = {"epoch": 0, "micro_batches_in_epoch": 0, "global_step": 0, "windows_seen": 0}
    checkpoint = ray.train.get_checkpoint()
    if checkpoint is None and loop.get("resume_from"):
        checkpoint = ray.train.Checkpoint(loop["resume_from"])  # a local path or a storage URI
    if checkpoint:
        # In place when local; under a URI fetched to a temporary folder that is removed after
        # (to_directory() would leave a copy of every rank's ZeRO state in /tmp on each resume).
        with checkpoint.as_directory() as resume:
            engine.load_checkpoint(resume, tag=DS_TAG)
            state = json.loads((Path(resume) / STATE_FILE).read_text())
        if rank == 0:
            logger.info("resumed from %s at step %d", checkpoint.path, state["global_step"])
    # Draws (noise, dropout, masking) differ between ranks and between resumptions.
    torch.manual_seed(train.seed + 1 + rank + 7919 * state["global_step"])
    task.setup(ctx, engine)

    tracking = None
    if rank == 0:
        mlflow.set_tracking_uri(loop["tracking_uri"])
        tracking = mlflow.start_run(run_id=loop["mlflow_run_id"])
        mlflow.log_metric("resumed_at_step", state["global_step"], step=state["global_step"])

    accumulation = ds_config["gradient_accumulation_steps"]
    max_steps = stage.max_steps or None
    shard = None if stage.cache_shard else ray.train.get_dataset_shard("train")
    losses: list[float] = []
    parts: dict[str, list[float]] = {}
    t0, windows0 = time.time(), state["windows_seen"]

    def save(final: bool = False) -> None:
        metrics = {"step": state["global_step"], "loss": float(sum(losses) / max(len(losses), 1)), "final": final}
        with tempfile.TemporaryDirectory() as tmp:
            engine.save_checkpoint(tmp, tag=DS_TAG)  # every rank writes its ZeRO shard
            if rank == 0:
                (Path(tmp) / STATE_FILE).write_text(json.dumps(state))
            ray.train.report(metrics, checkpoint=ray.train.Checkpoint.from_directory(tmp))

    evaluated_at = [-1]

    def held_out() -> None:
        if evaluated_at[0] == state["global_step"]:  # the last step may be a multiple of eval_every_steps
            return
        evaluated_at[0] = state["global_step"]
        engine.module.eval()
        with torch.no_grad():
            metrics = task.evaluate(engine, ctx, state["global_step"])
        engine.module.train()
        if rank == 0 and metrics:
            mlflow.log_metrics({f"heldout.{k}": v for k, v in metrics.items()}, step=state["global_step"])

    done = max_steps is not None and state["global_step"] >= max_steps
    engine.train()
    cached: list[dict] | None = None
    while not done and state["epoch"] < stage.epochs:
        skip = state["micro_batches_in_epoch"]  # a resumed epoch skips what it already trained on
        if stage.cache_shard:
            if cached is None:  # one pass of Ray Data, then epochs from memory (small datasets)
                cached = windows_of_rank(task.train_tables(), rank, ctx.world)
            batches = _epoch_from_memory(cached, stage.micro_batch, train.seed + state["epoch"])
        else:
            batches = (arrow_rows(b) for b in shard.iter_batches(
                batch_size=stage.micro_batch, batch_format="pyarrow", drop_last=True,
                local_shuffle_buffer_size=max(64, 4 * stage.micro_batch), local_shuffle_seed=train.seed + state["epoch"]))
        index = -1
        for index, rows in enumerate(batches):
            if index < skip:
                continue
            loss, named = task.loss(engine, task.batch(rows, ctx))
            engine.backward(loss)
            boundary = engine.is_gradient_accumulation_boundary()
            engine.step()
            losses.append(float(loss.detach()))
            for k, v in named.items():
                parts.setdefault(k, []).append(v)
            state["micro_batches_in_epoch"] = index + 1
            state["windows_seen"] += len(rows) * ctx.world
            if not boundary:
                continue
            state["global_step"] += 1
            step = state["global_step"]
            if rank == 0 and step % stage.log_every_steps == 0:
                window = accumulation * stage.log_every_steps
                elapsed = time.time() - t0
                metrics = {"loss": sum(losses[-window:]) / len(losses[-window:]),
                           "lr": optimizer.param_groups[0]["lr"], "epoch": state["epoch"],
                           "windows_per_s": (state["windows_seen"] - windows0) / max(elapsed, 1e-9)}
                metrics.update({f"loss.{k}": sum(v[-window:]) / len(v[-window:]) for k, v in parts.items()})
                mlflow.log_metrics(metrics, step=step)
            if stage.eval_every_steps and step % stage.eval_every_steps == 0:
                held_out()
            if max_steps is not None and step >= max_steps:
                done = True
                break
            if step % stage.checkpoint_every_steps == 0:
                save()
        else:
            if index < 0:  # an epoch without one micro-batch: the run would never take a step
                raise RuntimeError(f"{task.name}: worker {rank} got fewer windows than {task.name}.micro_batch "
                                   f"{stage.micro_batch} in an epoch; lower {task.name}.micro_batch or "
                                   f"{task.name}.resources.workers, or train on more windows")
            state["epoch"] += 1
            state["micro_batches_in_epoch"] = 0
    held_out()
    save(final=True)
    export(task, engine, rank, train.zero_stage)
    engine.module.eval()
    with torch.no_grad():
        task.finish(engine, ctx)
    if rank == 0 and task.remote:  # the bundle and eval.json, from whichever node rank 0 is on (OUT is
        push(task.out, Store(task.remote), RunFolder.KEPT_APART)  # the driver's working-copy path there too)
    if tracking is not None:
        mlflow.end_run()


def export(task: Task, engine, rank: int, zero_stage: int) -> None:
    """The task's bundle, written by rank 0 (ZeRO-3 gathers the full weights first), atomically."""
    import deepspeed
    import torch.distributed as dist

    gather = (deepspeed.zero.GatheredParameters(list(engine.module.parameters()), modifier_rank=None)
              if zero_stage == 3 else contextlib.nullcontext())
    with gather:
        if rank == 0:
            final = task.bundle_path()
            tmp = final.with_name(final.name + ".tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            task.export(engine.module, tmp)
            shutil.rmtree(final, ignore_errors=True)
            tmp.rename(final)
    if dist.is_initialized():
        dist.barrier()
