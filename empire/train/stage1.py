"""Stage I, Learn to Plan, as a task of the training engine (empire.train.engine).

Its own parts only: the window columns it reads, the planner and its parameter groups, the
processor's batch, L_plan (empire.models.planner), the held-out plans decoded every
`stage1.eval_every_steps` and at the end (eval.json, against a chance baseline), and the
planner bundle (docs/CHECKPOINTS.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from empire.config import config_to_dict
from empire.data.augment import augment_rows, reads_depth
from empire.data.schema import load_windows
from empire.data.synthetic import plan_catalogue
from empire.eval.plans import chance_plans, plan_scores
from empire.models.card import write_card
from empire.models.planner import Planner
from empire.storage import Store, as_store
from empire.train.engine import Task, WorkerContext, parameter_groups

TRAIN_COLUMNS = ["window_id", "split", "image_jpeg", "fov", "depth_features", "depth_shape", "caption", "plan"]
VIEW_COLUMNS = ["intrinsics", "states", "valid"]  # what the view augmentation's camera reads (the wrists stay in view)


def train_columns(cfg) -> list[str]:
    """The columns a training row needs: the view augmentation adds its camera's."""
    return TRAIN_COLUMNS + (VIEW_COLUMNS if cfg.stage1.augment.enabled else [])


def split_files(dataset: Store, splits) -> list[str]:
    """The window files of `splits`, as paths on the dataset's filesystem (`dataset.fs`)."""
    return [dataset.path(f) for s in splits for f in dataset.list(f"windows/{s}", ".parquet")]


def held_out_rows(dataset: Store, cfg, limit: int | None = None) -> list[dict]:
    """The held-out windows (`data.test_splits`) in window-id order, the first `limit` of them:
    the same windows whatever the dataset's part layout. Only the rows kept are held decoded."""
    splits = [s for s in cfg.data.test_splits if dataset.is_dir(f"windows/{s}")]
    keep = None
    if limit:
        ids = sorted(r["window_id"] for s in splits for r in load_windows(dataset, split=s, columns=["window_id"]))
        keep = set(ids[:limit])
    rows = [r for s in splits for r in load_windows(dataset, split=s, columns=TRAIN_COLUMNS)
            if keep is None or r["window_id"] in keep]
    return sorted(rows, key=lambda r: r["window_id"])


def target_lengths(files: list[str], base: str, limit: int, fs=None) -> dict:
    """Token counts of the training plan targets: how many exceed generation's `limit` (96)
    and would be cut if targets were cut there (they are not: docs/PLANNER.md)."""
    import numpy as np
    import pyarrow.parquet as pq
    from transformers import AutoTokenizer

    from empire.storage import is_uri, local_copy

    tokenizer = AutoTokenizer.from_pretrained(local_copy(base) if is_uri(base) else base)
    plans = [p for f in files for p in pq.read_table(f, columns=["plan"], filesystem=fs).column("plan").to_pylist() if p]
    n = np.array([len(ids) for ids in tokenizer(plans, add_special_tokens=False)["input_ids"]]) if plans else np.zeros(0)
    return {"plans": len(plans), "generation_limit": limit, "over_limit": int((n > limit).sum()),
            "mean_tokens": float(n.mean()) if n.size else 0.0, "max_tokens": int(n.max()) if n.size else 0}


def is_synthetic(dataset: Store) -> bool:
    """Whether the windows come from the synthetic generator (its plans form a known catalogue)."""
    if not dataset.is_file("manifest.json"):
        return False
    meta = dataset.read_json("manifest.json")
    if "data_root" not in meta and meta.get("dataset"):  # an annotated dataset: look at its source
        return is_synthetic(Store(meta["dataset"]))
    root = meta.get("data_root")
    return bool(root) and Store(root).is_file("synthetic.json")


def score_plans(predicted: list[str], rows: list[dict], dataset: Store, cfg) -> dict:
    """Decoded held-out plans against the ground truth, beside the chance baseline (each window
    gets a random training plan); template and slot accuracy where the data are synthetic."""

    truth = [r["plan"] for r in rows]
    catalogue = None
    if is_synthetic(dataset):
        catalogue = plan_catalogue()
    train_plans = [r["plan"] for s in cfg.data.train_splits if dataset.is_dir(f"windows/{s}")
                   for r in load_windows(dataset, split=s, columns=["plan"])]
    return {"planner": plan_scores(predicted, truth, catalogue),
            "chance": plan_scores(chance_plans(train_plans, len(truth), cfg.train.seed), truth, catalogue),
            "measures": "exact match; word-level similarity; on synthetic data, template = a valid plan of the "
                        "right task and slots = share of the variant's slots right",
            "examples": [{"window_id": r["window_id"], "predicted": p, "truth": t}
                         for r, p, t in list(zip(rows, predicted, truth))[:8]]}


