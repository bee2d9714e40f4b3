"""Annotation: the paper's prompts, answer validation, and the resumable job (sidecar backend)."""

import json
import re
from collections import Counter
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import REPO, kill_after_first_part, run_job, windows_in_parts
from empire.annotate import prompts
from empire.annotate.backends import BackendUnavailable, Clip, SidecarBackend
from empire.annotate.parse import AnswerError, parse_caption, parse_label, parse_plan
from empire.annotate.pipeline import annotate_clips, is_request_failure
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
    assert records["f"]["reject_reason"] == f"sidecar: the window has no entry in the sidecar {sidecar}"
    assert records["f"]["attempts"] == 0  # nothing was asked
    assert records["a"]["caption_raw"] == rows[0]["caption"] and records["a"]["prompt_versions"] == \
        "caption_v1,plan_v1,consistency_v1"


def _annotate(dataset, out, *extra):
    """jobs/annotate.py run to its end, its `main` in this process (conftest.run_job: a driver on
    the session's cluster, as a user's script that calls it; the killed runs are subprocesses)."""
    done = run_job("annotate.py", "--config", "tiny", "--dataset", str(dataset), "--out", str(out), *extra)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done


def _rerun(cmd: list[str]):
    """The command line of a killed run (python jobs/annotate.py ...), run again to its end by
    conftest.run_job."""
    assert cmd[1] == str(REPO / "jobs" / "annotate.py")
    return run_job("annotate.py", *cmd[2:])


