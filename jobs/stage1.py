"""Stage I, Learn to Plan: train the planner on plan tokens with Ray Train + DeepSpeed ZeRO.

    python jobs/stage1.py --config tiny --dataset ANNOTATED --out OUT [--base PATH_OR_ID] [key=value ...]
    ray job submit --working-dir . -- python jobs/stage1.py --config paper --dataset ... --out ...

ANNOTATED is jobs/annotate.py's output (consistent windows with caption and plan). The planner
starts from `--base` (default `planner.pretrained`, e.g. google/paligemma2-3b-mix-224; the tiny
preset builds a random one under OUT/base). Ray Data streams the train splits to
`train.num_workers` TorchTrainer workers; each wraps the planner in a DeepSpeed engine (ZeRO
stage `train.zero_stage`, AdamW, constant lr, clipping). Writes under OUT:
  ray/stage1/checkpoint_*/  DeepSpeed state + trainer_state.json, every train.checkpoint_every_steps
  planner/                  the final planner bundle (docs/CHECKPOINTS.md), loadable with nothing else
  eval.json                 train.final_eval_windows held-out windows (0 = all), decoded on the workers,
                            scored against the ground truth beside a chance baseline
  config.yaml, mlflow_run.json
MLflow (rank 0): params, loss, lr, windows/s, and every train.eval_every_steps the decoded plans of
train.eval_windows held-out windows beside their ground truth. A rerun resumes from the newest
checkpoint (model, optimizer and data position); a finished run is not trained again.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install

from empire.config import config_to_dict, load_config, save_config  # noqa: E402
from empire.tracking import mlflow_run, tracking_uri  # noqa: E402

logger = logging.getLogger("empire.stage1")
TRAIN_COLUMNS = ["window_id", "split", "image_jpeg", "fov", "depth_features", "depth_shape", "caption", "plan"]
STATE_FILE = "trainer_state.json"
DS_TAG = "deepspeed"


# --------------------------------------------------------------------------- data
def split_files(dataset: Path, splits) -> list[str]:
    files = [str(f) for s in splits for f in sorted((dataset / "windows" / s).glob("*.parquet"))]
    return files


def held_out_rows(dataset: Path, cfg, limit: int | None = None) -> list[dict]:
    from empire.data.schema import load_windows

    rows = [r for s in cfg.data.test_splits if (dataset / "windows" / s).exists()
            for r in load_windows(dataset, split=s, columns=TRAIN_COLUMNS)]
    return rows[:limit] if limit else rows


def arrow_rows(batch) -> list[dict]:
    from empire.data.schema import decode_row

    return [decode_row(r) for r in batch.to_pylist()]


# --------------------------------------------------------------------------- the worker loop
def train_loop_per_worker(loop: dict) -> None:
    import deepspeed
    import mlflow
    import ray.train
    import torch

    from empire.eval.plans import plan_scores
    from empire.models.planner import Planner, trainable_parameters
    from empire.train.deepspeed import deepspeed_config

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    cfg, train = loop["cfg"], loop["cfg"].train
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    for key, value in {"RANK": rank, "LOCAL_RANK": ctx.get_local_rank(), "WORLD_SIZE": world}.items():
        os.environ.setdefault(key, str(value))  # DeepSpeed reads these; the process group exists already
    on_gpu = torch.cuda.is_available() and train.use_gpu
    device = torch.device("cuda", ctx.get_local_rank()) if on_gpu else torch.device("cpu")
    torch.manual_seed(train.seed)

    dtype = torch.bfloat16 if on_gpu and train.bf16 else None  # half the host memory per worker at 3B
    planner, processor = Planner.from_base(loop["base"], cfg.planner, dtype=dtype)
    if on_gpu and train.activation_checkpointing:
        planner.enable_activation_checkpointing()
    optimizer = torch.optim.AdamW(trainable_parameters(planner), lr=train.stage1_lr, betas=tuple(train.betas),
                                  weight_decay=train.weight_decay)
    ds_config = deepspeed_config(train, train.stage1_micro_batch, world, on_gpu)
    started = time.time()
    engine, _, _, _ = deepspeed.initialize(model=planner, optimizer=optimizer, config=ds_config)
    if rank == 0:
        logger.info("DeepSpeed ZeRO-%d engine on %d workers in %.1f s (accumulation %d)", train.zero_stage, world,
                    time.time() - started, ds_config["gradient_accumulation_steps"])

    state = {"epoch": 0, "micro_batches_in_epoch": 0, "global_step": 0, "windows_seen": 0}
    checkpoint = ray.train.get_checkpoint()
    resume = checkpoint.to_directory() if checkpoint else loop.get("resume_from")
    if resume:
        engine.load_checkpoint(resume, tag=DS_TAG)
        state = json.loads((Path(resume) / STATE_FILE).read_text())
        if rank == 0:
            logger.info("resumed from %s at step %d", resume, state["global_step"])

    tracking = None
    if rank == 0:
        mlflow.set_tracking_uri(loop["tracking_uri"])
        tracking = mlflow.start_run(run_id=loop["mlflow_run_id"])
        mlflow.log_metric("resumed_at_step", state["global_step"], step=state["global_step"])

    eval_rows = loop["eval_rows"]
    accumulation = ds_config["gradient_accumulation_steps"]
    max_steps = train.max_steps or None
    shard = ray.train.get_dataset_shard("train")
    losses, t0, windows0 = [], time.time(), state["windows_seen"]

    def save(final: bool = False) -> None:
        metrics = {"step": state["global_step"], "loss": float(sum(losses) / max(len(losses), 1)), "final": final}
        with tempfile.TemporaryDirectory() as tmp:
            engine.save_checkpoint(tmp, tag=DS_TAG)  # every rank writes its ZeRO shard
            if rank == 0:
                (Path(tmp) / STATE_FILE).write_text(json.dumps(state))
            ray.train.report(metrics, checkpoint=ray.train.Checkpoint.from_directory(tmp))

    def decode(rows: list[dict]) -> list[str]:
        # Every rank decodes the same rows in step (under ZeRO-3 each forward needs all ranks).
        engine.module.eval()
        text = []
        for start in range(0, len(rows), 16):
            batch = {k: v.to(device) for k, v in processor(rows[start:start + 16], with_plans=False).items()}
            text += engine.module.generate(batch, processor, keep_hidden=False).text
        engine.module.train()
        return text

    def decode_held_out() -> None:
        predicted = decode(eval_rows)
        if rank == 0:
            truth = [r["plan"] for r in eval_rows]
            scores = plan_scores(predicted, truth)
            mlflow.log_metrics({f"heldout.{k}": v for k, v in scores.items()}, step=state["global_step"])
            mlflow.log_text("\n\n".join(f"## {r['window_id']}\ncaption: {r['caption']}\npredicted: {p}\ntruth:     {t}"
                                        for r, p, t in zip(eval_rows, predicted, truth)),
                            f"plans/step-{state['global_step']:07d}.md")

    done = max_steps is not None and state["global_step"] >= max_steps
    engine.train()
    cached: list[dict] | None = None
    while not done and state["epoch"] < train.stage1_epochs:
        skip = state["micro_batches_in_epoch"]  # a resumed epoch skips what it already trained on
        if train.cache_shard:
            if cached is None:  # one pass of Ray Data, then epochs from memory (small datasets)
                cached = [r for b in shard.iter_batches(batch_size=256, batch_format="pyarrow") for r in arrow_rows(b)]
            batches = _epoch_from_memory(cached, train.stage1_micro_batch, train.seed + state["epoch"])
        else:
            batches = (arrow_rows(b) for b in shard.iter_batches(
                batch_size=train.stage1_micro_batch, batch_format="pyarrow", drop_last=True,
                local_shuffle_buffer_size=64, local_shuffle_seed=train.seed + state["epoch"]))
        for index, rows in enumerate(batches):
            if index < skip:
                continue
            inputs = {k: v.to(device) for k, v in processor(rows).items()}
            loss = engine(**inputs)
            engine.backward(loss)
            boundary = engine.is_gradient_accumulation_boundary()
            engine.step()
            losses.append(float(loss))
            state["micro_batches_in_epoch"] = index + 1
            state["windows_seen"] += len(rows) * world
            if not boundary:
                continue
            state["global_step"] += 1
            step = state["global_step"]
            if rank == 0 and step % train.log_every_steps == 0:
                elapsed = time.time() - t0
                mlflow.log_metrics({"loss": sum(losses[-accumulation * train.log_every_steps:])
                                    / len(losses[-accumulation * train.log_every_steps:]),
                                    "lr": optimizer.param_groups[0]["lr"], "epoch": state["epoch"],
                                    "windows_per_s": (state["windows_seen"] - windows0) / max(elapsed, 1e-9)},
                                   step=step)
            if eval_rows and step % train.eval_every_steps == 0:
                decode_held_out()
            if max_steps is not None and step >= max_steps:
                done = True
                break
            if step % train.checkpoint_every_steps == 0:
                save()
        else:
            state["epoch"] += 1
            state["micro_batches_in_epoch"] = 0
    if eval_rows:
        decode_held_out()
    save(final=True)
    export_planner(engine, processor, loop, rank, train.zero_stage)
    # The held-out evaluation runs here, on the workers' devices, not on the driver.
    dataset = Path(loop["dataset"])
    final_rows = held_out_rows(dataset, cfg, train.final_eval_windows or None)
    predicted = decode(final_rows) if final_rows else []
    if rank == 0:  # written even when there is nothing held out: it also marks the run finished
        result = score_plans(predicted, final_rows, dataset, cfg) if final_rows else {}
        (Path(loop["out"]) / "eval.json").write_text(json.dumps(result, indent=2))
    if tracking is not None:
        mlflow.end_run()


def _epoch_from_memory(rows: list[dict], micro_batch: int, seed: int):
    import numpy as np

    order = np.random.default_rng(seed).permutation(len(rows))
    for start in range(0, len(order) - micro_batch + 1, micro_batch):  # drop_last, as the stream does
        yield [rows[i] for i in order[start:start + micro_batch]]


def export_planner(engine, processor, loop: dict, rank: int, zero_stage: int) -> None:
    """The final planner bundle, written by rank 0 (ZeRO-3 gathers the full weights first)."""
    import contextlib

    import deepspeed
    import torch.distributed as dist

    gather = (deepspeed.zero.GatheredParameters(list(engine.module.parameters()), modifier_rank=None)
              if zero_stage == 3 else contextlib.nullcontext())
    with gather:
        if rank == 0:
            out = Path(loop["out"]) / "planner"
            tmp = out.with_name("planner.tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            engine.module.save_pretrained(tmp, processor, loop["statistics"], loop["config_dict"],
                                          {"stage": "stage1", "base": loop["base"]})
            shutil.rmtree(out, ignore_errors=True)
            tmp.rename(out)
    if dist.is_initialized():
        dist.barrier()


# --------------------------------------------------------------------------- the driver
def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest checkpoint Ray Train registered for this run (complete on every rank).

    A rerun with the same RunConfig(name, storage_path) gets it from `ray.train.get_checkpoint()`
    as well; the path also goes to the workers explicitly, so the resume does not hinge on that.
    """
    snapshot = run_dir / "checkpoint_manager_snapshot.json"
    if not snapshot.exists():
        return None
    latest = json.loads(snapshot.read_text()).get("latest_checkpoint_result")
    if not latest:
        return None
    path = run_dir / latest["checkpoint_dir_name"]
    return path if (path / STATE_FILE).exists() else None