class Stage1Task(Task):
    name = "stage1"

    def __init__(self, cfg, out: Path, dataset: Store | Path | str, base: str, statistics: dict,
                 eval_rows: list[dict], provenance: dict | None = None):
        super().__init__(cfg, out)
        self.dataset, self.base, self.statistics, self.eval_rows = as_store(dataset), base, statistics, eval_rows
        self.provenance = provenance or {}

    def bundle_path(self) -> Path:
        return self.out / "planner"

    def bundle_meta(self) -> Path:
        return self.bundle_path() / "planner.json"

    def finished(self) -> bool:
        return (self.bundle_path() / "planner.json").exists() and (self.out / "eval.json").exists()

    def train_tables(self):
        import pyarrow.parquet as pq

        for file in split_files(self.dataset, self.cfg.data.train_splits):
            yield pq.read_table(file, columns=train_columns(self.cfg), filesystem=self.dataset.fs)

    def build(self, ctx: WorkerContext):
        planner, self.processor = Planner.from_base(self.base, self.cfg.planner, dtype=ctx.dtype)
        self.processor.rng.seed(self.cfg.train.seed + ctx.rank)  # each worker its own template draws
        if ctx.on_gpu and self.cfg.train.activation_checkpointing:
            planner.enable_activation_checkpointing()
        stage = self.stage
        groups = parameter_groups(list(planner.named_parameters()), stage.lr, self.cfg.train.weight_decay,
                                  stage.no_decay_1d, {"depth_mapper.": stage.adapter_lr, "fov_encoder.": stage.adapter_lr})
        self.device = ctx.device
        self.rng = np.random.default_rng(self.cfg.train.seed + 1 + ctx.rank)  # each worker its own cameras
        self.view_depth = None  # the depth encoder of the augmented views (their cached features are the stored view's)
        if stage.augment.enabled and reads_depth(self.cfg):
            from empire.depth import DepthFeatureEncoder

            self.view_depth = DepthFeatureEncoder(self.cfg.planner.depth_encoder, self.cfg.planner.depth_grid,
                                                  self.cfg.planner.depth_layer, device=ctx.device,
                                                  argument="planner.depth_encoder")
        return planner, groups

    def batch(self, rows: list[dict], ctx: WorkerContext, train: bool = True) -> dict:
        if train and self.stage.augment.enabled:  # a virtual camera per window (the public code's Stage I too)
            rows = augment_rows(rows, self.stage.augment, self.rng, self.view_depth, reads_depth(self.cfg))
        return {k: v.to(ctx.device) for k, v in self.processor(rows, randomize=train).items()}

    def loss(self, engine, batch: dict):
        return engine(**batch), {}

    def decode(self, engine, rows: list[dict]) -> list[str]:
        # Every rank decodes the same rows in step (under ZeRO-3 each forward needs all ranks).
        text = []
        for start in range(0, len(rows), 16):
            batch = {k: v.to(self.device) for k, v in self.processor(rows[start:start + 16], with_plans=False).items()}
            text += engine.module.generate(batch, self.processor, keep_hidden=False).text
        return text

    def evaluate(self, engine, ctx: WorkerContext, step: int) -> dict[str, float]:
        if not self.eval_rows:
            return {}
        predicted = self.decode(engine, self.eval_rows)
        if ctx.rank != 0:
            return {}
        import mlflow

        truth = [r["plan"] for r in self.eval_rows]
        mlflow.log_text("\n\n".join(f"## {r['window_id']}\ncaption: {r['caption']}\npredicted: {p}\ntruth:     {t}"
                                    for r, p, t in zip(self.eval_rows, predicted, truth)), f"plans/step-{step:07d}.md")
        return plan_scores(predicted, truth)

    def export(self, module, out: Path) -> None:
        module.save_pretrained(out, self.processor, self.statistics, config_to_dict(self.cfg),
                               {"stage": "stage1", "base": self.base, "dataset": self.dataset.uri,
                                "provenance": self.provenance})

    def finish(self, engine, ctx: WorkerContext) -> None:
        # The held-out evaluation runs here, on the workers' devices, not on the driver.
        rows = held_out_rows(self.dataset, self.cfg, self.stage.final_eval_windows or None)
        predicted = self.decode(engine, rows) if rows else []
        if ctx.rank == 0:  # written even when there is nothing held out: it also marks the run finished
            result = score_plans(predicted, rows, self.dataset, self.cfg) if rows else {}
            (self.out / "eval.json").write_text(json.dumps(result, indent=2))
            write_card(self.bundle_path(), result)  # the bundle's README.md with its held-out numbers

