"""Caption -> plan -> consistency for a batch of windows, with validation and retries.

Every window ends in exactly one status: `consistent`, `inconsistent` or `rejected` (with the
reason of the step that failed after `1 + max_retries` attempts). Nothing is dropped.
"""

from __future__ import annotations

from collections.abc import Callable

from empire.annotate import prompts
from empire.annotate.backends import Clip
from empire.annotate.parse import AnswerError, parse_caption, parse_label, parse_plan


def _ask(step: str, ids: list[int], ask: Callable[[list[int]], list[str]], parse: Callable[[str], str],
         retries: int, records: list[dict]) -> None:
    """Ask for `ids`, re-asking only the ones whose answers fail `parse`."""
    pending = list(ids)
    for attempt in range(1 + retries):
        if not pending:
            return
        answers = ask(pending)
        failed = []
        for i, raw in zip(pending, answers):
            r = records[i]
            r["attempts"] += 1
            if isinstance(raw, Exception):  # the backend could not get an answer at all
                r[f"{step}_raw"] = ""
                r["reject_reason"] = f"{step}: request failed ({raw})"
                failed.append(i)
                continue
            r[f"{step}_raw"] = raw
            try:
                r[step] = parse(raw)
                r["reject_reason"] = ""
            except AnswerError as e:
                r["reject_reason"] = f"{step}: {e}"
                failed.append(i)
        pending = failed
    for i in pending:
        records[i]["status"] = "rejected"


def annotate_clips(backend, clips: list[Clip], max_retries: int, prompt_version: int = 1,
                   unreadable: dict[str, str] | None = None) -> list[dict]:
    """One record per clip (docs/ANNOTATIONS.md). `unreadable` maps the ids of clips whose
    frames could not be read to the reason: they are rejected with it and nothing is asked."""
    ids = backend.model_ids
    records = [{
        "window_id": c.window_id, "caption_raw": "", "plan_raw": "", "label_raw": "", "caption": "", "plan": "",
        "label": "", "status": "", "reject_reason": "", "attempts": 0, "caption_model": ids["caption"],
        "plan_model": ids["plan"], "consistency_model": ids["consistency"],
        "prompt_versions": ",".join(prompts.prompt_id(n, prompt_version) for n in prompts.NAMES),
    } for c in clips]
    caption_prompt = prompts.caption_prompt(prompt_version)
    # A backend that can tell a window it knows nothing about (a sidecar without its entry) says
    # so, rather than letting the empty answer fail the caption's format check.
    absent = backend.absent([c.window_id for c in clips]) if hasattr(backend, "absent") else {}
    for i, c in enumerate(clips):
        if unreadable and c.window_id in unreadable:
            records[i].update(status="rejected", reject_reason=f"frames: {unreadable[c.window_id]}")
        elif c.window_id in absent:
            records[i].update(status="rejected", reject_reason=f"{backend.name}: {absent[c.window_id]}")
    everyone = [i for i in range(len(clips)) if not records[i]["status"]]
    _ask("caption", everyone, lambda ids_: backend.caption([clips[i] for i in ids_], caption_prompt),
         parse_caption, max_retries, records)
    alive = [i for i in everyone if not records[i]["status"]]
    _ask("plan", alive, lambda ids_: backend.plan(
        [clips[i] for i in ids_], [prompts.plan_prompt(records[i]["caption"], prompt_version) for i in ids_]),
        parse_plan, max_retries, records)
    alive = [i for i in alive if not records[i]["status"]]
    _ask("label", alive, lambda ids_: backend.consistency(
        [clips[i].window_id for i in ids_],
        [prompts.consistency_prompt(records[i]["caption"], records[i]["plan"], prompt_version) for i in ids_]),
        parse_label, max_retries, records)
    for i in alive:
        r = records[i]
        if not r["status"]:
            r["status"] = r["label"].lower()
    return records
