"""Stage II actor: a flow-matching DiT over the future two-hand trajectory (paper, Stage II).

    Z_state = E_state([s_0 * m_0, m_0]),   Z_plan = G_psi(H_plan)
    L_act   = E || V_theta(A_tau, tau, Z_state, Z_plan) - (A* - eps) ||^2      (empire.models.flow_matching)

Architecture (the public implementation, github wangwen-banban/EMPIRE; docs/STAGE2.md): every future frame is a token
made from its noisy action concatenated with its validity mask (an MLP); the current state is
one token prepended, made from the state times its mask next to the mask, so that a hand not
tracked at the observation is a zero with "unknown" rather than a pose at the camera origin;
learned positional embeddings; causal self-attention. Each block cross-attends to the projected
plan-span hidden states Z_plan (keys and values) and is modulated by adaLN-Zero on time
embedding + masked mean of Z_plan. Condition dropout replaces the whole plan condition by a
learned null token (the null branch of classifier-free guidance).

Actions and the state are in one of the action representations of empire.hands.representation
(`actor.representation`), normalised with that representation's statistics before they reach
the actor: it sees (B, 60, 2d) futures and a (B, 2d) state, both hands' d numbers each.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch
from torch import nn

from empire.config import ActorConfig, config_to_dict
from empire.config.loader import build_dataclass
from empire.data.statistics import KINDS, NormalisationStatistics
from empire.hands.representation import Representation, representation
from empire.layout import HORIZON
from empire.models import flow_matching
from empire.models.bundle import read_bundle_meta

COMPONENT_NAMES = ("left_wrist", "left_fingers", "right_wrist", "right_fingers")
BUNDLE_FORMAT, BUNDLE_VERSION = "empire-actor", 2


def action_size(cfg: ActorConfig) -> int:
    """Both hands' numbers per frame in the configured representation (102 for absolute)."""
    return 2 * representation(cfg.representation).dim


class Normaliser:
    """z = (x - mean) / std per hand and dimension, from the statistics of one representation
    (`state` for s_0, `action` for the 60 future frames; the dataset's statistics.json for
    `absolute`, `Representation.statistics` for any)."""

    def __init__(self, statistics: NormalisationStatistics | dict):
        self.statistics = NormalisationStatistics.parse(statistics)  # a statistics.json dict: read, checked
        self.per_hand = self.statistics.dim
        self.mean = {k: torch.tensor(self.statistics.mean(k), dtype=torch.float32).reshape(-1) for k in KINDS}
        self.std = {k: torch.tensor(self.statistics.std(k), dtype=torch.float32).reshape(-1) for k in KINDS}

    def normalise(self, x: torch.Tensor, kind: str) -> torch.Tensor:
        """(..., 2, d) states or actions -> (..., 2d) normalised."""
        x = x.reshape(*x.shape[:-2], 2 * self.per_hand)
        return (x - self.mean[kind].to(x)) / self.std[kind].to(x)

    def denormalise(self, z: torch.Tensor, kind: str = "action") -> torch.Tensor:
        """(..., 2d) normalised -> (..., 2, d)."""
        x = z * self.std[kind].to(z) + self.mean[kind].to(z)
        return x.reshape(*x.shape[:-1], 2, self.per_hand)


class LearnedTokens(nn.Module):
    """`n` learned tokens (a module of its own, so that ZeRO-3 gathers them where they are used)."""

    def __init__(self, n: int, width: int, std: float = 0.02):
        super().__init__()
        self.tokens = nn.Parameter(torch.randn(1, n, width) * std)

    def forward(self, batch: int) -> torch.Tensor:
        return self.tokens.expand(batch, -1, -1)


def pad_spans(spans: list[torch.Tensor], dim: int, device: torch.device | str = "cpu"
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-window H_plan spans (L_i, dim) -> the actor's condition (B, L, dim) float32 and its
    validity (B, L); L = max(1, longest span), so a window without a plan is all padding."""
    length = max(1, max(len(h) for h in spans))
    hidden = torch.zeros(len(spans), length, dim, device=device)
    mask = torch.zeros(len(spans), length, dtype=torch.bool, device=device)
    for i, h in enumerate(spans):
        hidden[i, : len(h)], mask[i, : len(h)] = h.float(), True
    return hidden, mask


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


class Attention(nn.Module):
    """Multi-head attention on `F.scaled_dot_product_attention`: causal without a mask tensor
    (self-attention), or with a key mask broadcast over queries and heads (cross-attention).
    nn.MultiheadAttention expands masks to (B * heads, q, k) floats on every call, which costs
    more than the tiny actor's matmuls and grows with the batch of K samples."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None, key_padding: torch.Tensor | None = None
                ) -> torch.Tensor:
        b, n, w = x.shape
        causal = context is None
        context = x if causal else context
        split = lambda t: t.view(b, t.shape[1], self.heads, w // self.heads).transpose(1, 2)  # noqa: E731
        q = split(self.q(x))
        k, v = (split(t) for t in self.kv(context).chunk(2, dim=-1))
        mask = None if key_padding is None else ~key_padding[:, None, None, :]  # True = attended
        y = nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=causal)
        return self.out(y.transpose(1, 2).reshape(b, n, w))


