"""Stage II, Learn to Act, as a task of the training engine (empire.train.engine).

The actor p_theta(A | H_plan, s_0) learns flow matching on the training windows, conditioned on
the frozen Stage-I planner's plan-span hidden states (paper, Stage II):

- the plan is the planner's own prediction from the plan cache (`stage2.plan_source=predicted`,
  the paper's default) or the annotated plan (`annotated`, the paper's ground-truth-plan row);
- H_plan is the cached one where the cache holds it, else the frozen planner re-encodes
  prefix + plan on each worker (H = M_phi(Z, P^), eval mode, no gradient, outside DeepSpeed);
- the training details of the public code, each a config field (docs/STAGE2.md): repeated
  (tau, eps) draws per window sharing one plan encoding, the per-component loss, the state
  token's mask, state masking, the hand-swapping flip, the action representation.

Its parts: the joined window + plan rows, the batch (representation, normalisation, masks,
condition), L_act, the held-out flow loss, the actor bundle and eval.json (K-sample MPJPE on
held-out windows beside the constant pose and the null condition).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from torch import nn

from empire.config import config_to_dict
from empire.hands.representation import mirror_states, representation
from empire.hands.state import load_two_hands
from empire.train.engine import Task, WorkerContext, parameter_groups

WINDOW_COLUMNS = ["window_id", "split", "task", "image_jpeg", "fov", "depth_features", "depth_shape", "caption",
                  "plan", "states", "valid"]
EVAL_COLUMNS = WINDOW_COLUMNS + ["joints"]
# Plan-cache columns as they appear in a joined row (the window's own `plan` is the annotated one).
PLAN_FIELDS = {"plan": "predicted_plan", "token_ids": "plan_token_ids", "hidden": "hidden", "hidden_dim": "hidden_dim"}


# --------------------------------------------------------------------------- windows joined with plans
def shard_pairs(dataset: Path, plans: Path | None, splits) -> list[dict]:
    """Each window shard with the plan-cache shard the plan cache wrote for it (same split and
    name; docs/PLAN_CACHE.md), or None when there is no cache (annotated plans)."""
    pairs = []
    for split in splits:
        for windows in sorted((dataset / "windows" / split).glob("*.parquet")):
            plan_file = plans / "plans" / split / windows.name if plans else None
            pairs.append({"windows": str(windows),
                          "plans": str(plan_file) if plan_file is not None and plan_file.exists() else ""})
    return pairs


def join_shard(windows: str, plans: str, columns: list[str], with_hidden: bool) -> pa.Table:
    """One window shard joined with its plans on window_id (inner: windows without a plan are
    left out; `plan_coverage` counts and names them before training)."""
    table = pq.read_table(windows, columns=columns)
    if not plans:
        return table
    plan_columns = [c for c in PLAN_FIELDS if with_hidden or c not in ("hidden", "hidden_dim")]
    cached = pq.read_table(plans, columns=["window_id", *[c for c in plan_columns if c != "window_id"]])
    index = {w: i for i, w in enumerate(cached.column("window_id").to_pylist())}
    rows = [i for i, w in enumerate(table.column("window_id").to_pylist()) if w in index]
    take = pa.array([index[w] for w in table.column("window_id").take(pa.array(rows, pa.int64())).to_pylist()],
                    pa.int64())
    joined = table.take(pa.array(rows, pa.int64()))
    for name in plan_columns:
        if name != "window_id":
            joined = joined.append_column(PLAN_FIELDS[name], cached.column(name).take(take))
    return joined


def join_batch(batch: dict, columns: list[str], with_hidden: bool) -> pa.Table:
    """Ray Data map: a batch of shard pairs -> their joined rows."""
    return pa.concat_tables([join_shard(str(w), str(p), columns, with_hidden)
                             for w, p in zip(batch["windows"], batch["plans"])])


def joined_rows(pairs: list[dict], columns: list[str], with_hidden: bool, limit: int | None = None) -> list[dict]:
    """Decoded joined rows of some shard pairs, in order (the driver's held-out windows)."""
    from empire.data.schema import decode_row

    rows: list[dict] = []
    for pair in pairs:
        rows += [decode_row(r) for r in join_shard(pair["windows"], pair["plans"], columns, with_hidden).to_pylist()]
        if limit and len(rows) >= limit:
            return rows[:limit]
    return rows


def plan_coverage(pairs: list[dict]) -> dict:
    """Windows with and without a cached plan, by id (read from the window_id columns only)."""
    total, missing = 0, []
    for pair in pairs:
        ids = pq.read_table(pair["windows"], columns=["window_id"]).column("window_id").to_pylist()
        total += len(ids)
        have = set(pq.read_table(pair["plans"], columns=["window_id"]).column("window_id").to_pylist()) \
            if pair["plans"] else set()
        missing += [w for w in ids if w not in have]
    return {"windows": total, "with_plan": total - len(missing), "share": (total - len(missing)) / max(total, 1),
            "missing": missing}


def statistics_batches(pairs: list[dict], batch_rows: int = 1024):
    """(states (N, 61, 2, 51), valid (N, 61, 2)) of the training windows, streamed shard by shard."""
    for pair in pairs:
        file = pq.ParquetFile(pair["windows"])
        for batch in file.iter_batches(batch_size=batch_rows, columns=["states", "valid"]):
            states = np.stack([np.asarray(v, np.float32) for v in batch.column("states").to_pylist()])
            valid = np.stack([np.asarray(v, bool) for v in batch.column("valid").to_pylist()])
            yield states.reshape(len(states), 61, 2, 51), valid.reshape(len(valid), 61, 2)


# --------------------------------------------------------------------------- the flip
_SIDES = re.compile(r"\b(left|right|Left|Right|LEFT|RIGHT)\b")
_SWAP = {"left": "right", "right": "left", "Left": "Right", "Right": "Left", "LEFT": "RIGHT", "RIGHT": "LEFT"}


def swap_sides(text: str) -> str:
    """"left" <-> "right" as whole words, case kept ("upright", "leftover" untouched)."""
    return _SIDES.sub(lambda m: _SWAP[m.group(1)], text)


def flip_row(row: dict) -> dict:
    """The horizontally mirrored window: image, depth-token grid, left/right words in caption
    and plans, and the states mirrored with the hands swapped (empire.hands.representation).
    The public code swaps the words of the instruction only; the plan names hands too."""
    from empire.data.build import decode_jpeg

    out = dict(row)
    image = decode_jpeg(row["image_jpeg"]) if isinstance(row["image_jpeg"], (bytes, bytearray)) else row["image_jpeg"]
    out["image_jpeg"] = np.ascontiguousarray(np.asarray(image)[:, ::-1])
    depth = np.asarray(row["depth_features"])
    grid = int(round(np.sqrt(depth.shape[0])))
    if grid * grid != depth.shape[0]:
        raise ValueError(f"window {row['window_id']}: {depth.shape[0]} depth tokens are not a square grid to flip")
    out["depth_features"] = depth.reshape(grid, grid, -1)[:, ::-1].reshape(depth.shape).copy()
    out["caption"] = swap_sides(row["caption"])
    out["plan"] = swap_sides(row["plan"])
    if "predicted_plan" in row:
        out["predicted_plan"] = swap_sides(row["predicted_plan"])
        out["plan_token_ids"] = None  # re-tokenised from the mirrored text
    out["states"], out["valid"] = mirror_states(row["states"], row["valid"])
    out["flipped"] = True
    return out


# --------------------------------------------------------------------------- the task
class ActorLoss(nn.Module):
    """What DeepSpeed trains: the actor, with L_act as its forward (inputs cast to its dtype)."""

    def __init__(self, actor):
        super().__init__()
        self.actor = actor

    def forward(self, actions, mask, state, state_mask, plan_hidden, plan_mask, **options):
        dtype = self.actor.out.weight.dtype
        cast = [x.to(dtype) for x in (actions, mask, state, state_mask, plan_hidden)]
        for key in ("tau", "eps"):
            if options.get(key) is not None:
                options[key] = options[key].to(dtype)
        return self.actor.loss(cast[0], cast[1], cast[2], cast[3], cast[4], plan_mask, **options)


class Stage2Task(Task):
    name = "stage2"

    def __init__(self, cfg, out: Path, planner_bundle: str, fingerprint: str, statistics: dict,
                 cached_hidden: bool, held_out: list[dict], mano_dir: str | None, plan_dim: int):
        super().__init__(cfg, out)
        self.planner_bundle, self.fingerprint, self.statistics = planner_bundle, fingerprint, statistics
        self.cached_hidden, self.held_out = cached_hidden, held_out  # held-out shard pairs, read on the workers
        self.mano_dir, self.plan_dim = mano_dir, plan_dim
        self.eval_rows: list[dict] = []
        self.final_rows: list[dict] = []

    def bundle_path(self) -> Path:
        return self.out / "actor"

    def finished(self) -> bool:
        return (self.bundle_path() / "actor.json").exists() and (self.out / "eval.json").exists()

    # ---- worker side
    def build(self, ctx: WorkerContext):
        from empire.models.actor import Actor, Normaliser

        self.device = ctx.device
        self.normaliser = Normaliser(self.statistics)
        self.representation = representation(self.cfg.actor.representation)
        self.rng = np.random.default_rng(self.cfg.train.seed + 1 + ctx.rank)
        actor = Actor(self.cfg.actor, plan_dim=self.plan_dim)
        return ActorLoss(actor), parameter_groups(list(actor.named_parameters()), self.stage.lr,
                                                  self.cfg.train.weight_decay, no_decay_1d=False)

    def setup(self, ctx: WorkerContext, engine) -> None:
        from empire.models.planner import Planner

        self.planner, self.processor = None, None
        if not self.cached_hidden:  # the frozen planner: eval mode, no gradient, never in the optimizer
            self.planner, self.processor, _ = Planner.from_pretrained(self.planner_bundle, dtype=ctx.dtype,
                                                                      device=ctx.device)
            self.planner.requires_grad_(False)
        stage = self.stage
        limit = max(stage.eval_windows, stage.final_eval_windows) if stage.final_eval_windows else None
        rows = joined_rows(self.held_out, EVAL_COLUMNS, self.cached_hidden, limit) if self.held_out else []
        self.eval_rows = rows[:stage.eval_windows]
        self.final_rows = rows[:stage.final_eval_windows] if stage.final_eval_windows else rows

    def plan_ids(self, rows: list[dict]) -> list:
        import torch

        out = []
        for row in rows:
            if self.stage.plan_source == "predicted" and row.get("plan_token_ids") is not None:
                out.append(torch.as_tensor(np.asarray(row["plan_token_ids"], np.int64)))
            else:
                text = row["predicted_plan"] if self.stage.plan_source == "predicted" else row["plan"]
                out.append(torch.tensor(self.processor.tokenizer.encode(text, add_special_tokens=False)))
        return out

    def condition(self, rows: list[dict]):
        """H_plan (B, L, d) and its validity (B, L): cached, or re-encoded by the frozen planner."""
        import torch

        if self.cached_hidden:
            spans = [torch.from_numpy(np.asarray(r["hidden"], np.float32).reshape(-1, int(r["hidden_dim"])))
                     for r in rows]
        else:
            with torch.no_grad():
                batch = {k: v.to(self.device) for k, v in self.processor(rows, with_plans=False).items()}
                spans = [s.float() for s in self.planner.encode_plan(batch, self.plan_ids(rows))]
        length = max(1, max(len(s) for s in spans))
        hidden = torch.zeros(len(rows), length, self.plan_dim)
        mask = torch.zeros(len(rows), length, dtype=torch.bool)
        for i, s in enumerate(spans):
            hidden[i, : len(s)], mask[i, : len(s)] = s.cpu(), True
        return hidden, mask

    def batch(self, rows: list[dict], ctx: WorkerContext | None = None, train: bool = True) -> dict:
        import torch

        stage = self.stage
        if train and stage.flip_prob > 0:
            rows = [flip_row(r) if self.rng.random() < stage.flip_prob else r for r in rows]
        states = np.stack([r["states"] for r in rows])
        valid = np.stack([r["valid"] for r in rows]).astype(bool)
        state, actions = self.representation.encode(states, valid)
        d = self.representation.dim
        state_mask = np.repeat(valid[:, 0], d, axis=-1).astype(np.float32)  # (B, 2d)
        if train and stage.state_mask_prob > 0:  # the whole current state hidden (public code)
            state_mask[self.rng.random(len(rows)) < stage.state_mask_prob] = 0.0
        action_mask = np.repeat(valid[:, 1:], d, axis=-1).astype(np.float32)  # (B, 60, 2d)
        hidden, plan_mask = self.condition(rows)
        norm = self.normaliser
        batch = {"actions": norm.normalise(torch.from_numpy(actions).float(), "action"),
                 "mask": torch.from_numpy(action_mask), "state": norm.normalise(torch.from_numpy(state).float(), "state"),
                 "state_mask": torch.from_numpy(state_mask), "plan_hidden": hidden, "plan_mask": plan_mask}
        return {k: v.to(self.device) for k, v in batch.items()}

    def loss(self, engine, batch: dict):
        parts: dict[str, float] = {}
        loss = engine(**batch, repeats=self.stage.repeats, weighting=self.stage.loss_weighting, parts=parts)
        return loss, {k: v for k, v in parts.items() if v == v}  # NaN: a hand absent from the whole batch

    def fixed_draws(self, batch: dict, seed: int):
        import torch

        generator = torch.Generator().manual_seed(seed)
        n = batch["actions"].shape[0]
        eps = torch.randn(batch["actions"].shape, generator=generator).to(batch["actions"])
        tau = torch.linspace(0.05, 0.95, n).to(batch["actions"])  # the whole range of times, every time the same
        return tau, eps

    def held_out_loss(self, module, rows: list[dict], null: bool = False) -> float:
        """The flow loss on held-out windows with fixed draws (comparable across steps)."""
        import torch

        total, count = 0.0, 0
        for start in range(0, len(rows), 16):
            chunk = rows[start:start + 16]
            batch = self.batch(chunk, train=False)
            tau, eps = self.fixed_draws(batch, seed=start)
            drop = torch.full((len(chunk),), null, dtype=torch.bool, device=self.device)
            total += float(module(**batch, repeats=1, weighting=self.stage.loss_weighting, tau=tau, eps=eps,
                                  drop=drop)) * len(chunk)
            count += len(chunk)
        return total / max(count, 1)

    def evaluate(self, engine, ctx: WorkerContext, step: int) -> dict[str, float]:
        if not self.eval_rows:
            return {}
        return {"flow_loss": self.held_out_loss(engine.module, self.eval_rows),
                "flow_loss_null_condition": self.held_out_loss(engine.module, self.eval_rows, null=True)}

    def export(self, module, out: Path) -> None:
        from empire.models.actor import save_actor

        save_actor(module.actor, out, self.statistics, config_to_dict(self.cfg),
                   {"stage": "stage2", "planner": self.planner_bundle, "planner_fingerprint": self.fingerprint,
                    "plan_source": self.stage.plan_source,
                    "condition": "cached H_plan" if self.cached_hidden else "re-encoded by the frozen planner"})

    def finish(self, engine, ctx: WorkerContext) -> None:
        result = self.final_evaluation(engine.module) if self.final_rows else {}
        if ctx.rank == 0:  # written even when nothing is held out: it also marks the run finished
            (self.out / "eval.json").write_text(json.dumps(result, indent=2))

    def final_evaluation(self, module) -> dict:
        """Held-out flow loss (trained, untrained, null condition) and K-sample MPJPE."""
        import torch

        from empire.models.actor import Actor

        torch.manual_seed(self.cfg.train.seed)  # the initialisation training started from
        untrained = ActorLoss(Actor(self.cfg.actor, plan_dim=self.plan_dim)).to(self.device).eval()
        rows = self.final_rows
        result = {"windows": len(rows),
                  "flow_loss": {"untrained": self.held_out_loss(untrained, rows),
                                "trained": self.held_out_loss(module, rows),
                                "trained_null_condition": self.held_out_loss(module, rows, null=True)},
                  "representation": self.cfg.actor.representation, "plan_source": self.stage.plan_source}
        if self.mano_dir:
            result["motion"] = self.motion_scores(module.actor, rows)
        return result

    def motion_scores(self, actor, rows: list[dict]) -> dict:
        """MPJPE (mm) of K samples per held-out window against the MANO joints of the dataset's
        states: best-of-K (oracle), the medoid (deployable, no ground truth), the sample mean;
        the constant pose; and the same actor sampled with the null condition."""
        import torch

        from empire.eval.motion import aggregate, constant_pose_baseline, window_scores

        hands = load_two_hands(self.mano_dir, self.cfg.hands.num_pca_comps)
        k, sampling = self.cfg.eval.num_samples, self.cfg.eval  # the evaluation protocol's K, steps, guidance
        scores = {"plan": [], "null_condition": [], "constant_pose": []}
        generator = torch.Generator(device=self.device).manual_seed(self.cfg.train.seed)
        for start in range(0, len(rows), 16):
            chunk = rows[start:start + 16]
            batch = self.batch(chunk, train=False)
            for kind in ("plan", "null_condition"):
                z = actor.sample(batch["state"], batch["state_mask"], batch["plan_hidden"], batch["plan_mask"],
                                 num_samples=k, steps=sampling.euler_steps, cfg_scale=sampling.cfg_scale,
                                 generator=generator, null=kind == "null_condition")
                joints = self.joints(hands, z, chunk)  # (B, K, 60, 2, 21, 3)
                for row, pred in zip(chunk, joints):
                    scores[kind].append(window_scores(pred, row["joints"][1:], scored(row)))
            for row in chunk:
                still = constant_pose_baseline(row["joints"][0], len(row["joints"]) - 1)
                scores["constant_pose"].append(window_scores(still, row["joints"][1:], scored(row)))
        tasks = [r["task"] for r in rows]
        return {"k": k, "euler_steps": sampling.euler_steps, "cfg_scale": sampling.cfg_scale, "unit": "mm",
                **{kind: aggregate(s, tasks) for kind, s in scores.items()},
                "choices": "best_of_k = oracle (lowest MPJPE against ground truth); deployable = the medoid; "
                           "sample_mean = the mean error of the K samples",
                "frames": "future frames of each hand tracked then and at the observation (the constant pose "
                          "of a hand not tracked now is undefined), the same for every row"}

    def joints(self, hands, z, rows: list[dict]) -> np.ndarray:
        """Normalised samples (B, K, 60, 2d) -> 21 joints per hand (B, K, 60, 2, 21, 3), metres."""
        from empire.inference import trajectories

        s0 = np.stack([r["states"][0] for r in rows])
        v0 = np.stack([r["valid"][0] for r in rows])
        return trajectories(self.normaliser, self.representation, hands, z, s0, v0)[1]


def scored(row: dict) -> np.ndarray:
    """(60, 2) the (frame, hand) pairs eval.json scores: tracked in that frame and at the observation."""
    return row["valid"][1:] & row["valid"][:1]


