"""The README's main command, run as a user runs it (a subprocess), on a small synthetic set."""

import json
import subprocess
import sys

from conftest import REPO, run_job


def _run_demo(out, *extra):
    """As `make demo` does: a relative --out, from the folder it is relative to."""
    cmd = [sys.executable, str(REPO / "jobs" / "demo.py"), "--config", "tiny", "--out", out.name, *extra]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=out.parent)
    assert done.returncode == 0, done.stdout + done.stderr
    return done


def readme_snippets_run_on(demo):
    """Every ```python block of README.md, as written, each in a fresh namespace, from a folder
    where `runs/demo` is this demo's output (what a user has after `make demo`)."""
    import re

    blocks = re.findall(r"```python\n(.*?)```", (REPO / "README.md").read_text(), re.S)
    assert len(blocks) >= 5
    (demo.parent / "runs").mkdir()
    (demo.parent / "runs" / "demo").symlink_to(demo)
    script = "import sys\nfor i, code in enumerate(sys.argv[1:]):\n    print(f'--- block {i}', flush=True)\n" \
             "    exec(compile(code, f'README block {i}', 'exec'), {'__name__': '__main__'})\n"
    done = subprocess.run([sys.executable, "-c", script, *blocks], capture_output=True, text=True, timeout=300,
                          cwd=demo.parent)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert done.stdout.count("--- block") == len(blocks)


def test_demo_end_to_end_and_rerun_reuses_data(tmp_path):
    out = tmp_path / "demo"
    overrides = ["data.synthetic.recordings=3", "data.synthetic.width=96", "data.synthetic.height=54",
                 "stage1.max_steps=4", "stage2.max_steps=4"]  # learning is tested elsewhere; here the chain runs
    done = _run_demo(out, *overrides)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["recordings_seen"] == 3 and summary["windows"] >= 2
    # One vocabulary for what gave no window: skipped recordings and windows, frame spans in no episode.
    assert summary["recordings_skipped"] + summary["spans_left_out"] + summary["windows_skipped"] == \
        len(summary["skipped"])
    assert f"{summary['spans_left_out']} frame spans in no episode" in done.stdout
    c = summary["dataset"]
    assert c["recordings_quarantined"] == c["recordings_seen"] - c["recordings_used"]
    assert c["spans_left_out"] == summary["spans_left_out"] and "not_run" not in summary
    assert summary["annotated_windows_missing"] == [] and summary["unannotated_windows"] == []
    assert f"{summary['windows']} windows" in done.stdout
    assert (out / "config.yaml").exists()
    dataset = summary["dataset"]
    assert dataset["windows_written"] == summary["windows"]
    assert (out / "dataset" / "manifest.json").exists() and (out / "dataset" / "statistics.json").exists()
    assert "MANO fit error (mm)" in done.stdout
    assert summary["annotation"]["consistent"] == summary["windows"] == summary["annotation"]["windows_written"]

    stage1 = summary["stage1"]
    assert (out / "stage1" / "planner" / "planner.json").exists()
    assert stage1["planner"]["windows"] == summary["dataset"]["windows_by_split"]["test"]
    assert "Stage I planner:" in done.stdout and "chance" in done.stdout
    assert {"template", "slots"} <= set(stage1["planner"])  # synthetic data recognised from the relative --out
    cache = summary["plan_cache"]
    assert cache["plans_written"] == cache["windows_in"] == summary["windows"]  # train and held-out (tiny)
    assert "plan cache" in done.stdout
    stage2 = summary["stage2"]
    assert (out / "stage2" / "actor" / "actor.json").exists() and "Stage II actor:" in done.stdout
    assert stage2["windows"] == summary["dataset"]["windows_by_split"]["test"]
    assert set(stage2["mpjpe_mm"]) == {"plan", "null_condition", "constant_pose"} and stage2["line"] in done.stdout
    evaluation = summary["evaluation"]
    assert evaluation["num_windows"] == summary["dataset"]["windows_by_split"]["test"] and evaluation["k"] == 8
    assert evaluation["line"] in done.stdout and (out / "evaluation" / "metrics.json").exists()
    # The caption-only single stage, evaluated the same way, and the closing table.
    baseline = json.loads((out / "evaluation_caption_only" / "metrics.json").read_text())
    assert baseline["num_windows"] == evaluation["num_windows"] and baseline["k"] == 8
    assert json.loads((out / "caption_only" / "actor" / "actor.json").read_text())["condition_kind"] == "prefix"
    table = summary["comparison"]["table"]
    assert table in done.stdout and "caption-only (tiny): deployable" in table and "constant pose" in table
    assert sorted(n for n, _ in summary["comparison"]["deployable_order"]) == \
        ["EMPIRE (tiny)", "caption-only (tiny)", "constant pose"]
    # One real request to the served models (tests/test_serve.py checks the answer itself).
    served = summary["serve"]
    assert "served at http://127.0.0.1:" in done.stdout and served["plan"] and served["plan"] in done.stdout
    assert served["num_samples"] == 8 and served["seconds"]["total"] > 0
    # One .rrd (`empire predict` on a held-out window's video) and how to open it, relative to where make demo ran.
    # The demo's relative --out, made absolute before any worker sees it (empire.cli.absolute_paths).
    assert f"open its Rerun recording with: rerun {out / 'predict' / 'forecast.rrd'}" in done.stdout
    assert (out / "predict" / "forecast.rrd").stat().st_size > 0

    import mlflow

    mlflow.set_tracking_uri(f"sqlite:///{out / 'mlflow.db'}")
    run = mlflow.get_run(summary["mlflow_run_id"])
    assert run.data.metrics["windows"] == summary["windows"]
    assert run.data.metrics["dataset.windows_written"] == summary["windows"]
    assert run.data.metrics["fit_error_mm.right.mean"] > 0
    assert run.data.metrics["plan_cache.plans_written"] == cache["plans_written"]
    assert run.data.metrics["stage2.mpjpe_mm.plan"] == stage2["mpjpe_mm"]["plan"]
    assert run.data.params["data.window_frames"] == "150"

    readme_snippets_run_on(out)

    mp4 = next((out / "egodex").rglob("*.mp4"))
    before, rrd = mp4.stat().st_mtime_ns, (out / "predict" / "forecast.rrd").stat().st_mtime_ns
    # The rerun: the demo's `main` in this process (conftest.run_job), on the --out the first run
    # made absolute before any work (empire.cli.absolute_paths); with every step done it starts no Ray.
    done = run_job("demo.py", "--config", "tiny", "--out", str(out), *overrides)
    assert done.returncode == 0 and not done.ray, done.stdout[-3000:] + done.stderr[-3000:]
    assert "synthetic data already in" in done.stderr
    assert "0 recordings to build, 3 already built (of 3)" in done.stderr
    assert mp4.stat().st_mtime_ns == before
    assert "Stage I already finished" in done.stderr
    assert " already cached (of " in done.stderr
    assert "Stage II already finished" in done.stderr
    assert " already evaluated (of " in done.stderr
    # Serving and `empire predict` ran with these models already: their records are reused.
    assert f"serving already done with these models ({out / 'serve' / 'answer.json'}" in done.stderr
    assert f"empire predict already done with these models ({out / 'predict' / 'demo.json'}" in done.stderr
    assert json.loads((out / "summary.json").read_text())["serve"] == served
    assert (out / "predict" / "forecast.rrd").stat().st_mtime_ns == rrd
    stage1_run = json.loads((out / "stage1" / "mlflow_run.json").read_text())["run_id"]
    assert mlflow.get_run(stage1_run).data.metrics["eval.planner.windows"] == stage1["planner"]["windows"]


