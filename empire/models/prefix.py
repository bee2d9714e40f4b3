"""The planner's multimodal prefix and its objective (paper, Method, Stage I).

    Z = [Z_rgb; Z_depth; Z_cap; Z_fov]                                   (prefix, fixed order)
    L_plan = - sum_i log p(P_i | Z, P_<i)                                (plan tokens only)

- `DepthMapper`: depth-encoder patch features -> one token per patch: an MLP
  (1024 -> 4608 -> 2304 at paper scale). The release scales its output by 1/sqrt(2304), as old
  transformers scaled PaliGemma's image features, because its Gemma decoder multiplied every
  input embedding by sqrt(2304). In transformers 5 the sqrt(2304) lives in the text embedding
  layer and image features enter unscaled, so the equivalent here is no scaling: depth tokens
  are treated exactly as the RGB tokens (checked against the installed PaliGemma in the tests;
  `pyproject.toml` pins transformers 5, and `check_transformers` refuses 4.x at model build).
- `FovEncoder`: (horizontal, vertical) field of view in radians -> one token.
- `prefix_lm_mask`: the prefix attends bidirectionally, plan tokens causally (prefix-LM).
- `plan_loss`: next-token cross-entropy over plan positions only.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def check_transformers(version: str | None = None) -> None:
    """The depth tokens' scale is right for transformers 5 only (module docstring); 4.x would
    multiply them by sqrt(d) inside the decoder. Refuse it by name rather than train wrongly."""
    if version is None:
        import transformers

        version = transformers.__version__
    if int(version.split(".")[0]) < 5:
        raise RuntimeError(f"transformers {version} is installed; the planner needs transformers 5 (its depth tokens "
                           f"enter unscaled, as PaliGemma's image features do there): pip install 'transformers>=5,<6'")


class DepthMapper(nn.Module):
    def __init__(self, feature_dim: int, hidden_dim: int, text_dim: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(feature_dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, text_dim))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(B, tokens, feature_dim) -> (B, tokens, text_dim)."""
        return self.mlp(features)


class FovEncoder(nn.Module):
    def __init__(self, text_dim: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(2, text_dim), nn.GELU(), nn.Linear(text_dim, text_dim))

    def forward(self, fov: torch.Tensor) -> torch.Tensor:
        """(B, 2) radians -> (B, 1, text_dim)."""
        return self.mlp(fov).unsqueeze(1)


def prefix_lm_mask(prefix_lengths: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
    """(B, 1, L, L) boolean mask, True where query i may attend to key j.

    `prefix_lengths` (B,): prefix tokens at the start of each row; `attention_mask` (B, L): 1 for
    real tokens, 0 for padding (padding on the right). Prefix queries see the whole prefix;
    every later query sees the prefix and the plan tokens up to itself.
    """
    length = attention_mask.shape[1]
    position = torch.arange(length, device=attention_mask.device)
    causal = position[None, :] <= position[:, None]  # (L, L): key j <= query i
    in_prefix = position[None, :] < prefix_lengths[:, None]  # (B, L) for keys
    allowed = causal[None] | in_prefix[:, None, :]
    allowed = allowed & attention_mask.bool()[:, None, :]
    return allowed.unsqueeze(1)


def plan_loss(logits: torch.Tensor, input_ids: torch.Tensor, plan_mask: torch.Tensor) -> torch.Tensor:
    """Mean next-token cross-entropy over positions whose *target* token is a plan token.

    `logits` (B, L, V) predict token t+1 at position t; `plan_mask` (B, L) marks plan tokens.
    """
    targets = input_ids[:, 1:]
    mask = plan_mask[:, 1:].float()
    nll = F.cross_entropy(logits[:, :-1].reshape(-1, logits.shape[-1]), targets.reshape(-1), reduction="none")
    return (nll.view_as(mask) * mask).sum() / mask.sum().clamp(min=1.0)
