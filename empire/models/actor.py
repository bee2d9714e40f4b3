"""Stage II actor: a flow-matching DiT over the future two-hand trajectory (paper, Stage II).

    Z_state = E_state(s_0),   Z_plan = G_psi(H_plan)
    A_tau   = (1 - tau) eps + tau A*,          eps ~ N(0, I), tau in [0, 1] (1 = data)
    L_act   = E || V_theta(A_tau, tau, Z_state, Z_plan) - (A* - eps) ||^2     (valid entries)

Architecture (REFERENCE.md section 3, the public implementation): every future frame is a token
made from its noisy action concatenated with its validity mask (an MLP); the current state is
one token prepended; learned positional embeddings; causal self-attention. Each block
cross-attends to the projected plan-span hidden states Z_plan (keys and values) and is
modulated by adaLN-Zero on time embedding + masked mean of Z_plan. Condition dropout replaces
the whole plan condition by a learned null token. tau is drawn as 1 - Beta(1.5, 1) (the public
code's t ~ Beta(1.5, 1) with t = 1 at noise: more weight near the noise end), and sampling
integrates the velocity with Euler steps from tau = 0 (noise) to 1.

Actions and the state are normalised (dataset statistics) before they reach the actor: it sees
(B, 60, 102) futures and a (B, 102) state, both hands' 51 numbers each (docs/DATA_SCHEMA.md).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from empire.config import ActorConfig

ACTION_DIM = 102  # 2 hands x 51 (wrist translation 3, wrist rotation 3, 15 finger joints x 3)
HORIZON = 60  # future frames at 12 fps: 5 s
BUNDLE_FORMAT, BUNDLE_VERSION = "empire-actor", 1


class Normaliser:
    """z = (x - mean) / std per hand and state dimension, from a dataset's statistics.json
    (`state` for s_0, `action` for the 60 future frames; docs/DATA_SCHEMA.md)."""

    def __init__(self, statistics: dict):
        self.statistics = statistics
        self.mean = {k: torch.tensor(np.asarray(statistics[k]["mean"]), dtype=torch.float32).reshape(-1)
                     for k in ("state", "action")}
        self.std = {k: torch.tensor(np.asarray(statistics[k]["std"]), dtype=torch.float32).reshape(-1)
                    for k in ("state", "action")}

    def normalise(self, x: torch.Tensor, kind: str) -> torch.Tensor:
        """(..., 2, 51) states or actions -> (..., 102) normalised."""
        x = x.reshape(*x.shape[:-2], ACTION_DIM)
        return (x - self.mean[kind].to(x)) / self.std[kind].to(x)

    def denormalise(self, z: torch.Tensor, kind: str = "action") -> torch.Tensor:
        """(..., 102) normalised -> (..., 2, 51)."""
        x = z * self.std[kind].to(z) + self.mean[kind].to(z)
        return x.reshape(*x.shape[:-1], 2, 51)


def _mlp(inputs: int, width: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, width), nn.SiLU(), nn.Linear(width, width))


def timestep_embedding(tau: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """(B,) flow times in [0, 1] -> (B, dim) sinusoidal features (DiT's, on 1000 tau)."""
    half = dim // 2
    frequencies = torch.exp(-math.log(max_period) * torch.arange(half, device=tau.device, dtype=torch.float32) / half)
    angles = (tau.float() * 1000.0)[:, None] * frequencies[None]
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1)


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class ActorBlock(nn.Module):
    """Causal self-attention, cross-attention to Z_plan, MLP; each adaLN-Zero modulated."""

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.self_attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.cross_attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm3 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width))
        # shift, scale, gate for each of the three sublayers; zero-initialised (adaLN-Zero): a
        # fresh block is the identity.
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 9 * width))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, plan: torch.Tensor, plan_padding: torch.Tensor,
                causal: torch.Tensor) -> torch.Tensor:
        s1, c1, g1, s2, c2, g2, s3, c3, g3 = self.modulation(c).chunk(9, dim=-1)
        h = _modulate(self.norm1(x), s1, c1)
        x = x + g1[:, None] * self.self_attn(h, h, h, attn_mask=causal, need_weights=False)[0]
        h = _modulate(self.norm2(x), s2, c2)
        x = x + g2[:, None] * self.cross_attn(h, plan, plan, key_padding_mask=plan_padding, need_weights=False)[0]
        return x + g3[:, None] * self.mlp(_modulate(self.norm3(x), s3, c3))


