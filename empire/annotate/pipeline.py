"""Caption -> plan -> consistency for a batch of windows, with validation and retries.

Every window ends in exactly one status: `consistent`, `inconsistent` or `rejected` (with the
reason of the step that failed after `1 + max_retries` attempts). Nothing is dropped.

The steps are plain functions of one window's record (`new_record`, `step_prompt`, `settle`,
`conclude`), used by `annotate_clips` (a backend called on a batch) and by the Ray Data LLM
chain (`empire.annotate.chain`, one processor per step), so both record a window the same way.
"""

from __future__ import annotations

from collections.abc import Callable

from empire.annotate import prompts
from empire.annotate.backends import Clip
from empire.annotate.parse import AnswerError, parse_caption, parse_label, parse_plan

# The three steps in order, each with the parser of its answer (record fields `<step>`,
# `<step>_raw`); `label` is the consistency step.
STEPS = ("caption", "plan", "label")
PARSERS: dict[str, Callable[[str], str]] = {"caption": parse_caption, "plan": parse_plan, "label": parse_label}


def new_record(window_id: str, model_ids: dict[str, str], prompt_version: int = 1) -> dict:
    """A window's empty annotation record (docs/ANNOTATIONS.md)."""
    return {
        "window_id": window_id, "caption_raw": "", "plan_raw": "", "label_raw": "", "caption": "", "plan": "",
        "label": "", "status": "", "reject_reason": "", "attempts": 0, "caption_model": model_ids["caption"],
        "plan_model": model_ids["plan"], "consistency_model": model_ids["consistency"],
        "prompt_versions": ",".join(prompts.prompt_id(n, prompt_version) for n in prompts.NAMES),
    }


def step_prompt(step: str, record: dict, prompt_version: int = 1) -> str:
    """The prompt of `step` for a window whose earlier steps are in `record`."""
    if step == "caption":
        return prompts.caption_prompt(prompt_version)
    if step == "plan":
        return prompts.plan_prompt(record["caption"], prompt_version)
    return prompts.consistency_prompt(record["caption"], record["plan"], prompt_version)


# The reason of a window whose request got no answer (a vLLM engine's error; before 2026-12,
# also an HTTP server that could not be reached). Not a verdict on the window: a rerun asks
# again (empire.annotate.stage.requeue_request_failures).
REQUEST_FAILED = "request failed"


def settle(step: str, record: dict, raw: str | Exception) -> bool:
    """Record one answer of `step` (or the exception of a request that got none); True when it
    parses. The window's status is left to the caller, which may ask again."""
    record["attempts"] += 1
    if isinstance(raw, Exception):  # the backend could not get an answer at all
        record[f"{step}_raw"] = ""
        record["reject_reason"] = f"{step}: {REQUEST_FAILED} ({raw})"
        return False
    record[f"{step}_raw"] = raw
    try:
        record[step] = PARSERS[step](raw)
    except AnswerError as e:
        record["reject_reason"] = f"{step}: {e}"
        return False
    record["reject_reason"] = ""
    return True


def conclude(record: dict) -> None:
    """A window that passed all three steps takes its label as its status."""
    if not record["status"]:
        record["status"] = record["label"].lower()


def _ask(step: str, ids: list[int], ask: Callable[[list[int]], list[str]], retries: int, records: list[dict]) -> None:
    """Ask for `ids`, re-asking only the ones whose answers fail the step's parser."""
    pending = list(ids)
    for attempt in range(1 + retries):
        if not pending:
            return
        answers = ask(pending)
        pending = [i for i, raw in zip(pending, answers) if not settle(step, records[i], raw)]
    for i in pending:
        records[i]["status"] = "rejected"


def annotate_clips(backend, clips: list[Clip], max_retries: int, prompt_version: int = 1,
                   unreadable: dict[str, str] | None = None) -> list[dict]:
    """One record per clip (docs/ANNOTATIONS.md). `unreadable` maps the ids of clips whose
    frames could not be read to the reason: they are rejected with it and nothing is asked."""
    records = [new_record(c.window_id, backend.model_ids, prompt_version) for c in clips]
    # A backend that can tell a window it knows nothing about (a sidecar without its entry) says
    # so, rather than letting the empty answer fail the caption's format check.
    absent = backend.absent([c.window_id for c in clips]) if hasattr(backend, "absent") else {}
    for i, c in enumerate(clips):
        if unreadable and c.window_id in unreadable:
            records[i].update(status="rejected", reject_reason=f"frames: {unreadable[c.window_id]}")
        elif c.window_id in absent:
            records[i].update(status="rejected", reject_reason=f"{backend.name}: {absent[c.window_id]}")
    alive = [i for i in range(len(clips)) if not records[i]["status"]]
    calls = {
        "caption": lambda ids_: backend.caption([clips[i] for i in ids_], prompts.caption_prompt(prompt_version)),
        "plan": lambda ids_: backend.plan([clips[i] for i in ids_],
                                          [step_prompt("plan", records[i], prompt_version) for i in ids_]),
        "label": lambda ids_: backend.consistency([clips[i].window_id for i in ids_],
                                                  [step_prompt("label", records[i], prompt_version) for i in ids_]),
    }
    for step in STEPS:
        _ask(step, alive, calls[step], max_retries, records)
        alive = [i for i in alive if not records[i]["status"]]
    for i in alive:
        conclude(records[i])
    return records


def is_request_failure(reason: str) -> bool:
    """Whether a reject reason says the request got no answer, rather than what the model said."""
    return reason.split(": ", 1)[-1].startswith(REQUEST_FAILED)
