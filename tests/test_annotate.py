"""Annotation: the paper's prompts, answer validation, and the resumable job (sidecar backend)."""

import json
import re
import subprocess
import sys

import pytest

from conftest import REPO
from empire.annotate import prompts
from empire.annotate.backends import Clip, SidecarBackend
from empire.annotate.parse import AnswerError, parse_caption, parse_label, parse_plan
from empire.annotate.pipeline import annotate_clips
from empire.annotate.table import read_annotations
from empire.data.schema import load_windows
from empire.data.synthetic import load_annotations

PAPER = REPO.parent / "shared" / "paper" / "empire-paper.tex"
GOOD_PLAN = ("<cot>1. First, the right hand reaches toward the red cube on the table. 2. The right hand closes "
             "its fingers around the cube and grasps it firmly. 3. Then the right hand lifts the cube and carries "
             "it to the plate. 4. Finally, the right hand places the cube on the plate and releases it, while the "
             "left hand stays idle.</cot>")


def _paper_prompt(title: str) -> str:
    """The quote block after a paragraph title in the appendix, LaTeX removed."""
    text = PAPER.read_text()
    block = text[text.index(title):]
    block = block[block.index(r"\begin{quote}") + len(r"\begin{quote}"):block.index(r"\end{quote}")]
    for latex, plain in ((r"\small\ttfamily\raggedright\sloppy", ""), (r"\medskip", ""), (r"\tok{cot}", "<cot>"),
                         (r"\tok{/cot}", "</cot>"), ("``", '"'), ("''", '"'), ("--", "-"), (r"\{caption\}", "{caption}"),
                         (r"\{motion plan\}", "{plan}")):
        block = block.replace(latex, plain)
    return " ".join(block.split())


@pytest.mark.parametrize("name,title", [("caption", "Caption generation (user prompt)"),
                                        ("plan", "Caption-grounded motion-plan construction"),
                                        ("consistency", "Caption--plan consistency labeling")])
def test_prompts_are_the_papers_verbatim(name, title):
    assert " ".join(prompts.load_prompt(name).split()) == _paper_prompt(title)


def test_prompt_filling():
    assert "Caption:\n{caption}" not in prompts.plan_prompt("Left hand: A. Right hand: None.")
    assert "Left hand: A. Right hand: None." in prompts.plan_prompt("Left hand: A. Right hand: None.")
    filled = prompts.consistency_prompt("CAP", "PLAN")
    assert "CAP" in filled and "PLAN" in filled and "{plan}" not in filled


def test_validators_accept_the_formats_and_name_what_is_wrong():
    assert parse_caption('"Left hand: Pick up the cup. Right hand: None."') == "Left hand: Pick up the cup. Right hand: None."
    assert parse_plan("  " + GOOD_PLAN + "\n") == GOOD_PLAN
    assert parse_label(" CONSISTENT\n") == "CONSISTENT" and parse_label("INCONSISTENT") == "INCONSISTENT"
    cases = [
        (parse_caption, "The person picks up a cup.", "not of the form"),
        (parse_plan, GOOD_PLAN.replace("<cot>", ""), "exactly one <cot>"),
        (parse_plan, "Sure! " + GOOD_PLAN, "text outside the <cot> tag"),
        (parse_plan, GOOD_PLAN + GOOD_PLAN, "exactly one <cot>"),
        (parse_plan, GOOD_PLAN.replace("2. The", "3. The"), "not numbered 1., 2., ... in order"),
        (parse_plan, "<cot>1. Reach. 2. Grasp. 3. Lift.</cot>", "words, needs 40 to 120"),
        (parse_plan, "<cot>1. " + "word " * 50 + "2. grasp.</cot>", "2 steps, needs 3 to 5"),
        (parse_label, "consistent", "not exactly CONSISTENT or INCONSISTENT"),
        (parse_label, "CONSISTENT, because the plan matches", "not exactly"),
    ]
    for parse, text, reason in cases:
        with pytest.raises(AnswerError, match=re.escape(reason)):
            parse(text)


