"""The planner's processor: window rows -> planner tensors (Stage I's data side).

    Z_rgb: SigLIP pixels        Z_depth: depth features        Z_fov: (h, v) field of view
    Z_cap: <bos> template(caption)        P: plan tokens <eos>   (the training target)

The caption enters inside a template. `plain` is PaliGemma's prefix convention,
`<bos> caption "\\n"`; `instruction` is the public code's five instruction templates
(`empire/datasets/dataset_utils.py: COT_PROMPT_TEMPLATES`): one drawn at random per training
example, the first at inference. A bundle stores the templates it was trained with.

Plan targets are not cut at `max_plan_tokens` (96): that limit is generation's only, as in the
public code; `max_target_tokens` > 0 caps a training target (a memory guard), and a cut target
has no `<eos>`: it never ended.
"""

from __future__ import annotations

import json
import random
from pathlib import Path

import cv2
import numpy as np
import torch

from empire.images import as_rgb

PLAN_OPEN, PLAN_CLOSE = "<cot>", "</cot>"  # the plan delimiters; the span ends at PLAN_CLOSE
SIGLIP_MEAN = SIGLIP_STD = (0.5, 0.5, 0.5)  # PaliGemma's image normalisation
IMAGE_TOKEN = "<image>"  # PaliGemma's image placeholder token (the planner never emits it)

PLAIN_TEMPLATES = ("{}\n",)
COT_PROMPT_TEMPLATES = (  # the public code's (empire/datasets/dataset_utils.py), verbatim
    "Below is a task instruction.\nTask: {}\n\nRewrite it as a detailed step-by-step description of what the "
    "hands are doing.\nResponse:\n",
    "You are given a high-level task instruction.\nInstruction: {}\n\nDescribe the hand actions in fine-grained "
    "natural language, step by step.\nReturn only the step-by-step description.\nResponse:\n",
    "Convert the following coarse instruction into a detailed chain of thought about hand actions.\n"
    "Instruction: {}\n\nFocus on what each hand does over time, in natural language.\nResponse:\n",
    "Given this rough task instruction:\n{}\n\nGenerate a more detailed step-by-step explanation of the hand "
    "movements and interactions.\nResponse:\n",
    "Instruction:\n{}\n\nProduce a refined step-by-step description of the hands' actions in natural language.\n"
    "The final answer should be plain natural language.\nResponse:\n",
)
# ... each followed by the "\n" that PaliGemma's processor puts after every prefix (the public
# code passes the template as `text`), as `plain` is the caption and that "\n": "Response:\n\n".
INSTRUCTION_TEMPLATES = tuple(t + "\n" for t in COT_PROMPT_TEMPLATES)
CAPTION_TEMPLATES = {"plain": PLAIN_TEMPLATES, "instruction": INSTRUCTION_TEMPLATES}


def caption_templates(name: str) -> tuple[str, ...]:
    """`planner.caption_template` -> its templates."""
    if name not in CAPTION_TEMPLATES:
        raise ValueError(f"planner.caption_template={name!r}: one of {', '.join(CAPTION_TEMPLATES)}")
    return CAPTION_TEMPLATES[name]