def test_demo_on_the_real_sample(tmp_path, sample_root, planner_bundle, actor_bundle, mano_dir):
    out = tmp_path / "demo"
    done = _run_demo(out, "--data-root", str(sample_root))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["windows"] == 2 and summary["recordings_skipped"] == 4
    assert summary["dataset"]["windows_written"] == 2
    assert "has no video (1.mp4 is missing)" in done.stdout
    # Real recordings carry no annotation: the demo says what it did not run, why, and what next.
    assert "annotation" not in summary and "not_run" in summary
    line = next(x for x in done.stdout.splitlines() if x.startswith("not run: annotation, Stage I"))
    assert "without captions and plans" in line and "jobs/annotate.py" in done.stdout

    # The evaluation runs on the real windows, with renders on the observation and the video (its
    # `main` in this process, conftest.run_job: a driver on the session's cluster).
    split = sample_root.name  # splits are folder names
    evaluated = run_job("evaluate.py", "--config", "tiny", "--dataset", str(out / "dataset"), "--planner",
                        str(planner_bundle), "--actor", str(actor_bundle), "--mano-dir", str(mano_dir),
                        "--out", str(tmp_path / "eval"), f"eval.splits=[{split}]")
    assert evaluated.returncode == 0, evaluated.stdout + evaluated.stderr
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["num_windows"] == 2 and metrics["mpjpe_mm"] > 0 and "evaluation (2 windows" in evaluated.stdout
    renders = sorted(p.name for p in (tmp_path / "eval" / "renders").glob("*.png"))
    assert len(renders) == 4 and sum(name.endswith("_video.png") for name in renders) == 2, renders
    assert len(list((tmp_path / "eval" / "renders").glob("*.mp4"))) == 2  # one per window, beside the video
