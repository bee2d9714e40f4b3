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
(the medoid: no ground truth) and the seconds spent in each stage. `PlanDecoder`, the batched
planner decoding, is also the plan cache's; the device/dtype rule is `empire.device`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from empire.data.plan_cache import planner_fingerprint
from empire.eval.motion import medoid
from empire.hands.representation import representation
from empire.hands.state import state_to_joints
from empire.models.actor import load_actor, pad_spans
from empire.device import device_and_dtype
from empire.models.planner import Planner, PlanOutput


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


def trajectories(normaliser, rep, hands, samples: torch.Tensor, state: np.ndarray, state_valid: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Normalised actor samples (B, K, 60, 2d) -> MANO states (B, K, 60, 2, 51) and joints
    (B, K, 60, 2, 21, 3), from s_0 (B, 2, 51) with its validity (B, 2), where deltas start."""
    k = samples.shape[1]
    actions = normaliser.denormalise(samples.float().cpu()).numpy()
    states = rep.decode(np.repeat(state[:, None], k, 1), np.repeat(state_valid[:, None], k, 1), actions)
    with torch.no_grad():
        joints = state_to_joints(hands, torch.from_numpy(states).float()).numpy()
    return states, joints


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


class PlanThenAct:
    def __init__(self, decoder: PlanDecoder, actor, normaliser, hands, depth_encoder=None, info: dict | None = None,
                 condition: str = "plan"):
        self.decoder, self.planner, self.device = decoder, decoder.planner, decoder.device
        self.actor, self.normaliser, self.hands, self.depth_encoder = actor, normaliser, hands, depth_encoder
        self.representation = representation(actor.cfg.representation)
        self.info = info or {}
        self.condition = condition  # "plan" (EMPIRE) or "prefix" (the caption-only baseline: no plan)

    @classmethod
    def load(cls, planner_bundle: str | Path, actor_bundle: str | Path, mano_dir: str | Path,
             depth_model: str | None = None, device: str | torch.device | None = None, bf16: bool = True) -> PlanThenAct:
        from empire.hands.state import load_two_hands

        planner_bundle, actor_bundle = Path(planner_bundle), Path(actor_bundle)
        meta = json.loads((actor_bundle / "actor.json").read_text()) if (actor_bundle / "actor.json").exists() else {}
        fingerprint = planner_fingerprint(planner_bundle)
        if meta.get("planner_fingerprint") not in (None, fingerprint):
            raise BundleMismatch(f"actor {actor_bundle} was trained against planner {meta['planner_fingerprint']} "
                                 f"({meta.get('planner')}), not {planner_bundle} ({fingerprint}); pass that planner")
        decoder = PlanDecoder.load(planner_bundle, device, bf16)
        actor, normaliser = load_actor(actor_bundle, decoder.device)
        encoder = None
        if depth_model:
            from empire.depth import DepthFeatureEncoder

            cfg = decoder.planner.cfg
            encoder = DepthFeatureEncoder(str(depth_model), cfg.depth_grid, cfg.depth_layer, decoder.device)
        info = {"planner": str(planner_bundle), "planner_fingerprint": fingerprint, "actor": str(actor_bundle),
                "representation": actor.cfg.representation, "mano_dir": str(mano_dir), "device": str(decoder.device),
                "dtype": str(next(decoder.planner.parameters()).dtype), "condition": meta.get("condition_kind", "plan")}
        return cls(decoder, actor, normaliser, load_two_hands(str(mano_dir)), encoder, info, info["condition"])

    # ---- the stages
    def depth(self, rows: list[dict]) -> list[dict]:
        """Rows without `depth_features` get them from the depth encoder."""
        missing = [i for i, r in enumerate(rows) if r.get("depth_features") is None]
        if not missing:
            return rows
        if self.depth_encoder is None:
            raise ValueError(f"observation {rows[missing[0]].get('window_id', missing[0])} has no depth features and "
                             f"no depth encoder was loaded (PlanThenAct.load(..., depth_model=...))")
        from empire.data.build import decode_jpeg

        rows = [dict(r) for r in rows]
        for i in missing:
            image = rows[i]["image_jpeg"]
            rgb = decode_jpeg(image) if isinstance(image, (bytes, bytearray)) else np.asarray(image)
            rows[i]["depth_features"] = self.depth_encoder(rgb[None])[0]
        return rows

    def current_state(self, rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
        """(B, 2, 51) s_0 and (B, 2) its validity."""
        state = np.stack([np.asarray(r["state"] if "state" in r else r["states"][0], np.float64) for r in rows])
        valid = np.stack([np.asarray(r["state_valid"] if "state_valid" in r else r["valid"][0], bool) for r in rows])
        return state, valid

    @torch.no_grad()
    def act(self, rows: list[dict], hidden: list[torch.Tensor], k: int = 8, steps: int | None = None,
            cfg_scale: float | None = None, generator: torch.Generator | None = None, null: bool = False):
        """K normalised trajectories per window (B, K, 60, 2d) from H_plan and s_0."""
        state, state_valid = self.current_state(rows)
        d = self.representation.dim
        encoded = self.representation.from_pose(state)  # s_0 in the representation's absolute form
        z_state = self.normaliser.normalise(torch.from_numpy(encoded).float(), "state").to(self.device)
        mask = torch.from_numpy(np.repeat(state_valid, d, axis=-1).astype(np.float32)).to(self.device)
        plan, plan_mask = pad_spans(hidden, self.actor.plan_dim, self.device)
        depth = None
        if self.actor.depth_dim:  # the depth cross-attention ablation reads the features directly
            depth = torch.from_numpy(np.stack([np.asarray(r["depth_features"], np.float32) for r in rows])).to(self.device)
        return self.actor.sample(z_state, mask, plan, plan_mask, num_samples=k, steps=steps, cfg_scale=cfg_scale,
                                 generator=generator, null=null, depth=depth)

    def trajectories(self, rows: list[dict], samples: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        state, valid = self.current_state(rows)
        return trajectories(self.normaliser, self.representation, self.hands, samples, state, valid)

    def __call__(self, rows: list[dict], k: int = 8, steps: int | None = None, cfg_scale: float | None = None,
                 seed: int | None = 0) -> Forecast:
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
        rows = self.depth(rows)
        lap("depth")
        plans = self.decoder.prefix(rows) if self.condition == "prefix" else self.decoder(rows)
        lap("plan")  # for the caption-only baseline: the prefix encoding
        generator = torch.Generator(device=self.device).manual_seed(seed) if seed is not None else None
        samples = self.act(rows, plans.hidden, k, steps, cfg_scale, generator)
        lap("actor")
        states, joints = self.trajectories(rows, samples)
        deployable = np.array([medoid(j) for j in joints])
        lap("joints")
        return Forecast(plans.text, plans.closed, plans.hidden, states, joints, deployable, seconds)
