"""Flow matching (paper, Stage II), in one place: time sampling, interpolation, target, the
loss reduction and the Euler sampler with classifier-free guidance.

    A_tau = (1 - tau) eps + tau A*,     eps ~ N(0, I), tau in [0, 1] (0 = noise, 1 = data)
    target = A* - eps                    (d A_tau / d tau)
    L_act  = E || V(A_tau, tau, ...) - (A* - eps) ||^2 over valid entries

tau is drawn as 1 - t with t ~ Beta(1.5, 1): the public code's t (t = 1 at noise) has density
proportional to sqrt(t), more weight near the noise end. Sampling integrates dA/dtau = V from
tau = 0 to 1 in `steps` Euler steps. With guidance scale s > 0 the velocity is
V_null + s (V_cond - V_null), both branches in one batched call (s = 0: the conditional alone).
"""

from __future__ import annotations

from typing import Callable

import torch


def sample_tau(batch: int, device, generator: torch.Generator | None = None) -> torch.Tensor:
    """(batch,) tau = 1 - t, t ~ Beta(1.5, 1) (inverse CDF: t = u^(1/1.5))."""
    u = torch.rand(batch, device=device, generator=generator)
    return 1.0 - u ** (1.0 / 1.5)


def interpolate(actions: torch.Tensor, eps: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """A_tau for (B, T, D) actions and noise at (B,) times."""
    tau = tau.to(actions.dtype)[:, None, None]
    return (1 - tau) * eps + tau * actions


def velocity_target(actions: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    return actions - eps


def component_means(velocity: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                    components: list[slice]) -> list[float]:
    """Each component's masked mean squared error (for logging; NaN where nothing is valid)."""
    with torch.no_grad():
        error = (velocity.float() - target.float()) ** 2 * mask.float()
        return [float(error[..., c].sum() / mask[..., c].float().sum()) if bool(mask[..., c].any()) else float("nan")
                for c in components]


def masked_loss(velocity: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                components: list[slice] | None = None) -> torch.Tensor:
    """The squared error over valid entries of (B, T, D) tensors.

    `components` None: one mean over every valid number (flat). Otherwise the public code's
    per-component mean: each component's masked mean, averaged with weights = its count of
    valid (row, frame) pairs; a number of a component of width d weighs 1/d, so a wrist number
    (width 6) weighs 7.5x a finger number (width 45).
    """
    m = mask.to(velocity.dtype)
    error = (velocity.float() - target.float()) ** 2 * m.float()
    if components is None:
        return error.sum() / m.sum().clamp(min=1.0)
    total, count = error.new_zeros(()), error.new_zeros(())
    for part in components:
        width = part.stop - part.start
        total = total + error[..., part].sum() / width
        count = count + m[..., part.start].float().sum()
    return total / count.clamp(min=1.0)


def euler_sample(velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], noise: torch.Tensor, steps: int,
                 cfg_scale: float = 0.0,
                 guided_velocity: Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]] | None = None
                 ) -> torch.Tensor:
    """Integrate from noise (tau = 0) to data (tau = 1).

    `velocity(x, tau)` is the conditional field; with cfg_scale > 0, `guided_velocity(x, tau)`
    returns (V_cond, V_null) from one batched call.
    """
    x = noise
    for i in range(steps):
        tau = torch.full((x.shape[0],), i / steps, device=x.device, dtype=x.dtype)
        if cfg_scale > 0:
            v_cond, v_null = guided_velocity(x, tau)
            v = v_null + cfg_scale * (v_cond - v_null)
        else:
            v = velocity(x, tau)
        x = x + v / steps
    return x
