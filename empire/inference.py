"""Plan then act, in one place (paper, Deployment: Plan Then Act).

    plan, H_plan = Planner(Z)                 greedy, at most 96 tokens, H_plan kept in the same pass
    A^(1..K)     = Actor(H_plan, s_0)          K samples sharing the one plan encoding
    joints       = MANO(A)                     21 joints per hand per frame, camera frame of the observation

`PlanThenAct` loads a planner bundle, an actor bundle (refused when it was trained against
another planner), the MANO model and, for observations without precomputed depth features, the
depth encoder. It maps a batch of observations in the window-row format (docs/DATA_SCHEMA.md:
`image_jpeg` (JPEG bytes or an RGB array), `fov`, `caption`, optionally `depth_features`, and
the current state `states[0]` with `valid[0]`, or `state` (2, 51) with `state_valid` (2,)) to a
`Forecast`: the plans, H_plan, K trajectories as MANO states and joints, the deployable choice
(the medoid: no ground truth) and the seconds spent in each stage. The current hands may also
be given as 21 joints per hand (`state_joints` (2, 21, 3) with `state_valid`), fitted to MANO.

It is two halves, each usable alone: `Planning` (depth features, then the plan and H_plan, or
the caption-only baseline's prefix states) and `Acting` (K samples from H and s_0, MANO
joints, the medoid); the Serve deployments run one each (serve/app.py). `PlanDecoder`, the
batched planner decoding, is also the plan cache's; the device/dtype rule is `empire.device`.
"""

from __future__ import annotations

import json
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from empire.config import HandsConfig
from empire.config.loader import build_dataclass
from empire.depth import DepthFeatureEncoder
from empire.device import device_and_dtype
from empire.eval.motion import medoid
from empire.hands.fit import HandFitter, states_from_joints
from empire.hands.mano import load_mano
from empire.hands.state import load_two_hands, state_to_joints
from empire.images import as_rgb
from empire.layout import STATE_DIM, WINDOW_FRAMES
from empire.models.actor import load_actor
from empire.models.actor_processor import ActorProcessor
from empire.models.bundle import planner_fingerprint
from empire.models.planner import Planner, PlanOutput
from empire.storage import local_copy


class BundleMismatch(ValueError):
    """An actor bundle trained against another planner than the one given."""


@dataclass
class Forecast:
    plans: list[str]
    closed: list[bool]
    hidden: list[torch.Tensor]  # H_plan per window, (len, d)
    states: np.ndarray  # (B, K, 60, 2, 51) MANO states
    joints: np.ndarray  # (B, K, 60, 2, 21, 3) metres, camera frame of the observation
    deployable: np.ndarray  # (B,) the sample index to deploy (medoid of the K)
    seconds: dict[str, float] = field(default_factory=dict)  # per stage, for the whole batch
    # Other samplers on the same plans, depth features and seeds (`also` of PlanThenAct.__call__):
    # name -> (joints (B, K, 60, 2, 21, 3), deployable (B,), seconds of its actor and joints).
    also: dict[str, tuple[np.ndarray, np.ndarray, float]] = field(default_factory=dict)
    # The current hands the actor started from: `Acting.current_state`'s (s_0 (B, 2, 51), valid (B, 2)).
    state: tuple[np.ndarray, np.ndarray] | None = None


class PlanDecoder:
    """The frozen planner's batched greedy decoding (the plan cache, evaluation and serving)."""

    def __init__(self, planner: Planner, processor, device: torch.device):
        self.planner, self.processor, self.device = planner, processor, device

    @classmethod
    def load(cls, bundle: str | Path, device: str | torch.device | None = None, bf16: bool = True) -> PlanDecoder:
        device, dtype = device_and_dtype(device, bf16)
        planner, processor, _ = Planner.from_pretrained(bundle, dtype=dtype, device=device)
        return cls(planner, processor, device)

    @torch.no_grad()
    def __call__(self, rows: list[dict], keep_hidden: bool = True, max_new_tokens: int | None = None) -> PlanOutput:
        """Greedy plans (and H_plan, kept in the same pass) of a batch in one `generate` call."""
        batch = {k: v.to(self.device) for k, v in self.processor(rows, with_plans=False).items()}
        return self.planner.generate(batch, self.processor, max_new_tokens=max_new_tokens, keep_hidden=keep_hidden)

    @torch.no_grad()
    def prefix(self, rows: list[dict]) -> PlanOutput:
        """No plan: the prefix's hidden states (the caption-only baseline's condition)."""
        batch = {k: v.to(self.device) for k, v in self.processor(rows, with_plans=False).items()}
        hidden = self.planner.encode_prefix(batch)
        return PlanOutput([""] * len(rows), [torch.zeros(0, dtype=torch.long)] * len(rows), hidden, [False] * len(rows))