class PlannerProcessor:
    """Window rows -> planner tensors: SigLIP pixels, depth features, FoV, caption and plan ids."""

    def __init__(self, tokenizer, image_size: int, max_plan_tokens: int, image_mean=SIGLIP_MEAN,
                 image_std=SIGLIP_STD, templates: tuple[str, ...] = PLAIN_TEMPLATES, max_target_tokens: int = 0,
                 seed: int = 0):
        self.tokenizer = tokenizer
        self.image_size = int(image_size)
        self.max_plan_tokens = int(max_plan_tokens)  # generation's limit
        self.max_target_tokens = int(max_target_tokens)  # 0: training targets uncut
        self.image_mean = np.asarray(image_mean, dtype=np.float32)
        self.image_std = np.asarray(image_std, dtype=np.float32)
        self.templates = tuple(templates)
        self.rng = random.Random(seed)  # the training template draws (reseed per worker)
        self._closers: torch.Tensor | None = None  # built on first use from the vocabulary

    # ---- pieces
    def pixel_values(self, images: list) -> torch.Tensor:
        """RGB uint8 arrays or JPEG bytes -> (B, 3, S, S), resized (bicubic) and normalised."""
        out = []
        for image in images:
            rgb = cv2.resize(as_rgb(image), (self.image_size, self.image_size), interpolation=cv2.INTER_CUBIC)
            out.append((rgb.astype(np.float32) / 255.0 - self.image_mean) / self.image_std)
        return torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2).contiguous()

    def caption_text(self, caption: str, randomize: bool = False) -> str:
        template = self.rng.choice(self.templates) if randomize else self.templates[0]
        return template.format(caption.strip())

    def caption_ids(self, caption: str, randomize: bool = False) -> list[int]:
        return [self.tokenizer.bos_token_id,
                *self.tokenizer.encode(self.caption_text(caption, randomize), add_special_tokens=False)]

    def plan_ids(self, plan: str) -> list[int]:
        ids = self.tokenizer.encode(plan, add_special_tokens=False)
        if self.max_target_tokens and len(ids) > self.max_target_tokens:
            return ids[: self.max_target_tokens]
        return [*ids, self.tokenizer.eos_token_id]

    def decode(self, ids) -> str:
        return self.tokenizer.decode(list(ids), skip_special_tokens=True)

    def may_close(self, ids: torch.Tensor) -> torch.Tensor:
        """True for token ids whose text holds PLAN_CLOSE's last character (cheap pre-check)."""
        if self._closers is None:
            vocab = self.tokenizer.convert_ids_to_tokens(list(range(len(self.tokenizer))))
            self._closers = torch.tensor([PLAN_CLOSE[-1] in (t or "") for t in vocab])
        return self._closers.to(ids.device)[ids.clamp(max=len(self._closers) - 1)]

    # ---- batches
    def __call__(self, rows: list[dict], with_plans: bool = True, randomize: bool = False) -> dict[str, torch.Tensor]:
        """Rows with image_jpeg, depth_features (tokens, dim), fov, caption (and plan);
        `randomize`: a random caption template per row (training)."""
        pad = self.tokenizer.pad_token_id
        batch = {
            "pixel_values": self.pixel_values([r["image_jpeg"] for r in rows]),
            "depth_features": torch.from_numpy(np.stack([np.asarray(r["depth_features"], np.float32) for r in rows])),
            "fov": torch.from_numpy(np.stack([np.asarray(r["fov"], np.float32) for r in rows])),
        }
        captions = [self.caption_ids(r["caption"], randomize) for r in rows]
        batch["caption_ids"], batch["caption_lengths"] = pad_ids(captions, pad)
        if with_plans:
            batch["plan_ids"], batch["plan_lengths"] = pad_ids([self.plan_ids(r["plan"]) for r in rows], pad)
        return batch

    # ---- persistence
    def save_pretrained(self, out: Path | str) -> None:
        out = Path(out)
        self.tokenizer.save_pretrained(out / "tokenizer")
        (out / "processor.json").write_text(json.dumps({
            "image_size": self.image_size, "max_plan_tokens": self.max_plan_tokens,
            "max_target_tokens": self.max_target_tokens, "image_mean": self.image_mean.tolist(),
            "image_std": self.image_std.tolist(), "caption_templates": list(self.templates),
            "plan_delimiters": [PLAN_OPEN, PLAN_CLOSE]}, indent=2))

    @classmethod
    def from_pretrained(cls, path: Path | str) -> PlannerProcessor:
        from transformers import AutoTokenizer

        path = Path(path)
        meta = json.loads((path / "processor.json").read_text())
        # Bundles from before the templates: the plain one (their `caption_template` field).
        return cls(AutoTokenizer.from_pretrained(path / "tokenizer"), meta["image_size"], meta["max_plan_tokens"],
                   meta["image_mean"], meta["image_std"], tuple(meta.get("caption_templates", PLAIN_TEMPLATES)),
                   meta.get("max_target_tokens", 0))


def pad_ids(sequences: list[list[int]], pad: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-padded (B, max_len) ids and their lengths."""
    lengths = torch.tensor([len(s) for s in sequences])
    out = torch.full((len(sequences), int(lengths.max())), pad, dtype=torch.long)
    for i, s in enumerate(sequences):
        out[i, : len(s)] = torch.tensor(s, dtype=torch.long)
    return out, lengths