def base_checkpoint(cfg, out: Path, base: str | None) -> str:
    if base or cfg.planner.pretrained:
        return str(base or cfg.planner.pretrained)
    from empire.models.tiny import save_tiny_paligemma

    return str(save_tiny_paligemma(out / "base", cfg.planner, seed=cfg.train.seed))


def is_synthetic(dataset: Path) -> bool:
    """Whether the windows come from the synthetic generator (its plans form a known catalogue)."""
    manifest = dataset / "manifest.json"
    if not manifest.exists():
        return False
    meta = json.loads(manifest.read_text())
    if "data_root" not in meta and meta.get("dataset"):  # an annotated dataset: look at its source
        return is_synthetic(Path(meta["dataset"]))
    root = meta.get("data_root")
    return bool(root) and (Path(root) / "synthetic.json").exists()


def score_plans(predicted: list[str], rows: list[dict], dataset: Path, cfg) -> dict:
    """Decoded held-out plans against the ground truth, beside the chance baseline (each window
    gets a random training plan); template and slot accuracy where the data are synthetic."""
    from empire.data.schema import load_windows
    from empire.eval.plans import chance_plans, plan_scores

    truth = [r["plan"] for r in rows]
    catalogue = None
    if is_synthetic(dataset):
        from empire.data.synthetic import plan_catalogue

        catalogue = plan_catalogue()
    train_plans = [r["plan"] for s in cfg.data.train_splits if (dataset / "windows" / s).exists()
                   for r in load_windows(dataset, split=s, columns=["plan"])]
    return {"planner": plan_scores(predicted, truth, catalogue),
            "chance": plan_scores(chance_plans(train_plans, len(truth), cfg.train.seed), truth, catalogue),
            "measures": "exact match; word-level similarity; on synthetic data, template = a valid plan of the "
                        "right task and slots = share of the variant's slots right",
            "examples": [{"window_id": r["window_id"], "predicted": p, "truth": t}
                         for r, p, t in list(zip(rows, predicted, truth))[:8]]}