def test_pipeline_statuses_retries_and_reasons(tmp_path):
    rows = [
        {"window_id": "a", "caption": "Left hand: None. Right hand: Pick up the cube.", "plan": GOOD_PLAN, "label": "CONSISTENT"},
        {"window_id": "b", "caption": "Left hand: None. Right hand: Pick up the cube.", "plan": GOOD_PLAN, "label": "INCONSISTENT"},
        {"window_id": "c", "caption": "the hands move", "plan": GOOD_PLAN, "label": "CONSISTENT"},
        {"window_id": "d", "caption": "Left hand: None. Right hand: Pick up the cube.", "plan": "1. reach", "label": "CONSISTENT"},
        {"window_id": "e", "caption": "Left hand: None. Right hand: Pick up the cube.", "plan": GOOD_PLAN, "label": "maybe"},
    ]
    sidecar = tmp_path / "annotations.jsonl"
    sidecar.write_text("".join(json.dumps(r) + "\n" for r in rows))
    backend = SidecarBackend(sidecar)
    records = {r["window_id"]: r for r in annotate_clips(backend, [Clip(w) for w in "abcdef"], max_retries=2)}
    assert [records[w]["status"] for w in "abcdef"] == ["consistent", "inconsistent", "rejected", "rejected",
                                                          "rejected", "rejected"]
    assert records["c"]["reject_reason"].startswith("caption: caption not of the form")
    assert records["d"]["reject_reason"].startswith("plan: plan needs exactly one <cot>")
    assert records["e"]["reject_reason"].startswith("label: label is 'maybe'")
    assert records["c"]["attempts"] == 3 and records["a"]["attempts"] == 3  # 1 + 2 retries; 3 steps once
    assert records["f"]["reject_reason"].startswith("caption:")  # no sidecar entry: an empty answer
    assert records["a"]["caption_raw"] == rows[0]["caption"] and records["a"]["prompt_versions"] == \
        "caption_v1,plan_v1,consistency_v1"


def _annotate(dataset, out, *extra):
    cmd = [sys.executable, str(REPO / "jobs" / "annotate.py"), "--config", "tiny", "--dataset", str(dataset),
           "--out", str(out), *extra]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=REPO, check=False)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done


def test_annotate_job_with_sidecar_resumes_and_merges(tmp_path, built_dataset, synthetic_root):
    out = tmp_path / "annotated"
    sidecar = f"annotate.sidecar_path={synthetic_root}"
    _annotate(built_dataset, out, sidecar, "annotate.part_windows=3")
    manifest = json.loads((out / "manifest.json").read_text())
    truth = load_annotations(synthetic_root)
    n = len(truth)
    assert manifest["counts"]["windows_in"] == n == manifest["counts"]["consistent"] == manifest["counts"]["windows_written"]
    assert manifest["models"]["consistency"] == "sidecar:assumed-consistent"
    merged = list(load_windows(out))
    assert {w["window_id"] for w in merged} == set(truth)
    for w in merged:
        assert w["caption"] == truth[w["window_id"]]["caption"] and w["plan"] == truth[w["window_id"]]["plan"]
        assert w["states"].shape == (61, 2, 51)
    assert (out / "statistics.json").exists()

    parts = sorted((out / "annotations").glob("part-*.parquet"))
    assert len(parts) == -(-n // 3)
    # Killed after some parts: the rerun annotates only what is missing.
    parts[-1].unlink()
    missing = n - len(read_annotations(out / "annotations"))
    done = _annotate(built_dataset, out, sidecar, "annotate.part_windows=3")
    assert f"{missing} to go" in done.stderr
    assert len(read_annotations(out / "annotations")) == n
    done = _annotate(built_dataset, out, sidecar)
    assert "0 to go" in done.stderr
    assert len(list((out / "annotations").glob("part-*.parquet"))) == len(parts)
    assert json.loads((out / "manifest.json").read_text())["counts"] == manifest["counts"]
