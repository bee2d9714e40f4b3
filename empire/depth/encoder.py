"""Depth features of an observation image (paper, Stage I: Z_depth).

Two backends, chosen from the checkpoint itself (`from_pretrained`-style paths or hub ids):
- Depth Anything 3 (the paper's: `depth-anything/DA3METRIC-LARGE`), the `depth-anything-3`
  package's network; a checkpoint is its hub layout, `config.json` with `model_name` (e.g.
  `da3metric-large`) and `model.safetensors` with the network under `model.`. The features
  are the normalised patch tokens of one of the DINOv2 backbone's exported layers.
- transformers' `DepthAnythingForDepthEstimation` (Depth Anything V1/V2): the patch tokens of one
  layer of its DINOv2 backbone.
Either way the result is a `grid x grid` token map, 16 x 16 x 1024 at paper scale (ViT-L,
patch 14, 224 px input), CLS and camera tokens dropped.

The `depth-anything-3` package is installed without its declared dependencies (they pin
numpy<2 and pull xformers, open3d and a web app that its network does not use); its network
needs only torch, einops, addict and omegaconf (README, GPU clusters).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from empire.errors import UserError

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
PATCH_SIZE = 14  # both backends: DINOv2 /14


def _local(path_or_id: str) -> Path:
    from empire.storage import is_uri, local_copy

    if is_uri(path_or_id):  # copied to this node once
        return local_copy(path_or_id)
    path = Path(path_or_id)
    if path.exists():
        return path
    from huggingface_hub import snapshot_download  # a hub id: the local cache, or a download

    return Path(snapshot_download(path_or_id))


def check_depth_model(path_or_id: str, flag: str = "--depth-model") -> None:
    """Before any work: a local path that does not exist is the user's mistake; a hub id that is
    not in the local Hugging Face cache gets a warning (loading it needs the network); a URI
    must name files (empire.storage.local_copy)."""
    from empire.storage import is_uri, local_copy

    if is_uri(path_or_id):
        try:
            local_copy(path_or_id)
        except FileNotFoundError as e:
            raise UserError(f"{flag}: {e}") from None
        return

    path = Path(path_or_id).expanduser()
    if path.exists():
        return
    if path.is_absolute() or str(path_or_id).startswith((".", "~")) or str(path_or_id).count("/") != 1:
        raise UserError(f"{flag} {path_or_id} does not exist (a local checkpoint folder, or a hub id such as "
                        f"depth-anything/DA3METRIC-LARGE)")
    try:
        from huggingface_hub import snapshot_download

        snapshot_download(path_or_id, local_files_only=True)
    except Exception:  # noqa: BLE001 - not cached: the workers will need the network
        import logging

        logging.getLogger("empire.depth").warning(
            "%s %s is not a local folder nor in the Hugging Face cache: loading it needs the network", flag, path_or_id)


def da3_network(model_name: str):
    from depth_anything_3.cfg import create_object, load_config
    from depth_anything_3.registry import MODEL_REGISTRY

    if model_name not in MODEL_REGISTRY:
        raise ValueError(f"unknown Depth Anything 3 model '{model_name}'; known: {', '.join(MODEL_REGISTRY)}")
    return create_object(load_config(MODEL_REGISTRY[model_name]))


class DepthFeatureEncoder:
    """Frozen encoder: RGB uint8 images (N, H, W, 3) -> features (N, grid * grid, dim) float32."""

    def __init__(self, path_or_id: str, grid: int, layer: int = -1, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.layer = layer
        self.grid = grid
        self.input_size = grid * PATCH_SIZE
        folder = _local(str(path_or_id))
        meta = json.loads((folder / "config.json").read_text())
        if "model_name" in meta and str(meta["model_name"]).startswith("da3"):
            self.backend = "depth_anything_3"
            self.model = self._load_da3(folder, meta["model_name"])
        elif meta.get("model_type") == "depth_anything":
            from transformers import DepthAnythingForDepthEstimation

            self.backend = "transformers"
            self.model = DepthAnythingForDepthEstimation.from_pretrained(folder)
            if int(self.model.config.backbone_config.patch_size) != PATCH_SIZE:
                raise ValueError(f"depth encoder {path_or_id} has patch size "
                                 f"{self.model.config.backbone_config.patch_size}, expected {PATCH_SIZE}")
        else:
            raise ValueError(f"depth encoder {path_or_id} is neither a Depth Anything 3 checkpoint (config.json with "
                             f"model_name da3...) nor a transformers DepthAnything one (model_type 'depth_anything'); "
                             f"its config.json has {sorted(meta)[:8]}")
        self.model = self.model.to(self.device).eval()
        self.model.requires_grad_(False)
        self.feature_dim = int(self(np.zeros((1, 8, 8, 3), np.uint8)).shape[-1])

    @staticmethod
    def _load_da3(folder: Path, model_name: str):
        from safetensors.torch import load_model

        wrapper = Da3Checkpoint(da3_network(model_name))  # the hub layout: the network under `model.`
        missing, unexpected = load_model(wrapper, str(folder / "model.safetensors"), strict=False)
        if missing or unexpected:
            raise ValueError(f"{folder}: weights do not match {model_name} (missing {sorted(missing)[:3]}, "
                             f"unexpected {sorted(unexpected)[:3]})")
        return wrapper.model

    def preprocess(self, images: np.ndarray) -> torch.Tensor:
        import cv2

        size = (self.input_size, self.input_size)
        resized = np.stack([cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in images])
        x = (resized.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
        return torch.from_numpy(x).permute(0, 3, 1, 2).to(self.device)

    @torch.no_grad()
    def __call__(self, images: np.ndarray) -> np.ndarray:
        pixel_values = self.preprocess(np.asarray(images))
        if self.backend == "depth_anything_3":
            # (B, views=1, 3, H, W) -> per exported layer (patch tokens (B, 1, HW, C), camera token)
            feats, _ = self.model.backbone(pixel_values[:, None], cam_token=None, export_feat_layers=[])
            tokens = feats[self.layer][0][:, 0]
        else:
            out = self.model.backbone(pixel_values, output_hidden_states=True)
            tokens = out.hidden_states[self.layer][:, 1:]  # drop CLS
        if tokens.shape[1] != self.grid * self.grid:
            raise ValueError(f"depth encoder gave {tokens.shape[1]} patch tokens, expected {self.grid}^2")
        return tokens.float().cpu().numpy()


class Da3Checkpoint(torch.nn.Module):
    """What `depth_anything_3.api.DepthAnything3` saves: its network as the `model` attribute."""

    def __init__(self, network):
        super().__init__()
        self.model = network
