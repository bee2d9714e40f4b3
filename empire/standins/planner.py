"""A tiny random-initialised PaliGemma base checkpoint, built offline (tests and the demo).

It is saved in the layout of a real PaliGemma checkpoint (`config.json`, `model.safetensors`,
tokenizer files, `preprocessor_config.json`), so Stage I starts from it through the same
`Planner.from_base(path_or_id)` that loads `google/paligemma2-3b-mix-224`. Its architecture
comes from the planner config (the `tiny` preset); its tokenizer is a byte-level BPE trained on
the synthetic data's captions and plans (`empire.standins.tokenizer`).
"""

from __future__ import annotations

import json
from pathlib import Path

from empire.config.schema import PlannerConfig
from empire.data.synthetic import text_corpus
from empire.models.paligemma import vlm_config
from empire.models.processor import SIGLIP_MEAN, SIGLIP_STD
from empire.standins.tokenizer import build_plan_tokenizer


def save_tiny_paligemma(out: Path | str, cfg: PlannerConfig, seed: int = 0) -> Path:
    out = Path(out)
    if (out / "config.json").exists():  # before the imports: a rerun's driver needs no model code (~4 s)
        return out
    import torch
    from transformers import PaliGemmaForConditionalGeneration

    torch.manual_seed(seed)
    tokenizer = build_plan_tokenizer(text_corpus(), cfg.vocab_size)
    vlm = PaliGemmaForConditionalGeneration(vlm_config(cfg, tokenizer))
    tmp = out.with_name(out.name + ".tmp")
    vlm.save_pretrained(tmp)
    tokenizer.save_pretrained(tmp)
    (tmp / "preprocessor_config.json").write_text(json.dumps({
        "image_processor_type": "SiglipImageProcessor", "size": {"height": cfg.image_size, "width": cfg.image_size},
        "image_mean": list(SIGLIP_MEAN), "image_std": list(SIGLIP_STD), "rescale_factor": 1 / 255,
        "resample": 3}, indent=2))
    tmp.rename(out)
    return out


def base_checkpoint(cfg, out: Path, base: str | None = None) -> str:
    """The VLM a run starts from: `base`, else `planner.pretrained`, else (tiny presets) a tiny
    random-initialised PaliGemma saved once under OUT/base (Stage I; the single-stage baseline)."""
    if base or cfg.planner.pretrained:
        return str(base or cfg.planner.pretrained)
    return str(save_tiny_paligemma(Path(out) / "base", cfg.planner, seed=cfg.train.seed))