def stage1(cfg, dataset: Path, out: Path, base: str | None = None) -> dict:
    import mlflow
    import ray
    from ray.train import CheckpointConfig, FailureConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    out = out.resolve()
    dataset = dataset.resolve()
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.yaml")
    if (out / "planner" / "planner.json").exists() and (out / "eval.json").exists():
        logger.info("Stage I already finished in %s", out)
        return json.loads((out / "eval.json").read_text())
    files = split_files(dataset, cfg.data.train_splits)
    if not files:
        raise FileNotFoundError(f"no training windows under {dataset}/windows/<{'|'.join(cfg.data.train_splits)}>; "
                                f"run jobs/annotate.py first")
    base = base_checkpoint(cfg, out, base)
    statistics = json.loads((dataset / "statistics.json").read_text()) if (dataset / "statistics.json").exists() else {}

    # One MLflow run for the whole training, across resumptions.
    run_file = out / "mlflow_run.json"
    if run_file.exists():
        run_id = json.loads(run_file.read_text())["run_id"]
    else:
        with mlflow_run(cfg, out, run_name="stage1") as run:
            mlflow.log_params({"base": base, "dataset": str(dataset), "train_files": len(files)})
            run_id = run.info.run_id
        run_file.write_text(json.dumps({"run_id": run_id, "tracking_uri": tracking_uri(cfg, out)}))

    if not ray.is_initialized():
        ray.init(log_to_driver=True)
    ray.data.DataContext.get_current().enable_progress_bars = False  # the job log stays readable
    train_ds = ray.data.read_parquet(files, columns=TRAIN_COLUMNS)
    storage = out / "ray"
    resume = latest_checkpoint(storage / "stage1")
    if resume:
        logger.info("resuming from %s", resume)
    loop = {"cfg": cfg, "base": base, "out": str(out), "dataset": str(dataset), "statistics": statistics, "config_dict": config_to_dict(cfg),
            "tracking_uri": tracking_uri(cfg, out), "mlflow_run_id": run_id, "resume_from": str(resume) if resume else None,
            "eval_rows": held_out_rows(dataset, cfg, cfg.train.eval_windows)}
    on_gpu = cfg.train.use_gpu
    trainer = TorchTrainer(
        train_loop_per_worker, train_loop_config=loop, datasets={"train": train_ds},
        scaling_config=ScalingConfig(num_workers=cfg.train.num_workers, use_gpu=on_gpu,
                                     resources_per_worker={"CPU": cfg.train.cpus_per_worker,
                                                           **({"GPU": 1} if on_gpu else {})}),
        run_config=RunConfig(name="stage1", storage_path=str(storage),
                             checkpoint_config=CheckpointConfig(num_to_keep=2),
                             failure_config=FailureConfig(max_failures=cfg.train.max_failures)))
    result = trainer.fit()
    if result.error:
        raise result.error
    evaluation = json.loads((out / "eval.json").read_text()) if (out / "eval.json").exists() else {}
    with mlflow_run(cfg, out, "stage1", run_id=run_id):
        if evaluation:
            for who in ("planner", "chance"):
                mlflow.log_metrics({f"eval.{who}.{k}": v for k, v in evaluation[who].items()})
            mlflow.log_artifact(str(out / "eval.json"))
    return evaluation


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="tiny", help="preset name or YAML path")
    parser.add_argument("--dataset", type=Path, required=True, help="jobs/annotate.py output")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--base", help="PaliGemma checkpoint to start from (default: planner.pretrained)")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    cfg = load_config(args.config, args.overrides)
    result = stage1(cfg, args.dataset, args.out, args.base)
    if result:
        p, c = result["planner"], result["chance"]
        print(f"Stage I held-out plans ({p['windows']} windows): planner " + ", ".join(f"{k} {v:.3f}" for k, v in p.items()
              if k != "windows") + "; chance " + ", ".join(f"{k} {v:.3f}" for k, v in c.items() if k != "windows"))
    print(f"planner: {args.out / 'planner'}")
    return result


if __name__ == "__main__":
    main()