class ActorBlock(nn.Module):
    """Causal self-attention, cross-attention to Z_plan, MLP; each adaLN-Zero modulated."""

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.self_attn = Attention(width, heads)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.cross_attn = Attention(width, heads)
        self.norm3 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width))
        # shift, scale, gate for each of the three sublayers; zero-initialised (adaLN-Zero): a
        # fresh block is the identity.
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 9 * width))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, plan: torch.Tensor, plan_padding: torch.Tensor) -> torch.Tensor:
        s1, c1, g1, s2, c2, g2, s3, c3, g3 = self.modulation(c).chunk(9, dim=-1)
        x = x + g1[:, None] * self.self_attn(_modulate(self.norm1(x), s1, c1))  # causal: [s_0; frames]
        x = x + g2[:, None] * self.cross_attn(_modulate(self.norm2(x), s2, c2), plan, plan_padding)
        return x + g3[:, None] * self.mlp(_modulate(self.norm3(x), s3, c3))


class Actor(nn.Module):
    """V_theta(A_tau, tau, Z_state, Z_plan): the velocity of the future trajectory (B, 60, 2d)."""

    def __init__(self, cfg: ActorConfig, plan_dim: int, horizon: int = HORIZON, action_dim: int | None = None,
                 depth_dim: int = 0):
        super().__init__()
        action_dim = action_dim or action_size(cfg)
        if cfg.depth_cross_attention and not depth_dim:
            raise ValueError("actor.depth_cross_attention needs the depth features' width (depth_dim)")
        self.cfg, self.horizon, self.action_dim, self.plan_dim = cfg, horizon, action_dim, plan_dim
        self.depth_dim = depth_dim if cfg.depth_cross_attention else 0
        width = cfg.width
        self.action_in = _mlp(2 * action_dim, width)  # noisy action ++ its validity mask
        self.state_in = _mlp(2 * action_dim, width)  # E_state on [s_0 * mask, mask]
        self.plan_proj = _mlp(plan_dim, width)  # G_psi
        # Table 4's depth cross-attention row: depth tokens join Z_plan as keys and values.
        self.depth_proj = _mlp(depth_dim, width) if self.depth_dim else None
        self.null_plan = LearnedTokens(1, width)  # the dropped condition
        self.position = nn.Parameter(torch.zeros(1, 1 + horizon, width))
        nn.init.normal_(self.position, std=0.02)
        self.time_in = _mlp(256, width)
        self.blocks = nn.ModuleList(ActorBlock(width, cfg.heads) for _ in range(cfg.depth))
        self.final_norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.out = nn.Linear(width, action_dim)
        for layer in (self.final_modulation[1], self.out):  # the untrained actor predicts zero velocity
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    @property
    def representation(self) -> Representation:
        return representation(self.cfg.representation)

    def loss_components(self) -> list[slice]:
        """Each hand's wrist and finger parts of the (2d,) action vector (the per-component loss),
        in the order of COMPONENT_NAMES."""
        rep, d = self.representation, self.action_dim // 2
        return [slice(h * d + part.start, h * d + part.stop) for h in range(2) for part in (rep.wrist, rep.fingers)]

    def condition(self, plan_hidden: torch.Tensor, plan_mask: torch.Tensor, drop: torch.Tensor | None = None,
                  repeats: int = 1, depth: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Z_plan (B * repeats, 1 + L, width) and its padding mask (True = padding) from H_plan
        (B, L, plan_dim) and its validity (B, L). Column 0 is the learned null token, attended
        only by rows with `drop` (or without any plan token); G_psi runs once per window and
        its tokens are repeated, repeat-major as the public code tiles them. With
        `actor.depth_cross_attention`, the projected depth tokens (B, N, depth_dim) follow the
        plan tokens (dropped with them)."""
        z = self.plan_proj(plan_hidden)
        plan_mask = plan_mask.bool()
        if self.depth_proj is not None:
            if depth is None:
                raise ValueError("this actor cross-attends to depth features: pass depth (B, N, depth_dim)")
            dz = self.depth_proj(depth.to(z.dtype))
            z = torch.cat([z, dz], dim=1)
            has_plan = plan_mask.any(1, keepdim=True)  # a row without plan tokens stays on the null token
            plan_mask = torch.cat([plan_mask, has_plan.expand(-1, dz.shape[1])], dim=1)
        z = torch.cat([self.null_plan(z.shape[0]).to(z.dtype), z], dim=1)
        if repeats > 1:
            z, plan_mask = z.repeat(repeats, 1, 1), plan_mask.repeat(repeats, 1)
        dropped = ~plan_mask.any(1) if drop is None else (drop.bool() | ~plan_mask.any(1))
        keep = torch.cat([dropped[:, None], plan_mask & ~dropped[:, None]], dim=1)  # null only where dropped
        return z, ~keep

    @staticmethod
    def null_padding(padding: torch.Tensor) -> torch.Tensor:
        """The padding under which a row of `condition`'s output sees the null token alone."""
        null = torch.ones_like(padding)
        null[:, 0] = False
        return null

    def forward(self, noisy: torch.Tensor, mask: torch.Tensor, tau: torch.Tensor, state: torch.Tensor,
                state_mask: torch.Tensor, plan: torch.Tensor, plan_padding: torch.Tensor) -> torch.Tensor:
        """noisy (B, T, D) A_tau, mask (B, T, D) validity, tau (B,), state (B, D) s_0 with its
        validity state_mask (B, D), plan (B, L, width) Z_plan with plan_padding (B, L) from
        `condition`. -> velocity (B, T, D)."""
        state_mask = state_mask.to(state.dtype)
        state_token = self.state_in(torch.cat([state * state_mask, state_mask], -1))
        tokens = torch.cat([state_token[:, None], self.action_in(torch.cat([noisy, mask.to(noisy.dtype)], -1))], 1)
        x = tokens + self.position[:, : tokens.shape[1]]
        keep = (~plan_padding).to(plan.dtype)[..., None]
        plan_mean = (plan * keep).sum(1) / keep.sum(1).clamp(min=1.0)
        c = self.time_in(timestep_embedding(tau, 256).to(x.dtype)) + plan_mean
        for block in self.blocks:
            x = block(x, c, plan, plan_padding)
        shift, scale = self.final_modulation(c).chunk(2, dim=-1)
        return self.out(_modulate(self.final_norm(x), shift, scale))[:, 1:]

    # ---- the paper's objective and sampler (the equations: empire.models.flow_matching)
    def loss(self, actions: torch.Tensor, mask: torch.Tensor, state: torch.Tensor, state_mask: torch.Tensor,
             plan_hidden: torch.Tensor, plan_mask: torch.Tensor, drop: torch.Tensor | None = None,
             generator: torch.Generator | None = None, repeats: int = 1, weighting: str = "flat",
             tau: torch.Tensor | None = None, eps: torch.Tensor | None = None, parts: dict | None = None,
             depth: torch.Tensor | None = None) -> torch.Tensor:
        """L_act on normalised futures A* (B, T, D) with validity mask (B, T, D).

        `repeats` independent (tau, eps) draws per window share its plan encoding (`condition`);
        `drop` (B * repeats,) is the condition dropout (drawn when None). `weighting`: "flat"
        or "component" (`flow_matching.masked_loss`). `tau`, `eps` fix the draws (B * repeats
        rows; the held-out loss uses fixed draws). A `parts` dict receives each component's mean
        (`COMPONENT_NAMES`), for logging.
        """
        n = actions.shape[0] * repeats
        if drop is None:
            drop = (torch.rand(n, device=actions.device, generator=generator) < self.cfg.condition_dropout) \
                if self.training else torch.zeros(n, dtype=torch.bool, device=actions.device)
        z, padding = self.condition(plan_hidden, plan_mask, drop, repeats, depth)
        tile = lambda x: x.repeat(repeats, *([1] * (x.dim() - 1)))  # noqa: E731 - repeat-major
        actions, mask, state, state_mask = map(tile, (actions, mask, state, state_mask))
        eps = torch.randn(actions.shape, device=actions.device, dtype=actions.dtype, generator=generator) \
            if eps is None else eps
        tau = flow_matching.sample_tau(n, actions.device, generator).to(actions.dtype) if tau is None else tau
        noisy = flow_matching.interpolate(actions, eps, tau)
        velocity = self(noisy, mask, tau, state, state_mask, z, padding)
        target = flow_matching.velocity_target(actions, eps)
        if parts is not None:
            parts.update(zip(COMPONENT_NAMES, flow_matching.component_means(velocity, target, mask,
                                                                           self.loss_components())))
        return flow_matching.masked_loss(velocity, target, mask,
                                         self.loss_components() if weighting == "component" else None)

    @torch.no_grad()
    def sample(self, state: torch.Tensor, state_mask: torch.Tensor, plan_hidden: torch.Tensor, plan_mask: torch.Tensor,
               num_samples: int = 1, steps: int | None = None, cfg_scale: float | None = None,
               mask: torch.Tensor | None = None, generator: torch.Generator | None = None,
               null: bool = False, depth: torch.Tensor | None = None, noise: torch.Tensor | None = None
               ) -> torch.Tensor:
        """(B, num_samples, T, D) trajectories: Euler from noise (tau = 0) to data (tau = 1).

        The plan condition is projected once and shared by every sample and step (the paper:
        one planner pass conditions all K samples). `null` samples with the dropped condition
        instead of the plan (what the actor does without a plan). `noise` (B * num_samples, T, D)
        is the starting point (default: drawn with `generator`).
        """
        steps = steps or self.cfg.euler_steps
        cfg_scale = self.cfg.cfg_scale if cfg_scale is None else cfg_scale
        b, k = state.shape[0], num_samples
        plan, padding = self.condition(plan_hidden, plan_mask, depth=depth)
        if null:
            padding = self.null_padding(padding)
        plan, padding = plan.repeat_interleave(k, 0), padding.repeat_interleave(k, 0)
        state, state_mask = state.repeat_interleave(k, 0), state_mask.repeat_interleave(k, 0)
        shape = (b * k, self.horizon, self.action_dim)
        mask = torch.ones(shape, device=state.device, dtype=state.dtype) if mask is None \
            else mask.repeat_interleave(k, 0)
        if noise is None:
            noise = torch.randn(shape, device=state.device, dtype=state.dtype, generator=generator)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise {tuple(noise.shape)} is not (B * num_samples, T, D) = {shape}")
        noise = noise.to(state)

        def velocity(x, tau):
            return self(x, mask, tau, state, state_mask, plan, padding)

        null_padding = self.null_padding(padding)

        def guided(x, tau):  # conditional and null branches in one batched call
            both = self(torch.cat([x, x]), torch.cat([mask, mask]), torch.cat([tau, tau]), torch.cat([state, state]),
                        torch.cat([state_mask, state_mask]), torch.cat([plan, plan]), torch.cat([padding, null_padding]))
            return both.chunk(2)

        x = flow_matching.euler_sample(velocity, noise, steps, cfg_scale, guided)
        return x.view(b, k, self.horizon, self.action_dim)


def save_actor(actor: Actor, out: Path | str, statistics: NormalisationStatistics | dict, config: dict | None = None,
               extra: dict | None = None) -> Path:
    """A self-contained actor bundle: weights, its architecture and representation, that
    representation's normalisation statistics, the run's config and `extra` (Stage II: the
    planner fingerprint it was trained against) (docs/CHECKPOINTS.md)."""
    from safetensors.torch import save_file

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().contiguous().cpu() for k, v in actor.state_dict().items()}, str(out / "actor.safetensors"))
    (out / "statistics.json").write_text(json.dumps(NormalisationStatistics.parse(statistics).to_json(), indent=2))
    meta = {"format": BUNDLE_FORMAT, "version": BUNDLE_VERSION, "actor": config_to_dict(actor.cfg),
            "representation": actor.cfg.representation, "plan_dim": actor.plan_dim, "depth_dim": actor.depth_dim, "horizon": actor.horizon,
            "action_dim": actor.action_dim, "config": config or {}, **(extra or {})}
    (out / "actor.json").write_text(json.dumps(meta, indent=2))
    from empire.models.card import write_card  # README.md; Stage II rewrites it with eval.json's numbers

    write_card(out)
    return out


def load_actor(path: Path | str, device: str | torch.device = "cpu") -> tuple[Actor, Normaliser]:
    """An actor bundle (a folder or a filesystem URI) -> (actor in eval mode, its normaliser).
    Needs nothing else."""
    from safetensors.torch import load_file

    from empire.storage import local_copy

    path = local_copy(path)
    meta = read_bundle_meta(path, "actor", BUNDLE_FORMAT, BUNDLE_VERSION)
    actor = Actor(build_dataclass(ActorConfig, meta["actor"], "actor"), meta["plan_dim"], meta["horizon"],
                  meta["action_dim"], meta.get("depth_dim", 0))
    actor.load_state_dict(load_file(str(path / "actor.safetensors")))
    return actor.to(device).eval(), Normaliser(json.loads((path / "statistics.json").read_text()))


def actor_parameters(actor: Actor) -> int:
    return sum(p.numel() for p in actor.parameters())