def add_depth_features(rows: list[dict], encoder) -> list[dict]:
    """Rows without `depth_features` get them from the depth encoder (one image at a time: the
    observations of a batch may differ in size)."""
    missing = [i for i, r in enumerate(rows) if r.get("depth_features") is None]
    if not missing:
        return rows
    if encoder is None:
        raise ValueError(f"observation {rows[missing[0]].get('window_id', missing[0])} has no depth features and "
                         f"no depth encoder was loaded (PlanThenAct.load(..., depth_model=...))")
    rows = [dict(r) for r in rows]
    for i in missing:
        rows[i]["depth_features"] = encoder(as_rgb(rows[i]["image_jpeg"])[None])[0]
    return rows


def window_seed(seed: int, window_id: str) -> int:
    """A window's own sampling seed: the same wherever and with whatever it is batched."""
    return (zlib.crc32(str(window_id).encode()) + 1000003 * int(seed)) % (2**31)


def initial_noise(seeds: list[int], k: int, shape: tuple[int, int], device: torch.device) -> torch.Tensor:
    """The sampler's starting noise (B * K, T, D): each window's K draws from its own seed, so a
    window's trajectories do not depend on what it is batched with (the served and the batch
    paths give the same answer for the same seed)."""
    out = []
    for seed in seeds:
        generator = torch.Generator(device=device).manual_seed(int(seed))
        out.append(torch.randn((k, *shape), generator=generator, device=device))
    return torch.cat(out)


class Planning:
    """The first half: observations -> the condition (plan text and H_plan, or for the
    caption-only baseline the prefix's hidden states). The Serve Planner deployment runs this."""

    def __init__(self, decoder: PlanDecoder, depth_encoder=None, condition: str = "plan"):
        self.decoder, self.depth_encoder, self.condition = decoder, depth_encoder, condition

    def depth(self, rows: list[dict]) -> list[dict]:
        return add_depth_features(rows, self.depth_encoder)

    def __call__(self, rows: list[dict]) -> PlanOutput:
        return self.decoder.prefix(rows) if self.condition == "prefix" else self.decoder(rows)


