"""Validation of model answers against the formats the prompts ask for.

Each parser returns the normalised answer or raises `AnswerError` whose message is the reason
recorded for a rejected answer.
"""

from __future__ import annotations

import re

PLAN_WORDS = (40, 120)
PLAN_STEPS = (3, 5)  # "1., 2., 3. and optionally 4. or 5."
LABELS = ("CONSISTENT", "INCONSISTENT")
_CAPTION = re.compile(r"^Left hand: (?P<left>[^\n]+?)\.\s+Right hand: (?P<right>[^\n]+?)\.$")
_STEP = re.compile(r"(?:^|\s)(\d+)\.\s")


class AnswerError(ValueError):
    """An answer that does not have the required form; the message is the reason."""


def _unquote(text: str) -> str:
    text = text.strip()
    for a, b in (('"', '"'), ("“", "”"), ("'", "'")):
        if len(text) >= 2 and text.startswith(a) and text.endswith(b):
            return text[1:-1].strip()
    return text


def parse_caption(text: str) -> str:
    """`Left hand: ... . Right hand: ... .` (either side may be `None`)."""
    caption = _unquote(text)
    match = _CAPTION.match(caption)
    if not match:
        raise AnswerError("caption not of the form 'Left hand: <action>. Right hand: <action or None>.'")
    if not match["left"].strip() or not match["right"].strip():
        raise AnswerError("caption has an empty hand description")
    return caption


def parse_plan(text: str) -> str:
    """Exactly one `<cot>...</cot>`, nothing outside, steps 1. .. n. in order (3 <= n <= 5), 40-120 words."""
    plan = text.strip()
    opens, closes = plan.count("<cot>"), plan.count("</cot>")
    if opens != 1 or closes != 1:
        raise AnswerError(f"plan needs exactly one <cot>...</cot> tag (found {opens} opening, {closes} closing)")
    if not (plan.startswith("<cot>") and plan.endswith("</cot>")):
        raise AnswerError("plan has text outside the <cot> tag")
    body = plan[len("<cot>"):-len("</cot>")].strip()
    steps = [int(s) for s in _STEP.findall(" " + body)]
    if not steps or steps != list(range(1, len(steps) + 1)):
        raise AnswerError(f"plan steps are not numbered 1., 2., ... in order (found {steps})")
    if not PLAN_STEPS[0] <= len(steps) <= PLAN_STEPS[1]:
        raise AnswerError(f"plan has {len(steps)} steps, needs {PLAN_STEPS[0]} to {PLAN_STEPS[1]}")
    words = len(body.split())
    if not PLAN_WORDS[0] <= words <= PLAN_WORDS[1]:
        raise AnswerError(f"plan has {words} words, needs {PLAN_WORDS[0]} to {PLAN_WORDS[1]}")
    return f"<cot>{body}</cot>"


def parse_label(text: str) -> str:
    """Exactly CONSISTENT or INCONSISTENT."""
    label = _unquote(text)
    if label not in LABELS:
        raise AnswerError(f"label is {label[:40]!r}, not exactly CONSISTENT or INCONSISTENT")
    return label