def test_annotate_job_with_sidecar_resumes_and_merges(tmp_path, annotated_dataset, built_dataset, synthetic_root,
                                                     tiny_config):
    """The session's annotation (conftest.annotated_dataset: the sidecar backend on the session's
    build, the preset's part size) checked, then rerun on a copy of it: a part whose summary is
    lost is redone once, and a rerun at another part size finds nothing to do."""
    import shutil

    out = tmp_path / "annotated"
    shutil.copytree(annotated_dataset, out)
    sidecar = f"annotate.sidecar_path={synthetic_root}"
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

    summaries = [json.loads(p.read_text()) for p in sorted((out / "parts").glob("*.json"))]
    part_windows = tiny_config.annotate.part_windows
    assert len(summaries) > 1 and all(sum(len(v) for v in p["windows"].values()) <= part_windows for p in summaries)
    assert len(list((out / "annotations").glob("part-*.parquet"))) == len(summaries)
    # A part whose summary is lost (killed between the writes): its files are deleted and its
    # windows annotated again, once (here in parts of 3); the others are not redone.
    lost = sorted((out / "parts").glob("*.json"))[-1]
    missing = sum(len(v) for v in json.loads(lost.read_text())["windows"].values())
    kept = {p: p.stat().st_mtime_ns for p in (out / "parts").glob("*.json") if p != lost}
    lost.unlink()
    done = _annotate(built_dataset, out, sidecar, "annotate.part_windows=3")
    assert f"{missing} to go" in done.stderr and "an interrupted write" in done.stderr
    assert {p: p.stat().st_mtime_ns for p in kept} == kept
    redone = sorted((out / "parts").glob("*.json"))
    assert len(redone) == len(kept) + -(-missing // 3)  # annotate.part_windows=3
    assert len(read_annotations(out / "annotations")) == n
    assert {w["window_id"] for w in load_windows(out, columns=["window_id"])} == set(truth)
    files = sorted((out / "annotations").glob("part-*.parquet"))
    done = _annotate(built_dataset, out, sidecar)  # the preset's part size again
    assert "0 to go" in done.stderr
    assert sorted((out / "annotations").glob("part-*.parquet")) == files
    assert json.loads((out / "manifest.json").read_text())["counts"] == {**manifest["counts"], "parts": len(redone)}


@pytest.fixture(scope="module")
def tiny_qwen(tmp_path_factory):
    from empire.standins.annotation import save_tiny_qwen3, save_tiny_qwen_vl

    root = tmp_path_factory.mktemp("qwen")
    return save_tiny_qwen_vl(root / "vl"), save_tiny_qwen3(root / "llm")


def test_the_transformers_backends_calls_on_real_frames_are_validated(tiny_qwen):
    """The transformers backend's three calls on a batch of two, in this process (the job below
    runs them one window at a time), answers validated as a job validates them."""
    from empire.annotate.backends import TransformersBackend

    vl, llm = tiny_qwen
    backend = TransformersBackend(str(vl), str(llm), max_new_tokens=16)
    frames = [np.zeros((36, 64, 3), np.uint8) + i for i in range(3)]
    clips = [Clip("a", frames), Clip("b", frames[:2])]
    captions = backend.caption(clips, prompts.caption_prompt())
    assert len(captions) == 2 and all(isinstance(x, str) for x in captions)
    plans = backend.plan(clips, [prompts.plan_prompt("Left hand: A. Right hand: None.")] * 2)
    labels = backend.consistency(["a", "b"], [prompts.consistency_prompt("c", "p")] * 2)
    assert len(plans) == len(labels) == 2 and all(isinstance(x, str) for x in plans + labels)
    for plan in plans:
        with pytest.raises(AnswerError):
            parse_plan(plan)


def test_a_killed_annotation_resumes_with_every_window_once_and_rejects_garbage_with_reasons(tmp_path, built_dataset,
                                                                                           tiny_qwen):
    """The transformers backend end to end, as a user whose first run died: killed after its
    first part, resumed; then every claim about the whole run on the resumed output (a random
    VLM's answers are garbage, each window rejected with its reason after its retries)."""
    vl, llm = tiny_qwen
    out = tmp_path / "killed"
    cmd = [sys.executable, str(REPO / "jobs" / "annotate.py"), "--config", "tiny", "--dataset", str(built_dataset),
           "--out", str(out), "annotate.backend=transformers", f"annotate.caption_model={vl}",
           f"annotate.consistency_model={llm}", "annotate.max_new_tokens=16", "annotate.frame_width=64",
           "annotate.batch_size=1", "annotate.part_windows=2"]  # parts one by one
    before = kill_after_first_part(cmd, out, "manifest.json")
    done_before = windows_in_parts(before)

    done = _rerun(cmd)
    assert done.returncode == 0, done.stderr[-3000:]
    manifest = json.loads((out / "manifest.json").read_text())
    n = manifest["counts"]["windows_in"]
    assert f"{n} windows, {done_before} already annotated, {n - done_before} to go" in done.stderr
    annotated = sum(int(k) for k in re.findall(r"written: (\d+) windows annotated", done.stderr))
    assert annotated == n - done_before > 0
    assert {p: p.stat().st_mtime_ns for p in before} == before  # finished parts are not redone
    records = read_annotations(out / "annotations")
    ids = [w for p in out.glob("annotations/*.parquet") for w in pq.read_table(p).column("window_id").to_pylist()]
    assert len(ids) == len(set(ids)) == len(records) == n == manifest["counts"]["annotated"]
    assert all(r["status"] == "rejected" and r["attempts"] == 3 for r in records.values())  # a random VLM
    assert manifest["counts"]["rejected"] == n and manifest["counts"]["windows_written"] == 0  # annotated == n above
    assert manifest["models"] == {"caption": str(vl), "plan": str(vl), "consistency": str(llm)}
    assert all(r["reject_reason"].startswith("caption: caption not of the form") and r["caption_raw"]
               for r in records.values())


@pytest.fixture(scope="module")
def openai_server(tiny_qwen):
    """A real OpenAI-compatible server on loopback: `transformers serve` with the tiny Qwen3."""
    import os
    import socket
    import time
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cli = os.path.join(os.path.dirname(sys.executable), "transformers")
    server = subprocess.Popen([cli, "serve", str(tiny_qwen[1]), "--host", "127.0.0.1", "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(120):
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2)
                break
            except OSError:
                if server.poll() is not None:
                    pytest.fail("transformers serve exited")
                time.sleep(1)
        else:
            pytest.fail("transformers serve did not come up in 120 s")
        yield f"http://127.0.0.1:{port}/v1"
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_openai_backend_against_a_real_server(tmp_path, built_dataset, tiny_qwen, openai_server):
    llm = tiny_qwen[1]
    out = tmp_path / "openai"
    _annotate(built_dataset, out, "annotate.backend=openai", f"annotate.openai_base_url={openai_server}",
              f"annotate.caption_model={llm}", f"annotate.consistency_model={llm}", "annotate.max_new_tokens=16",
              "annotate.frame_width=64", "annotate.max_concurrency=4")
    records = read_annotations(out / "annotations")
    assert records and all(r["status"] == "rejected" and r["caption_raw"] for r in records.values())
    assert all(r["reject_reason"].startswith("caption: caption not of the form") for r in records.values())

    from empire.annotate.backends import OpenAIBackend

    backend = OpenAIBackend(openai_server, str(llm), str(llm), max_new_tokens=8)
    assert all(isinstance(x, str) for x in backend.consistency(["a", "b", "c"], ["p1", "p2", "p3"]))
    # A server that cannot be reached is no verdict on the window: the batch fails, naming the URL.
    dead = OpenAIBackend("http://127.0.0.1:9/v1", "m", "m", retries=1, timeout_s=2)
    with pytest.raises(BackendUnavailable, match=re.escape("127.0.0.1:9/v1/chat/completions did not answer in 2 tries")):
        annotate_clips(dead, [Clip("x", [np.zeros((8, 8, 3), np.uint8)])], max_retries=0)


class ScriptedChat:
    """A real OpenAI-compatible chat server on loopback whose answers are a fixed function of
    the request, standing in for a VLM that gives valid answers (the tiny random Qwen models give
    none, so their windows all stop at the caption). By a hash of the request: about one caption
    in five and one plan in three fail their format check, a quarter of the pairs are labelled
    INCONSISTENT, and the first request of every fourth caption is answered 503 (retried by the
    clients). Each answer takes `delay_s`, as a model's would, so that a job's parts come one
    by one rather than all at once. It counts the requests of each step."""

    def __init__(self, delay_s: float = 0.15):
        import threading
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        self.counts, self.seen, self.lock = {"caption": 0, "plan": 0, "label": 0, "503": 0}, set(), threading.Lock()
        self.delay_s = delay_s
        # Past this many requests in all, every request is answered 503 (a server that died).
        self.total, self.dead_after = 0, None
        chat = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                request = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                status, answer = chat.answer(request["messages"][0]["content"])
                body = json.dumps({"choices": [{"index": 0, "message": {"role": "assistant", "content": answer}}]}
                                  if status == 200 else {"error": "busy"}).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"

    def answer(self, content) -> tuple[int, str]:
        import hashlib
        import time

        parts = [{"type": "text", "text": content}] if isinstance(content, str) else content
        text = next(p["text"] for p in parts if p.get("type") == "text")
        images = [p["image_url"]["url"] for p in parts if p.get("type") == "image_url"]
        h = int(hashlib.sha256(json.dumps([text, images]).encode()).hexdigest(), 16)
        time.sleep(self.delay_s)
        step = ("caption" if text == prompts.caption_prompt() else
                "label" if not images else "plan")
        with self.lock:
            self.total += 1
            if self.dead_after is not None and self.total > self.dead_after:
                return 503, ""
            if step == "caption" and h % 4 == 3 and h not in self.seen:
                self.seen.add(h)
                self.counts["503"] += 1
                return 503, ""
            self.counts[step] += 1
        if step == "caption":
            return 200, "The hands move." if h % 5 == 0 else f"Left hand: None. Right hand: Pick up cube {h % 7}."
        if step == "plan":
            return 200, "1. Reach." if h % 3 == 0 else GOOD_PLAN
        return 200, "INCONSISTENT" if h % 4 == 0 else "CONSISTENT"


@pytest.fixture
def scripted_chat():
    chat = ScriptedChat()
    yield chat
    chat.server.shutdown()


# The `openai` backend's settings on a ScriptedChat (its answers a function of each request only).
SCRIPTED = ["annotate.caption_model=vl", "annotate.consistency_model=llm", "annotate.frame_width=64",
            "annotate.max_retries=0"]


@pytest.fixture(scope="module")
def scripted_reference(tmp_path_factory, built_dataset):
    """One healthy `openai`-backend run on a ScriptedChat of its own: the records every other
    run on a scripted server must equal (ScriptedChat's answers depend on the request alone, and
    its one-off 503s are retried), and how many requests (503s included) a whole run makes.
    Shared by the Ray Data chain's test and the dead backend's (one job run fewer)."""
    chat = ScriptedChat(delay_s=0.02)
    try:
        out = tmp_path_factory.mktemp("scripted_reference") / "openai"
        _annotate(built_dataset, out, "annotate.backend=openai", f"annotate.openai_base_url={chat.url}", *SCRIPTED)
        assert chat.counts["503"] > 0  # retried by the openai client
        return read_annotations(out / "annotations"), chat.total
    finally:
        chat.server.shutdown()


def test_ray_data_llm_chain_is_one_execution_equal_to_the_openai_backend_and_resumes(tmp_path, built_dataset,
                                                                                     scripted_chat, scripted_reference):
    """`ray_http` (Ray Data's HTTP processor; `vllm` differs only in the processor's engine): the
    three steps as processors in the job's one execution, killed after its first part and rerun.
    Every window is annotated once, and every record equals the `openai` backend's on the same
    answers (scripted_reference; asked once per step, as the chain asks)."""
    common = [f"annotate.openai_base_url={scripted_chat.url}", *SCRIPTED]
    expected, _ = scripted_reference
    statuses = Counter(r["status"] if r["status"] != "rejected" else r["reject_reason"].split(":")[0]
                       for r in expected.values())
    assert set(statuses) == {"consistent", "inconsistent", "caption", "plan"}, statuses  # every path is taken

    out = tmp_path / "ray_http"
    cmd = [sys.executable, str(REPO / "jobs" / "annotate.py"), "--config", "tiny", "--dataset", str(built_dataset),
           "--out", str(out), "annotate.backend=ray_http", "annotate.max_concurrency=1", "annotate.batch_size=1",
           "annotate.part_windows=2", *common]
    before = kill_after_first_part(cmd, out, "manifest.json")
    scripted_chat.counts.update(caption=0, plan=0, label=0)
    done = _rerun(cmd)
    assert done.returncode == 0, done.stderr[-3000:]
    n, done_before = len(expected), windows_in_parts(before)
    assert 0 < done_before < n
    assert f"{n} windows, {done_before} already annotated, {n - done_before} to go" in done.stderr
    assert {p: p.stat().st_mtime_ns for p in before} == before  # finished parts are not redone
    ids = [w for p in out.glob("annotations/*.parquet") for w in pq.read_table(p).column("window_id").to_pylist()]
    assert len(ids) == len(set(ids)) == n
    assert read_annotations(out / "annotations") == expected
    assert json.loads((out / "manifest.json").read_text())["counts"]["consistent"] == statuses["consistent"]
    assert {w["window_id"] for w in load_windows(out, columns=["window_id"])} == \
        {w for w, r in expected.items() if r["status"] == "consistent"}
    # The rerun asked only for its own windows, and a decided window asked nothing more.
    rest = [r for w, r in expected.items() if w not in {i for p in before for v in json.loads(p.read_text())[
        "windows"].values() for i in v}]
    assert scripted_chat.counts["caption"] == len(rest)
    assert scripted_chat.counts["plan"] == sum(r["caption"] != "" for r in rest)
    assert scripted_chat.counts["label"] == sum(r["plan"] != "" for r in rest)
    assert scripted_chat.counts["503"] > 0  # retried by the chain's processor (the openai client's: scripted_reference)


def test_a_backend_that_does_not_answer_stops_the_job_and_rejects_nothing(tmp_path, built_dataset, scripted_chat,
                                                                         scripted_reference):
    """A server that cannot be reached, or stops answering mid-run, ends the job (exit 3, one line
    naming the URL) and no window is rejected for it; the rerun once it answers annotates every
    window once, as a healthy server's run does (scripted_reference). Windows an older version
    rejected as `request failed` (the server unreachable) are asked again."""
    from conftest import _free_port

    common = ["annotate.backend=openai", *SCRIPTED, "annotate.http_retries=1", "annotate.part_windows=2",
              "annotate.batch_size=2"]
    at = f"annotate.openai_base_url={scripted_chat.url}"
    scripted_chat.delay_s = 0.02  # nothing here waits for parts to come one by one: where it dies counts requests
    expected, requests = scripted_reference

    def run(*extra):
        return run_job("annotate.py", "--config", "tiny", "--dataset", str(built_dataset), "--out", str(out),
                       *common, *extra)

    def stopped(done, url: str, why: str) -> None:
        assert done.returncode == 3 and "Traceback" not in done.stderr, done.stderr[-3000:]
        lines = [line for line in done.stderr.splitlines() if line.startswith("jobs/annotate.py:")]
        assert len(lines) == 1 and f"{url}/chat/completions {why}" in lines[0], done.stderr[-3000:]
        assert "rerun with the same --out" in lines[0]

    out = tmp_path / "annotated"
    closed = f"http://127.0.0.1:{_free_port()}/v1"
    # Refused at the job's probe, before any work and any write.
    stopped(run(f"annotate.openai_base_url={closed}"), closed, "did not answer in 2 tries")
    assert not out.exists()

    scripted_chat.dead_after = scripted_chat.total + requests // 2  # dies half-way through
    stopped(run(at), scripted_chat.url, "answered HTTP 503 2 times")
    written = read_annotations(out / "annotations") if (out / "annotations").exists() else {}
    assert not any(is_request_failure(r["reject_reason"]) for r in written.values())
    kept = {p: p.stat().st_mtime_ns for p in (out / "parts").glob("*.json")}
    assert 0 < len(kept) and not (out / "manifest.json").exists()

    scripted_chat.dead_after = None
    done = _annotate(built_dataset, out, at, *common)
    assert {p: p.stat().st_mtime_ns for p in kept} == kept  # what the stopped run wrote is kept
    assert read_annotations(out / "annotations") == expected
    ids = [w for p in out.glob("annotations/*.parquet") for w in pq.read_table(p).column("window_id").to_pylist()]
    assert len(ids) == len(set(ids)) == len(expected)

    # Records as versions before 2026-12 wrote them for an unreachable server: asked again.
    summary_file = next(p for p in sorted((out / "parts").glob("*.json")) if json.loads(p.read_text())["rejected"])
    summary = json.loads(summary_file.read_text())
    failed = summary["rejected"][0]["window_id"]
    old = "caption: request failed (http://127.0.0.1:9/v1/chat/completions unreachable after 4 tries: <urlopen error " \
          "[Errno 111] Connection refused>)"
    summary["rejected"][0]["reason"] = old
    summary_file.write_text(json.dumps(summary))
    table = pq.read_table(out / summary["files"]["annotations"])
    reasons = [old if w == failed else r for w, r in zip(table.column("window_id").to_pylist(),
                                                         table.column("reject_reason").to_pylist())]
    pq.write_table(table.set_column(table.schema.get_field_index("reject_reason"), "reject_reason",
                                    pa.array(reasons, pa.string())), out / summary["files"]["annotations"])
    before = scripted_chat.counts["caption"]
    done = _annotate(built_dataset, out, at, *common)
    assert "windows rejected because their request got no answer (an earlier run could not reach its server), " \
           "annotated again: 1" in done.stderr
    assert "1 to go" in done.stderr and scripted_chat.counts["caption"] == before + 1
    assert read_annotations(out / "annotations") == expected
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"]["annotated"] == manifest["counts"]["windows_in"] == len(expected)
