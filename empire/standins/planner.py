"""A tiny random-initialised PaliGemma base checkpoint, built offline (tests and the demo).

It is saved in the layout of a real PaliGemma checkpoint (`config.json`, `model.safetensors`,
tokenizer files, `preprocessor_config.json`), so Stage I starts from it through the same
`Planner.from_base(path_or_id)` that loads `google/paligemma2-3b-mix-224`. Its architecture
comes from the planner config (the `tiny` preset); its tokenizer is a byte-level BPE trained on
the synthetic data's captions and plans (`empire.standins.tokenizer`).

A base is built once per machine and copied after (`cached_base`): building one imports torch and
transformers' PaliGemma in the driver (about 4 s of a core), where a copy of its 2 MB takes
milliseconds. The cache is addressed by everything the files follow from, so a changed config,
seed, corpus, generating code or library version builds a new one.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from importlib.metadata import version
from pathlib import Path

from empire.config.schema import PlannerConfig
from empire.data.synthetic import text_corpus
from empire.models.paligemma import vlm_config
from empire.models.processor import SIGLIP_MEAN, SIGLIP_STD
from empire.standins.tokenizer import build_plan_tokenizer


# The code a base's files follow from (with the corpus, the config, the seed and the versions).
_SOURCES = ("standins/planner.py", "standins/tokenizer.py", "models/paligemma.py", "models/processor.py")
# Planner fields the PaliGemma base does not read (the planner's own modules around it: the depth
# mapper, the FoV encoder, the prefix, decoding), left out of the key so that runs whose datasets
# name other depth encoders share a base. A field added to PlannerConfig is in the key until listed.
_NOT_THE_BASE = ("pretrained", "depth_encoder", "depth_feature_dim", "depth_grid", "depth_layer", "max_plan_tokens",
                 "span_eos", "max_target_tokens", "caption_template", "depth_mapper_hidden", "prefix")


def cached_base(cfg: PlannerConfig, seed: int, corpus: list[str]) -> Path:
    """Where the base of (cfg, seed, corpus) is kept once built: $EMPIRE_BASE_CACHE (default
    ~/.cache/empire/bases)/<sha256 of the config, seed, corpus, code and library versions>."""
    from dataclasses import asdict

    package = Path(__file__).resolve().parents[1]
    key = hashlib.sha256(json.dumps({
        "planner": {k: v for k, v in asdict(cfg).items() if k not in _NOT_THE_BASE}, "seed": seed, "corpus": corpus,
        "versions": {name: version(name) for name in ("torch", "transformers", "tokenizers")},
        "code": {name: hashlib.sha256((package / name).read_bytes()).hexdigest() for name in _SOURCES}},
        sort_keys=True, default=str).encode()).hexdigest()[:32]
    return Path(os.environ.get("EMPIRE_BASE_CACHE", Path.home() / ".cache" / "empire" / "bases")) / key


def _copy_whole(src: Path, dst: Path) -> None:
    """`src` copied to `dst` through a temporary sibling and a rename: whole or absent."""
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    try:
        tmp.rename(dst)
    except OSError:  # another process put it there first
        shutil.rmtree(tmp, ignore_errors=True)
        if not (dst / "config.json").exists():
            raise


def save_tiny_paligemma(out: Path | str, cfg: PlannerConfig, seed: int = 0) -> Path:
    out = Path(out)
    if (out / "config.json").exists():  # before the imports: a rerun's driver needs no model code (~4 s)
        return out
    corpus = text_corpus()
    cache = cached_base(cfg, seed, corpus)
    if (cache / "config.json").exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        _copy_whole(cache, out)
        return out
    import torch
    from transformers import PaliGemmaForConditionalGeneration

    torch.manual_seed(seed)
    tokenizer = build_plan_tokenizer(corpus, cfg.vocab_size)
    vlm = PaliGemmaForConditionalGeneration(vlm_config(cfg, tokenizer))
    tmp = out.with_name(out.name + ".tmp")
    vlm.save_pretrained(tmp)
    tokenizer.save_pretrained(tmp)
    (tmp / "preprocessor_config.json").write_text(json.dumps({
        "image_processor_type": "SiglipImageProcessor", "size": {"height": cfg.image_size, "width": cfg.image_size},
        "image_mean": list(SIGLIP_MEAN), "image_std": list(SIGLIP_STD), "rescale_factor": 1 / 255,
        "resample": 3}, indent=2))
    tmp.rename(out)
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        _copy_whole(out, cache)
    except OSError:  # a cache that cannot be written: the next run builds its base again
        pass
    return out


def base_checkpoint(cfg, out: Path, base: str | None = None) -> str:
    """The VLM a run starts from: `base`, else `planner.pretrained`, else (tiny presets) a tiny
    random-initialised PaliGemma saved once under OUT/base (Stage I; the single-stage baseline)."""
    if base or cfg.planner.pretrained:
        return str(base or cfg.planner.pretrained)
    return str(save_tiny_paligemma(Path(out) / "base", cfg.planner, seed=cfg.train.seed))