class Acting:
    """The second half: the condition and the current state -> K trajectories per window, as
    MANO states and joints, and the deployable choice. The Serve Actor deployment runs this."""

    def __init__(self, actor, normaliser, hands, device: torch.device, fitter=None):
        self.actor, self.normaliser, self.hands, self.device, self.fitter = actor, normaliser, hands, device, fitter
        # The one path from rows to the actor's tensors, shared with Stage II's training batch.
        self.inputs = ActorProcessor(actor.cfg.representation, normaliser, depth=bool(actor.depth_dim))
        self.representation = self.inputs.representation

    def current_state(self, rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
        """(B, 2, 51) s_0 and (B, 2) its validity: `state`/`state_valid`, `states[0]`/`valid[0]`,
        or `state_joints` (2, 21, 3) with `state_valid`, fitted to MANO here."""
        joints = [i for i, r in enumerate(rows) if "state" not in r and "states" not in r]
        state = np.zeros((len(rows), 2, STATE_DIM))
        valid = np.stack([np.asarray(r["state_valid"] if "state_valid" in r else r["valid"][0], bool) for r in rows])
        for i, r in enumerate(rows):
            if i not in joints:
                state[i] = np.asarray(r["state"] if "state" in r else r["states"][0], np.float64)
        if joints:
            if self.fitter is None:
                raise ValueError("observations give the current hands as joints, but no MANO fitter was loaded")

            fitted, _ = states_from_joints(self.fitter, np.stack([rows[i]["state_joints"] for i in joints]),
                                           valid[joints])
            state[joints] = fitted
        return state, valid

    @torch.no_grad()
    def act(self, rows: list[dict], hidden: list[torch.Tensor], k: int = 8, steps: int | None = None,
            cfg_scale: float | None = None, seeds: list[int] | None = None, null: bool = False,
            state: tuple[np.ndarray, np.ndarray] | None = None, leak_future_mask: bool = False) -> torch.Tensor:
        """K normalised trajectories per window (B, K, 60, 2d) from H and s_0 (seeds: one per window).
        The actor's action mask is all ones (nothing known of the future), or with
        `leak_future_mask` the rows' own future validity, as the public evaluation gives it: a
        leak of the ground truth, off by default (docs/EVALUATION.md)."""
        s0, state_valid = state if state is not None else self.current_state(rows)
        future = None
        if leak_future_mask:
            if not all("valid" in r and np.shape(r["valid"]) == (WINDOW_FRAMES, 2) for r in rows):
                raise ValueError(f"eval.leak_future_mask needs each row's ground-truth validity `valid` "
                                 f"({WINDOW_FRAMES}, 2); an observation without its future has none")
            future = self.inputs.future_mask(np.stack([r["valid"] for r in rows])).to(self.device)
        z_state, mask = (t.to(self.device) for t in self.inputs.state(s0, state_valid))
        plan, plan_mask = (t.to(self.device) for t in self.inputs.condition(hidden, self.actor.plan_dim))
        depth = self.inputs.depth(rows)  # the depth cross-attention ablation reads the features directly
        depth = None if depth is None else depth.to(self.device)
        noise = None
        if seeds is not None:
            noise = initial_noise(seeds, k, (self.actor.horizon, self.actor.action_dim), self.device)
        return self.actor.sample(z_state, mask, plan, plan_mask, num_samples=k, steps=steps, cfg_scale=cfg_scale,
                                 null=null, depth=depth, noise=noise, mask=future)

    @torch.no_grad()
    def current_joints(self, state: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """`current_state`'s (s_0, valid) -> (B, 2, 21, 3) joints of the current hands, zeros for a
        hand not given (its zero state would otherwise draw MANO's template)."""
        s0, valid = state
        joints = state_to_joints(self.hands, torch.from_numpy(np.asarray(s0)).float()).numpy()
        joints[~np.asarray(valid, bool)] = 0.0
        return joints

    def __call__(self, rows: list[dict], hidden: list[torch.Tensor], k: int = 8, steps: int | None = None,
                 cfg_scale: float | None = None, seeds: list[int] | None = None, lap=None, null: bool = False,
                 leak_future_mask: bool = False, state: tuple[np.ndarray, np.ndarray] | None = None):
        """-> (states (B, K, 60, 2, 51), joints (B, K, 60, 2, 21, 3), deployable (B,)); `null`: the
        actor sampled with the null condition instead of H (Stage II's held-out comparison);
        `state`: `current_state(rows)` when the caller has it already (a fit of given joints is
        not repeated)."""
        state = state if state is not None else self.current_state(rows)
        samples = self.act(rows, hidden, k, steps, cfg_scale, seeds, null=null, state=state,
                           leak_future_mask=leak_future_mask)
        if lap:
            lap("actor")
        states, joints = self.inputs.trajectories(samples, *state, self.hands)
        return states, joints, np.array([medoid(j) for j in joints])


class PlanThenAct:
    def __init__(self, planning: Planning, acting: Acting, info: dict | None = None):
        self.planning, self.acting = planning, acting
        self.decoder, self.planner, self.device = planning.decoder, planning.decoder.planner, planning.decoder.device
        self.actor, self.condition = acting.actor, planning.condition
        self.info = info or {}

    @classmethod
    def load(cls, planner_bundle: str | Path, actor_bundle: str | Path, mano_dir: str | Path,
             depth_model: str | None = None, device: str | torch.device | None = None, bf16: bool = True) -> PlanThenAct:
        planning, meta = load_planning(planner_bundle, actor_bundle, depth_model, device, bf16)
        acting = load_acting(actor_bundle, mano_dir, planning.decoder.device)
        info = {"planner": str(planner_bundle), "planner_fingerprint": meta["fingerprint"], "actor": str(actor_bundle),
                "representation": acting.actor.cfg.representation, "mano_dir": str(mano_dir),
                "device": str(planning.decoder.device), "dtype": str(next(planning.decoder.planner.parameters()).dtype),
                "condition": planning.condition}
        return cls(planning, acting, info)

    def __call__(self, rows: list[dict], k: int = 8, steps: int | None = None, cfg_scale: float | None = None,
                 seed: int | None = 0, seeds: list[int] | None = None, leak_future_mask: bool = False,
                 also: dict[str, tuple[int, float]] | None = None) -> Forecast:
        """Plan then act on a batch; window i's noise comes from `seeds[i]` (default: seed + i).
        `also`: name -> (steps, cfg_scale) of more samplers, run on the same plans and noise
        (the evaluation's protocols, empire.eval.protocols)."""
        seconds, t = {}, time.perf_counter()

        def lap(name: str) -> None:
            nonlocal t
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            now = time.perf_counter()
            seconds[name] = seconds.get(name, 0.0) + now - t
            t = now

        rows = list(rows)
        lap("preprocess")
        rows = self.planning.depth(rows)
        lap("depth")
        plans = self.planning(rows)
        lap("plan")  # for the caption-only baseline: the prefix encoding
        if seeds is None and seed is not None:
            seeds = [seed + i for i in range(len(rows))]
        state = self.acting.current_state(rows)
        states, joints, deployable = self.acting(rows, plans.hidden, k, steps, cfg_scale, seeds, lap,
                                                 leak_future_mask=leak_future_mask, state=state)
        lap("joints")
        others = {}
        for name, (other_steps, other_cfg) in (also or {}).items():
            started = time.perf_counter()
            _, other, choice = self.acting(rows, plans.hidden, k, other_steps, other_cfg, seeds,
                                           leak_future_mask=leak_future_mask, state=state)
            others[name] = (other, choice, time.perf_counter() - started)
        return Forecast(plans.text, plans.closed, plans.hidden, states, joints, deployable, seconds, others, state)


def load_planning(planner_bundle: str | Path, actor_bundle: str | Path, depth_model: str | None = None,
                  device: str | torch.device | None = None, bf16: bool = True) -> tuple[Planning, dict]:
    """The planner half for an actor bundle: refused when the actor was trained against another
    planner; the condition kind (plan or prefix) is the actor's."""
    named = actor_bundle
    planner_bundle, actor_bundle = local_copy(planner_bundle), local_copy(actor_bundle)  # URIs: copied once
    meta = json.loads((actor_bundle / "actor.json").read_text()) if (actor_bundle / "actor.json").exists() else {}
    fingerprint = planner_fingerprint(planner_bundle)
    if meta.get("planner_fingerprint") not in (None, fingerprint):
        raise BundleMismatch(f"actor {named} was trained against planner {meta['planner_fingerprint']} "
                             f"({meta.get('planner')}), not {planner_bundle} ({fingerprint}); pass that planner")
    decoder = PlanDecoder.load(planner_bundle, device, bf16)
    encoder = None
    if depth_model:
        cfg = decoder.planner.cfg
        encoder = DepthFeatureEncoder(str(depth_model), cfg.depth_grid, cfg.depth_layer, decoder.device)
    return Planning(decoder, encoder, meta.get("condition_kind", "plan")), {"fingerprint": fingerprint, **meta}


def load_acting(actor_bundle: str | Path, mano_dir: str | Path, device: torch.device | str = "cpu") -> Acting:
    """The actor half: the actor bundle, the two-hand MANO and a fitter for joint-given states."""

    actor_bundle = local_copy(actor_bundle)
    actor, normaliser = load_actor(actor_bundle, device)
    meta = json.loads((actor_bundle / "actor.json").read_text())
    hands_cfg = build_dataclass(HandsConfig, meta.get("config", {}).get("hands", {}), "hands")
    fitter = HandFitter({s: load_mano(str(mano_dir), s) for s in ("left", "right")}, hands_cfg)
    return Acting(actor, normaliser, load_two_hands(str(mano_dir), hands_cfg.num_pca_comps), torch.device(device),
                  fitter)
