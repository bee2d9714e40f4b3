"""Depth features: a tiny DepthAnything saved and loaded through from_pretrained, and the paper shape."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from empire.depth import DepthFeatureEncoder


def test_tiny_encoder_round_trip_and_shapes(depth_model, tiny_config):
    grid = tiny_config.planner.depth_grid
    encoder = DepthFeatureEncoder(str(depth_model), grid=grid, layer=tiny_config.planner.depth_layer)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, size=(3, 144, 256, 3), dtype=np.uint8)
    features = encoder(images)
    assert features.shape == (3, grid * grid, tiny_config.planner.depth_feature_dim)
    np.testing.assert_array_equal(encoder(images[:1]), features[:1])  # frozen, deterministic, per image
    assert not np.allclose(features[0], features[1])
    assert encoder.input_size == grid * 14


def test_other_models_are_refused(tmp_path):
    from transformers import Dinov2Config, Dinov2Model

    Dinov2Model(Dinov2Config(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32)).save_pretrained(
        tmp_path / "dino")
    with pytest.raises(ValueError, match="neither a Depth Anything 3 checkpoint"):
        DepthFeatureEncoder(str(tmp_path / "dino"), grid=4)


def test_paper_scale_gives_16x16_tokens_of_1024(tmp_path):
    """Depth Anything (V2) Large: ViT-L/14 at 224 px -> 256 patch tokens of width 1024."""
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    backbone = Dinov2Config(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, intermediate_size=4096,
                            patch_size=14, image_size=518, out_features=["stage5", "stage12", "stage18", "stage24"],
                            reshape_hidden_states=False)
    config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=1024, fusion_hidden_size=256,
                                 neck_hidden_sizes=[256, 512, 1024, 1024], depth_estimation_type="metric")
    with torch.device("meta"):
        model = DepthAnythingForDepthEstimation(config)
        out = model.backbone(torch.empty(1, 3, 224, 224), output_hidden_states=True)
    assert out.hidden_states[-1].shape == (1, 1 + 16 * 16, 1024)
    assert 330e6 < sum(p.numel() for p in model.parameters()) < 345e6  # Depth Anything V2 Large: 335M


def test_depth_anything_3_checkpoint_round_trip_on_real_frames(tmp_path, sample_root):
    """The paper's encoder family: a random DA3-small in the hub layout, loaded by path, fed
    real EgoDex frames; the features are the backbone's normalised patch tokens."""
    import torch

    from empire.data import read_recording
    from empire.standins.depth import save_tiny_da3

    path = save_tiny_da3(tmp_path / "da3-small")
    encoder = DepthFeatureEncoder(str(path), grid=16)
    assert encoder.backend == "depth_anything_3"
    with read_recording(sample_root / "open_close" / "1.hdf5") as rec:
        frames = np.stack([rec.frame(0), rec.frame(100)])
    features = encoder(frames)
    assert features.shape == (2, 256, encoder.feature_dim) and encoder.feature_dim == 768  # ViT-S, cat token
    assert np.isfinite(features).all() and not np.allclose(features[0], features[1])
    np.testing.assert_allclose(encoder(frames[1:]), features[1:], rtol=1e-4, atol=1e-4)
    # The same network, built directly, gives the same tokens (nothing lost in save/load).
    from depth_anything_3.cfg import create_object, load_config
    from depth_anything_3.registry import MODEL_REGISTRY

    torch.manual_seed(0)
    net = create_object(load_config(MODEL_REGISTRY["da3-small"])).eval()
    with torch.no_grad():
        feats, _ = net.backbone(encoder.preprocess(frames)[:, None], cam_token=None, export_feat_layers=[])
    np.testing.assert_allclose(feats[-1][0][:, 0].numpy(), features, rtol=1e-4, atol=1e-4)


def test_depth_input_is_normalised_as_the_checkpoints_own_package_does(tmp_path, sample_root):
    """ImageNet mean/std, which Depth Anything 3's input processor applies (its source read, as
    it imports torchvision, which is not installed), not the SigLIP pixels the public code feeds."""
    import importlib.util
    import re

    from empire.data import read_recording
    from empire.standins.depth import save_tiny_da3
    from empire.depth.encoder import IMAGENET_MEAN, IMAGENET_STD
    from empire.models.processor import SIGLIP_MEAN

    spec = importlib.util.find_spec("depth_anything_3")
    package = Path(spec.origin).parent if spec.origin else Path(list(spec.submodule_search_locations)[0])
    source = (package / "utils" / "io" / "input_processor.py").read_text()
    mean, std = re.search(r"Normalize\(mean=\[([^\]]+)\], std=\[([^\]]+)\]\)", source).groups()
    np.testing.assert_allclose(IMAGENET_MEAN, [float(x) for x in mean.split(",")])
    np.testing.assert_allclose(IMAGENET_STD, [float(x) for x in std.split(",")])
    assert not np.allclose(IMAGENET_MEAN, SIGLIP_MEAN)

    encoder = DepthFeatureEncoder(str(save_tiny_da3(tmp_path / "da3")), grid=16)
    with read_recording(sample_root / "open_close" / "1.hdf5") as rec:
        frame = rec.frame(0)
    x = encoder.preprocess(frame[None])[0].permute(1, 2, 0).numpy()
    resized = cv2.resize(frame, (224, 224), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    np.testing.assert_allclose(x, (resized - IMAGENET_MEAN) / IMAGENET_STD, rtol=1e-5, atol=1e-5)


def test_paper_da3_metric_large_gives_16x16_tokens_of_1024():
    import torch

    from empire.config import load_config
    from empire.depth.encoder import da3_network

    cfg = load_config("paper").planner
    assert cfg.depth_encoder == "depth-anything/DA3METRIC-LARGE" and cfg.depth_feature_dim == 1024
    # Built for real on the CPU (random weights, ~3 s): DA3's constructor calls .item() on a
    # tensor it creates, which the meta device refuses depending on what ran before in the process.
    net = da3_network("da3metric-large")
    with torch.no_grad():
        feats, _ = net.backbone(torch.zeros(1, 1, 3, 224, 224), cam_token=None, export_feat_layers=[])
    assert feats[-1][0].shape == (1, 1, 16 * 16, 1024)
    assert 300e6 < sum(p.numel() for p in net.backbone.parameters()) < 310e6  # ViT-L/14
