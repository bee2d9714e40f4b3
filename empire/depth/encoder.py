"""Depth features of an observation image (paper, Stage I: Z_depth).

Backend: transformers' `DepthAnythingForDepthEstimation` (Depth Anything V1/V2, metric or
relative), loaded by `from_pretrained(path_or_id)`. The features are the patch tokens of one
layer of its DINOv2 backbone (CLS dropped): a `grid x grid` token map, 16 x 16 x 1024 at paper
scale (ViT-L, patch 14, 224 px input), the shape the paper takes from Depth Anything 3
(metric-large). The Depth Anything 3 package itself (`depth-anything-3`) is not wired in yet.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


class DepthFeatureEncoder:
    """Frozen encoder: RGB uint8 images (N, H, W, 3) -> features (N, grid * grid, dim) float32."""

    def __init__(self, path_or_id: str, grid: int, layer: int = -1, device: str | torch.device = "cpu"):
        from transformers import AutoConfig, DepthAnythingForDepthEstimation

        config = AutoConfig.from_pretrained(path_or_id)
        if config.model_type != "depth_anything":
            raise ValueError(f"depth encoder {path_or_id} is a '{config.model_type}' model; expected a "
                             f"transformers DepthAnything checkpoint (model_type 'depth_anything')")
        self.model = DepthAnythingForDepthEstimation.from_pretrained(path_or_id).to(device).eval()
        self.model.requires_grad_(False)
        self.device = torch.device(device)
        self.layer = layer
        self.grid = grid
        self.patch_size = int(config.backbone_config.patch_size)
        self.feature_dim = int(config.backbone_config.hidden_size)
        self.input_size = grid * self.patch_size

    def preprocess(self, images: np.ndarray) -> torch.Tensor:
        import cv2

        size = (self.input_size, self.input_size)
        resized = np.stack([cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in images])
        x = (resized.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
        return torch.from_numpy(x).permute(0, 3, 1, 2).to(self.device)

    @torch.no_grad()
    def __call__(self, images: np.ndarray) -> np.ndarray:
        pixel_values = self.preprocess(np.asarray(images))
        out = self.model.backbone(pixel_values, output_hidden_states=True)
        tokens = out.hidden_states[self.layer][:, 1:]  # drop CLS
        if tokens.shape[1] != self.grid * self.grid:
            raise ValueError(f"depth encoder gave {tokens.shape[1]} patch tokens, expected {self.grid}^2")
        return tokens.float().cpu().numpy()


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
