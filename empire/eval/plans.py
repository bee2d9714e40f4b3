"""How close decoded plans are to the ground truth (Stage I's held-out measure).

- `exact`: the decoded plan equals the ground truth, character for character.
- `word_similarity`: difflib's ratio over words (1.0 = equal), for any data.
- With a catalogue of every valid plan (the synthetic data has one: `plan_catalogue`):
  `template`: the decoded plan is a valid plan of the ground truth's task; `slots`: the share of
  the ground truth's variant slots (which hand, colour, place ...) the decoded plan gets right,
  0 for a plan that is not in the catalogue.
- `chance_plans`: the baseline measured side by side: every window gets the plan of a random
  training window, which is what a planner that ignores its input can do.
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence

import numpy as np


def word_similarity(a: str, b: str) -> float:
    return difflib.SequenceMatcher(a=a.split(), b=b.split(), autojunk=False).ratio()


def plan_scores(predicted: Sequence[str], truth: Sequence[str],
                catalogue: dict[str, tuple[str, dict]] | None = None) -> dict[str, float]:
    """Means over windows of the measures above (template/slots only with a catalogue)."""
    if len(predicted) != len(truth) or not truth:
        raise ValueError(f"plan_scores needs equal, non-empty lists; got {len(predicted)} and {len(truth)}")
    scores = {"windows": len(truth),
              "exact": float(np.mean([p == t for p, t in zip(predicted, truth)])),
              "word_similarity": float(np.mean([word_similarity(p, t) for p, t in zip(predicted, truth)]))}
    if catalogue is not None:
        template, slots = [], []
        for p, t in zip(predicted, truth):
            if t not in catalogue:
                raise ValueError(f"ground-truth plan is not in the catalogue: {t[:80]!r}")
            task, variant = catalogue[t]
            guess = catalogue.get(p)
            template.append(guess is not None and guess[0] == task)
            slots.append(np.mean([guess is not None and guess[0] == task and guess[1].get(k) == v
                                  for k, v in variant.items()]))
        scores["template"] = float(np.mean(template))
        scores["slots"] = float(np.mean(slots))
    return scores


def chance_plans(train_plans: Sequence[str], n: int, seed: int = 0) -> list[str]:
    rng = np.random.default_rng(seed)
    return [train_plans[i] for i in rng.integers(0, len(train_plans), size=n)]