class Actor(nn.Module):
    """V_theta(A_tau, tau, Z_state, Z_plan): the velocity of the future trajectory (B, 60, 102)."""

    def __init__(self, cfg: ActorConfig, plan_dim: int, horizon: int = HORIZON, action_dim: int = ACTION_DIM):
        super().__init__()
        self.cfg, self.horizon, self.action_dim, self.plan_dim = cfg, horizon, action_dim, plan_dim
        width = cfg.width
        self.action_in = _mlp(2 * action_dim, width)  # noisy action ++ its validity mask
        self.state_in = _mlp(action_dim, width)  # E_state
        self.plan_proj = _mlp(plan_dim, width)  # G_psi
        self.null_plan = nn.Parameter(torch.zeros(1, 1, width))  # the dropped condition
        self.position = nn.Parameter(torch.zeros(1, 1 + horizon, width))
        nn.init.normal_(self.position, std=0.02)
        nn.init.normal_(self.null_plan, std=0.02)
        self.time_in = _mlp(256, width)
        self.blocks = nn.ModuleList(ActorBlock(width, cfg.heads) for _ in range(cfg.depth))
        self.final_norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.out = nn.Linear(width, action_dim)
        for layer in (self.final_modulation[1], self.out):  # the untrained actor predicts zero velocity
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def condition(self, plan_hidden: torch.Tensor, plan_mask: torch.Tensor,
                  drop: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Z_plan (B, L, width) and its padding mask (True = padding) from H_plan (B, L, plan_dim)
        and its validity (B, L); rows with `drop` (or without any plan token) get the null token."""
        z = self.plan_proj(plan_hidden)
        plan_mask = plan_mask.bool()
        dropped = ~plan_mask.any(1) if drop is None else (drop.bool() | ~plan_mask.any(1))
        null = self.null_plan.expand(z.shape[0], 1, -1).to(z.dtype)
        z = torch.cat([null, z], dim=1)
        keep = torch.cat([dropped[:, None], plan_mask & ~dropped[:, None]], dim=1)  # null only where dropped
        return z, ~keep

    def forward(self, noisy: torch.Tensor, mask: torch.Tensor, tau: torch.Tensor, state: torch.Tensor,
                plan: torch.Tensor, plan_padding: torch.Tensor) -> torch.Tensor:
        """noisy (B, T, D) A_tau, mask (B, T, D) validity, tau (B,), state (B, D) s_0,
        plan (B, L, width) Z_plan with plan_padding (B, L) from `condition`. -> velocity (B, T, D)."""
        tokens = torch.cat([self.state_in(state)[:, None], self.action_in(torch.cat([noisy, mask.to(noisy.dtype)], -1))], 1)
        x = tokens + self.position[:, : tokens.shape[1]]
        keep = (~plan_padding).to(plan.dtype)[..., None]
        plan_mean = (plan * keep).sum(1) / keep.sum(1).clamp(min=1.0)
        c = self.time_in(timestep_embedding(tau, 256).to(x.dtype)) + plan_mean
        length = x.shape[1]
        causal = torch.ones(length, length, dtype=torch.bool, device=x.device).triu(1)  # True = not attended
        for block in self.blocks:
            x = block(x, c, plan, plan_padding, causal)
        shift, scale = self.final_modulation(c).chunk(2, dim=-1)
        return self.out(_modulate(self.final_norm(x), shift, scale))[:, 1:]

    # ---- the paper's flow-matching objective and its sampler (one place each)
    @staticmethod
    def sample_tau(batch: int, device, generator: torch.Generator | None = None) -> torch.Tensor:
        """tau = 1 - t with t ~ Beta(1.5, 1): denser near tau = 0 (noise), as the public code."""
        u = torch.rand(batch, device=device, generator=generator)
        return 1.0 - u ** (1.0 / 1.5)  # inverse CDF of Beta(1.5, 1) is u^(1/1.5)

    def loss(self, actions: torch.Tensor, mask: torch.Tensor, state: torch.Tensor, plan_hidden: torch.Tensor,
             plan_mask: torch.Tensor, drop: torch.Tensor | None = None,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """L_act on normalised futures A* (B, T, D) with validity mask (B, T, D)."""
        b = actions.shape[0]
        eps = torch.randn(actions.shape, device=actions.device, dtype=actions.dtype, generator=generator)
        tau = self.sample_tau(b, actions.device, generator).to(actions.dtype)
        noisy = (1 - tau)[:, None, None] * eps + tau[:, None, None] * actions
        if drop is None and self.training:
            drop = torch.rand(b, device=actions.device, generator=generator) < self.cfg.condition_dropout
        plan, padding = self.condition(plan_hidden, plan_mask, drop)
        velocity = self(noisy, mask, tau, state, plan, padding)
        m = mask.to(velocity.dtype)
        return (((velocity - (actions - eps)) ** 2) * m).sum() / m.sum().clamp(min=1.0)

    @torch.no_grad()
    def sample(self, state: torch.Tensor, plan_hidden: torch.Tensor, plan_mask: torch.Tensor,
               num_samples: int = 1, steps: int | None = None, mask: torch.Tensor | None = None,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, num_samples, T, D) trajectories: Euler from noise (tau = 0) to data (tau = 1).

        The plan condition is projected once and shared by every sample and step (the paper:
        one planner pass conditions all K samples).
        """
        steps = steps or self.cfg.euler_steps
        b = state.shape[0]
        plan, padding = self.condition(plan_hidden, plan_mask)
        plan, padding = plan.repeat_interleave(num_samples, 0), padding.repeat_interleave(num_samples, 0)
        state = state.repeat_interleave(num_samples, 0)
        shape = (b * num_samples, self.horizon, self.action_dim)
        mask = torch.ones(shape, device=state.device, dtype=state.dtype) if mask is None \
            else mask.repeat_interleave(num_samples, 0)
        x = torch.randn(shape, device=state.device, dtype=state.dtype, generator=generator)
        for i in range(steps):
            tau = torch.full((shape[0],), i / steps, device=state.device, dtype=state.dtype)
            x = x + self(x, mask, tau, state, plan, padding) / steps
        return x.view(b, num_samples, self.horizon, self.action_dim)


def save_actor(actor: Actor, out: Path | str, statistics: dict, config: dict | None = None) -> Path:
    """A self-contained actor bundle: weights, its architecture, the normalisation statistics and
    the run's config (docs/CHECKPOINTS.md)."""
    from safetensors.torch import save_file

    from empire.config import config_to_dict

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().contiguous().cpu() for k, v in actor.state_dict().items()}, str(out / "actor.safetensors"))
    (out / "statistics.json").write_text(json.dumps(statistics, indent=2))
    meta = {"format": BUNDLE_FORMAT, "version": BUNDLE_VERSION, "actor": config_to_dict(actor.cfg),
            "plan_dim": actor.plan_dim, "horizon": actor.horizon, "action_dim": actor.action_dim, "config": config or {}}
    (out / "actor.json").write_text(json.dumps(meta, indent=2))
    return out


def load_actor(path: Path | str, device: str | torch.device = "cpu") -> tuple[Actor, Normaliser]:
    """An actor bundle -> (actor in eval mode, its normaliser). Needs nothing else."""
    from safetensors.torch import load_file

    from empire.config.loader import build_dataclass

    from empire.models.bundle import read_bundle_meta

    path = Path(path)
    meta = read_bundle_meta(path, "actor", BUNDLE_FORMAT, BUNDLE_VERSION)
    actor = Actor(build_dataclass(ActorConfig, meta["actor"], "actor"), meta["plan_dim"], meta["horizon"],
                  meta["action_dim"])
    actor.load_state_dict(load_file(str(path / "actor.safetensors")))
    return actor.to(device).eval(), Normaliser(json.loads((path / "statistics.json").read_text()))


def actor_parameters(actor: Actor) -> int:
    return sum(p.numel() for p in actor.parameters())
