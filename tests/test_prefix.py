"""The planner's prefix adapters, prefix-LM mask and plan-only loss."""

import math

import pytest
import torch

from empire.models.prefix import DepthMapper, FovEncoder, plan_loss, prefix_lm_mask


def test_depth_mapper_and_fov_encoder_shapes_and_scale():
    torch.manual_seed(0)
    mapper = DepthMapper(32, 128, 64)
    features = torch.randn(2, 16, 32)
    tokens = mapper(features)
    assert tokens.shape == (2, 16, 64)
    assert FovEncoder(64)(torch.tensor([[1.8, 1.2], [1.0, 0.6]])).shape == (2, 1, 64)


def test_installed_paligemma_scales_text_embeddings_not_image_features():
    """Why DepthMapper applies no 1/sqrt(d): image features enter PaliGemma unscaled here."""
    from transformers import PaliGemmaConfig, PaliGemmaForConditionalGeneration

    config = PaliGemmaConfig(
        text_config={"model_type": "gemma2", "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 1,
                     "num_attention_heads": 2, "num_key_value_heads": 1, "head_dim": 32, "vocab_size": 300},
        vision_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2,
                       "image_size": 28, "patch_size": 14, "projection_dim": 64},
        image_token_index=299, projection_dim=64)
    model = PaliGemmaForConditionalGeneration(config)
    embed = model.get_input_embeddings()
    ids = torch.tensor([[5]])
    torch.testing.assert_close(embed(ids), embed.weight[5][None, None] * math.sqrt(64))
    pixels = torch.randn(1, 3, 28, 28)
    with torch.no_grad():
        features = model.get_image_features(pixels)
        features = features.pooler_output if hasattr(features, "pooler_output") else features
        vision = model.model.vision_tower(pixels).last_hidden_state
        torch.testing.assert_close(features, model.model.multi_modal_projector(vision))


def test_transformers_4_is_refused_by_name():
    import transformers

    from empire.models.prefix import check_transformers

    check_transformers()  # the installed one
    assert int(transformers.__version__.split(".")[0]) == 5
    with pytest.raises(RuntimeError, match=r"transformers 4.57.1 is installed; the planner needs transformers 5"):
        check_transformers("4.57.1")


def test_paper_scale_adapter_sizes():
    with torch.device("meta"):
        mapper = DepthMapper(1024, 4608, 2304)
    assert sum(p.numel() for p in mapper.parameters()) == 1024 * 4608 + 4608 + 4608 * 2304 + 2304


def test_prefix_lm_mask():
    attention = torch.tensor([[1, 1, 1, 1, 1, 0], [1, 1, 1, 1, 1, 1]])
    mask = prefix_lm_mask(torch.tensor([3, 2]), attention)[:, 0]
    # Row 0: prefix of 3 sees itself bidirectionally, plan tokens 3, 4 causally, padding never.
    expected0 = torch.tensor([
        [1, 1, 1, 0, 0, 0],
        [1, 1, 1, 0, 0, 0],
        [1, 1, 1, 0, 0, 0],
        [1, 1, 1, 1, 0, 0],
        [1, 1, 1, 1, 1, 0],
        [1, 1, 1, 1, 1, 0],
    ], dtype=torch.bool)
    assert torch.equal(mask[0], expected0)
    assert torch.equal(mask[1][1], torch.tensor([1, 1, 0, 0, 0, 0], dtype=torch.bool))
    assert torch.equal(mask[1][4], torch.tensor([1, 1, 1, 1, 1, 0], dtype=torch.bool))


def test_plan_loss_counts_plan_tokens_only():
    torch.manual_seed(0)
    logits = torch.randn(1, 5, 7, requires_grad=True)
    ids = torch.tensor([[1, 2, 3, 4, 5]])
    plan = torch.tensor([[0, 0, 1, 1, 1]])  # prefix of 2; targets 3, 4, 5 are plan tokens
    loss = plan_loss(logits, ids, plan)
    manual = torch.nn.functional.cross_entropy(logits[0, 1:4], ids[0, 2:5])
    torch.testing.assert_close(loss, manual)
    loss.backward()
    assert logits.grad[0, 0].abs().sum() == 0 and logits.grad[0, 4].abs().sum() == 0  # no plan target
    assert logits.grad[0, 1:4].abs().sum() > 0
