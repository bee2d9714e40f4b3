"""Depth features: a tiny DepthAnything saved and loaded through from_pretrained, and the paper shape."""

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
    with pytest.raises(ValueError, match="expected a transformers DepthAnything checkpoint"):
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
