"""Tiny random-initialised depth encoders in the layouts `DepthFeatureEncoder` loads (tests, demo):
a Depth Anything 3 network in its hub layout, and a transformers DepthAnything (V1/V2 format)."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from empire.depth.encoder import da3_network, Da3Checkpoint


def save_tiny_da3(out: Path | str, model_name: str = "da3-small", seed: int = 0) -> Path:
    """A random-initialised Depth Anything 3 network in the hub layout (tests)."""
    from safetensors.torch import save_model

    torch.manual_seed(seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_model(Da3Checkpoint(da3_network(model_name)), str(out / "model.safetensors"))  # shared heads dedup'd
    (out / "config.json").write_text(json.dumps({"model_name": model_name}))
    return out


def save_tiny_depth_encoder(out: Path | str, feature_dim: int, grid: int, seed: int = 0) -> Path:
    """A random-initialised, tiny DepthAnything saved in the HF format (tests and the demo)."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    torch.manual_seed(seed)
    backbone = Dinov2Config(hidden_size=feature_dim, num_hidden_layers=2, num_attention_heads=2,
                            intermediate_size=2 * feature_dim, patch_size=14, image_size=grid * 14,
                            out_features=["stage1", "stage2"], reshape_hidden_states=False)
    config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=feature_dim, fusion_hidden_size=16,
                                 neck_hidden_sizes=[8, 16], reassemble_factors=[2, 1], head_hidden_size=8,
                                 depth_estimation_type="metric", max_depth=20)
    out = Path(out)
    DepthAnythingForDepthEstimation(config).save_pretrained(out)
    return out
