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

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
PATCH_SIZE = 14  # both backends: DINOv2 /14
PAPER_ENCODER = "depth-anything/DA3METRIC-LARGE"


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
    """Before any work, in the driver: a local folder must hold config.json, a URI must name
    such a folder (empire.storage.local_copy), a hub id must be in the local Hugging Face cache
    or answered for by the hub; else one `UserError` naming `flag` and the fix (empire.hub)."""
    from empire.hub import check_model

    check_model(flag, path_or_id, example=PAPER_ENCODER)


def da3_network(model_name: str):
    from depth_anything_3.cfg import create_object, load_config
    from depth_anything_3.registry import MODEL_REGISTRY

    if model_name not in MODEL_REGISTRY:
        raise ValueError(f"unknown Depth Anything 3 model '{model_name}'; known: {', '.join(MODEL_REGISTRY)}")
    return create_object(load_config(MODEL_REGISTRY[model_name]))


class DepthFeatureEncoder:
    """Frozen encoder: RGB uint8 images (N, H, W, 3) -> features (N, grid * grid, dim) float32."""

    def __init__(self, path_or_id: str, grid: int, layer: int = -1, device: str | torch.device = "cpu",
                 argument: str = "--depth-model"):
        """`argument`: what the user passed `path_or_id` as, for the one line a model that is not
        here ends with (empire.hub)."""
        from empire.hub import model_load, not_a_model_folder

        self.device = torch.device(device)
        self.layer = layer
        self.grid = grid
        self.input_size = grid * PATCH_SIZE
        with model_load(argument, path_or_id, example=PAPER_ENCODER):
            folder = _local(str(path_or_id))
        if not (folder / "config.json").is_file():
            raise not_a_model_folder(argument, path_or_id, "no config.json", PAPER_ENCODER)
        meta = json.loads((folder / "config.json").read_text())
        if "model_name" in meta and str(meta["model_name"]).startswith("da3"):
            if not (folder / "model.safetensors").is_file():
                raise not_a_model_folder(argument, path_or_id, "no model.safetensors", PAPER_ENCODER)
            self.backend = "depth_anything_3"
            self.model = self._load_da3(folder, meta["model_name"])
        elif meta.get("model_type") == "depth_anything":
            from transformers import DepthAnythingForDepthEstimation

            self.backend = "transformers"
            with model_load(argument, path_or_id, local=folder, example=PAPER_ENCODER):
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
