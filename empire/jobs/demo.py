"""The main job, end to end on the embedded default: `make demo` runs it.

    python jobs/demo.py --config tiny --out runs/demo [--data-root EGODEX_ROOT] [key=value ...]

Steps (each resumable: a rerun reuses what is already written):
  1. synthetic EgoDex-format recordings (skipped when --data-root points at real EgoDex data),
     a MANO-format stand-in (unless --mano-dir) and a tiny depth encoder (unless --depth-model);
  2. 5-second forecasting windows of every recording, with every skipped input and its reason;
  3. the window dataset through Ray Data (jobs/build_dataset.py): MANO fit, depth features,
     Parquet, manifest and normalisation statistics under OUT/dataset;
  4. captions and plans (jobs/annotate.py) from the synthetic ground truth (the `sidecar`
     backend), consistent windows merged under OUT/annotated (skipped on real data unless
     annotate.sidecar_path names an annotation file);
  5. Stage I (jobs/stage1.py): the planner trained on the annotated windows by Ray Train +
     DeepSpeed ZeRO on local workers, exported under OUT/stage1/planner, its decoded held-out
     plans scored against a chance baseline (OUT/stage1/eval.json);
  6. the plan cache (jobs/plan_cache.py): the frozen planner's own plan (and H_plan) for every
     training window (and, in the tiny preset, every held-out one), Stage II's condition, under
     OUT/plan_cache;
  7. Stage II (jobs/stage2.py): the actor trained on those plans by Ray Train + DeepSpeed,
     exported under OUT/stage2/actor, its held-out flow loss and K-sample MPJPE beside the
     constant pose and the null condition (OUT/stage2/eval.json);
  8. the evaluation (jobs/evaluate.py) of planner + actor on the held-out windows: best-of-K
     (oracle) and deployable MPJPE, wrist, finger-relative and FDE beside the constant pose, per
     task, predictions, plots and renders under OUT/evaluation;
  9. the caption-only single-stage baseline (the paper's VITRA row, configs/paper/
     table4_caption_only.yaml on this preset): VLM and actor trained together from the base VLM,
     no plan, no depth (jobs/stage2.py, OUT/caption_only), evaluated the same way
     (OUT/evaluation_caption_only); the closing table puts both beside the constant pose;
 10. serving (serve/app.py, docs/SERVING.md): planner and actor as Ray Serve deployments behind
     HTTP on 127.0.0.1, one real request (a held-out window's image, caption, intrinsics and
     current hands) answered with its plan, K trajectories and per-stage seconds, then shut down
     (OUT/serve/answer.json; a rerun with the same models reuses it, as it does step 11's);
 11. `empire predict` (empire/predict.py, docs/PREDICT.md) on one held-out window's recording: its
     video at the window's start, its caption, the recording's intrinsics and current hands ->
     OUT/predict/forecast.json, forecast.mp4 and forecast.rrd (a Rerun recording; the demo prints
     how to open it);
 12. a summary (`summary.json`) and an MLflow run with the counts.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from empire.cli import job_config, job_parser, start_ray
from empire.config import config_to_dict, load_config, row_overrides
from empire.cluster import preflight
from empire.depth.encoder import check_depth_model
from empire.errors import Checks, user_errors
from empire.hands.mano import check_mano_dir
from empire.data.synthetic import generate, load_annotations
from empire.data.windows import iter_windows, summarize
from empire.eval.tables import comparison, markdown, ordering
from empire.tracking import mlflow_run
from empire.jobs.annotate import annotate
from empire.jobs.build_dataset import build, quarantine_line, recordings
from empire.jobs.plan_cache import plan_cache
from empire.jobs.stage1 import stage1
from empire.jobs.evaluate import evaluate
from empire.eval.report import summary_line as evaluation_line
from empire.jobs.stage2 import stage2, summary_line

logger = logging.getLogger("empire.demo")
CAPTION_ONLY = Path(__file__).resolve().parents[2] / "configs" / "paper" / "table4_caption_only.yaml"


def synthetic_data(cfg, out: Path) -> Path:
    """Generate the synthetic recordings once; a rerun with the same settings reuses them."""
    root = out / "egodex"
    marker = root / "synthetic.json"
    wanted = config_to_dict(cfg.data.synthetic)
    if marker.exists() and json.loads(marker.read_text()).get("config") == wanted:
        logger.info("synthetic data already in %s", root)
        return root
    summary = generate(root, cfg.data.synthetic, cfg.data)
    marker.write_text(json.dumps({**summary, "config": wanted}, indent=2))
    return root


def stand_in_mano(out: Path) -> Path:
    """The project's MANO-format stand-in (real MANO is licence-gated: pass --mano-dir)."""
    from empire.standins.mano import write_synthetic_mano

    folder = out / "mano"
    if not (folder / "MANO_LEFT.pkl").exists():
        write_synthetic_mano(folder)
    return folder


def tiny_depth_encoder(cfg, out: Path) -> Path:
    from empire.standins.depth import save_tiny_depth_encoder

    folder = out / "depth_encoder"
    if not (folder / "config.json").exists():
        save_tiny_depth_encoder(folder, cfg.planner.depth_feature_dim, cfg.planner.depth_grid)
    return folder


def already_done(record: Path, inputs: dict, what: str, outputs: tuple[Path, ...] = ()) -> dict | None:
    """What `record` (a step's JSON beside its outputs: {"inputs", "result"}) holds when it was
    made from these `inputs` (the fingerprints of the models and the window it used) and its
    `outputs` are all there, else None: a rerun of a finished demo does not serve or predict
    again with the same models."""
    if record.is_file() and all(p.is_file() for p in outputs):
        made = json.loads(record.read_text())
        if made.get("inputs") == inputs:
            logger.info("%s already done with these models (%s; remove it to redo)", what, record)
            return made["result"]
    return None


def step_inputs(out: Path, mano_dir: str, depth_model: str, window_id: str) -> dict:
    from empire.provenance import asset, fingerprint, mano_asset

    return {"planner": fingerprint(out / "stage1" / "planner"), "actor": fingerprint(out / "stage2" / "actor"),
            "mano": mano_asset(mano_dir), "depth_model": asset(depth_model), "window_id": window_id}


def serve_one_request(out: Path, mano_dir: str, depth_model: str) -> dict:
    """Serve the demo's planner and actor (serve/config.yaml's deployments, on a free loopback
    port), send one held-out window as a client would, shut Serve down; -> the answer's gist,
    also in OUT/serve/answer.json (a rerun with the same models reuses it)."""
    import socket

    import numpy as np
    import yaml
    from ray import serve as ray_serve

    from empire.data.schema import load_windows
    from serve.app import build_app
    from serve.client import Client

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args = yaml.safe_load((Path(__file__).resolve().parents[2] / "serve" / "config.yaml").read_text())
    args = {**args["applications"][0]["args"], "planner": str(out / "stage1" / "planner"),
            "actor": str(out / "stage2" / "actor"), "mano_dir": str(mano_dir), "depth_model": str(depth_model)}
    window = next(iter(load_windows(out / "annotated", split="test",
                                    columns=["window_id", "image_jpeg", "intrinsics", "caption", "states", "valid"])))
    record, inputs = out / "serve" / "answer.json", step_inputs(out, mano_dir, depth_model, window["window_id"])
    if (result := already_done(record, inputs, "serving")) is not None:
        return result
    hands = {side: {"mano": np.asarray(window["states"][0][h]).tolist()}
             for h, side in enumerate(("left", "right")) if window["valid"][0][h]}
    start_ray()  # a rerun whose stages had nothing to do has not connected yet
    ray_serve.start(http_options={"host": "127.0.0.1", "port": port})
    try:
        ray_serve.run(build_app(args), name="empire", route_prefix="/")
        client = Client(f"http://127.0.0.1:{port}")
        client.wait_ready(timeout=600)
        answer = client.forecast(window["image_jpeg"], window["caption"], intrinsics=np.asarray(window["intrinsics"]),
                                 hand_state=hands, num_samples=8)
    finally:
        ray_serve.shutdown()
    result = {"url": f"http://127.0.0.1:{port}", "window_id": window["window_id"], "caption": window["caption"],
              "plan": answer["plan"], "num_samples": answer["num_samples"], "deployable": answer["deployable"],
              "seconds": answer["seconds"]}
    record.parent.mkdir(parents=True, exist_ok=True)
    record.write_text(json.dumps({"inputs": inputs, "result": result}, indent=2))
    return result


def predict_one_window(out: Path, root: Path, mano_dir: str, depth_model: str) -> dict:
    """`empire predict` on the first held-out window's recording, as a user with its video runs it
    (OUT/predict; OUT/predict/demo.json records the models it used: a rerun with them reuses it)."""
    import cv2
    import numpy as np

    from empire.data.egodex import read_recording
    from empire.data.schema import load_windows
    from empire.predict import FILES, predict

    window = next(iter(load_windows(out / "annotated", split="test", columns=[
        "window_id", "split", "recording", "start_frame", "caption", "states", "valid"])))
    record, inputs = out / "predict" / "demo.json", step_inputs(out, mano_dir, depth_model, window["window_id"])
    if (result := already_done(record, inputs, "empire predict",
                               tuple(out / "predict" / name for name in FILES.values()))) is not None:
        return result
    hdf5 = next(p for p in (Path(root) / window["split"] / window["recording"], Path(root) / window["recording"])
                if p.exists())
    capture = cv2.VideoCapture(str(hdf5.with_suffix(".mp4")))
    fps = capture.get(cv2.CAP_PROP_FPS)
    capture.release()
    with read_recording(hdf5) as rec:
        intrinsics = np.asarray(rec.intrinsics)
    hands = {side: {"mano": np.asarray(window["states"][0][h]).tolist()}
             for h, side in enumerate(("left", "right")) if window["valid"][0][h]}
    done = predict(window["caption"], planner=out / "stage1" / "planner", actor=out / "stage2" / "actor",
                   mano_dir=mano_dir, depth_model=depth_model, video=hdf5.with_suffix(".mp4"),
                   at=int(window["start_frame"]) / fps, intrinsics=intrinsics, hands=hands, out=out / "predict")
    result = {"window_id": window["window_id"], **{name: str(path) for name, path in done.files.items()},
              "plan": done.answer["plan"]}
    record.write_text(json.dumps({"inputs": inputs, "result": result}, indent=2))
    return result


@user_errors("jobs/demo.py")
def main(argv: list[str] | None = None) -> dict:
    parser = job_parser(__doc__)
    parser.add_argument("--out", type=Path, default=Path("runs/demo"))
    parser.add_argument("--data-root", type=Path, help="real EgoDex data instead of synthetic")
    parser.add_argument("--mano-dir", type=Path, help="the MANO model folder (default: a generated stand-in)")
    parser.add_argument("--depth-model", type=Path, help="depth encoder checkpoint (default: a tiny random one)")
    args = parser.parse_args(argv)
    cfg = job_config(args)
    checks = Checks()  # every shortfall in one message, before anything is written into --out
    if args.data_root:
        with checks:
            recordings(args.data_root)
    if args.mano_dir:
        with checks:
            check_mano_dir(str(args.mano_dir), "--mano-dir")
    if args.depth_model:
        with checks:
            check_depth_model(str(args.depth_model), "--depth-model")
    preflight(checks, "build_dataset", cfg, script="jobs/demo.py")  # the build's pools: the later stages ask less
    args.out.mkdir(parents=True, exist_ok=True)
    # Every stage logs into one MLflow store: the demo's SQLite file unless a server is named.
    if not (os.environ.get("MLFLOW_TRACKING_URI") or cfg.tracking.tracking_uri):
        os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{args.out.resolve() / 'mlflow.db'}"

    root = args.data_root or synthetic_data(cfg, args.out)
    paths = [Path(root) / name for name in recordings(root)]
    logger.info("windowing %d recordings under %s", len(paths), root)
    results = list(iter_windows(paths, cfg.data, root=root))
    summary = {"data_root": str(root), **summarize(results)}
    if args.data_root is None:  # the synthetic ground truth names every window it made
        expected = set(load_annotations(root))
        made = {w.window_id for r in results for w in r.windows}
        summary["annotated_windows_missing"] = sorted(expected - made)
        summary["unannotated_windows"] = sorted(made - expected)

    mano_dir = args.mano_dir or cfg.hands.mano_dir or stand_in_mano(args.out)
    depth_model = args.depth_model or cfg.planner.depth_encoder or tiny_depth_encoder(cfg, args.out)
    manifest = build(cfg, root, args.out / "dataset", str(mano_dir), str(depth_model))
    summary["dataset"] = {"path": str(args.out / "dataset"), **manifest["counts"], "fit_error_mm": manifest["fit_error_mm"]}
    sidecar = cfg.annotate.sidecar_path or ("" if args.data_root else str(root))
    if not sidecar:
        summary["not_run"] = {
            "stages": "annotation, Stage I, plan cache, Stage II, evaluation, serving",
            "why": f"the recordings under {root} come without captions and plans, and this demo annotates only "
                   f"from a sidecar (annotate.sidecar_path); a VLM annotation of real video is a job of its own",
            "next": f".venv/bin/python jobs/annotate.py --config {args.config} --dataset {args.out / 'dataset'} "
                    f"--out {args.out / 'annotated'} annotate.backend=transformers (or openai, vllm; README "
                    f"'Annotation'), then jobs/stage1.py --dataset {args.out / 'annotated'}; or rerun this demo "
                    f"with annotate.sidecar_path=ANNOTATIONS.jsonl"}
    if sidecar:
        ann_cfg = load_config(args.config, [*args.overrides, f"annotate.sidecar_path={sidecar}"])
        summary["annotation"] = annotate(ann_cfg, args.out / "dataset", args.out / "annotated")["counts"]

        if not summary["annotation"]["windows_written"]:
            summary["not_run"] = {
                "stages": "Stage I, plan cache, Stage II, evaluation, serving",
                "why": f"no window of {args.out / 'dataset'} got a consistent annotation from {sidecar} "
                       f"({summary['annotation']['rejected']} rejected, {summary['annotation']['inconsistent']} "
                       f"inconsistent; reasons in {args.out / 'annotated' / 'manifest.json'})",
                "next": "give annotate.sidecar_path a file with entries for these windows (docs/ANNOTATIONS.md)"}
        else:
            result = stage1(ann_cfg, args.out / "annotated", args.out / "stage1")
            summary["stage1"] = {"bundle": str(args.out / "stage1" / "planner"),
                                 **{k: result[k] for k in ("planner", "chance") if k in result}}
            cached = plan_cache(ann_cfg, args.out / "annotated", args.out / "stage1" / "planner", args.out / "plan_cache")
            summary["plan_cache"] = {"path": str(args.out / "plan_cache"), **cached["counts"]}
            evaluation = stage2(ann_cfg, args.out / "annotated", args.out / "stage1" / "planner", args.out / "stage2",
                                args.out / "plan_cache", str(mano_dir))
            summary["stage2"] = {"bundle": str(args.out / "stage2" / "actor"), "line": summary_line(evaluation),
                                 **{k: evaluation[k] for k in ("windows", "flow_loss") if k in evaluation}}
            metrics = evaluate(ann_cfg, args.out / "annotated", args.out / "stage1" / "planner",
                               args.out / "stage2" / "actor", str(mano_dir), args.out / "evaluation")
            summary["evaluation"] = {"path": str(args.out / "evaluation"), "line": evaluation_line(metrics),
                                     **{k: metrics[k] for k in ("mpjpe_mm", "num_windows", "k", "s_per_window")},
                                     "deployable_mpjpe_mm": metrics["deployable"]["mpjpe_mm"],
                                     "constant_pose_mpjpe_mm": metrics["constant_pose"]["mpjpe_mm"]}
            # The caption-only baseline: the row's own fields on this preset (its data stay the demo's).
            co_cfg = load_config(args.config, [*args.overrides, f"annotate.sidecar_path={sidecar}",
                                               *row_overrides(CAPTION_ONLY, skip=("data.",))])
            stage2(co_cfg, args.out / "annotated", None, args.out / "caption_only", None, str(mano_dir))
            baseline = evaluate(co_cfg, args.out / "annotated", args.out / "caption_only" / "planner",
                                args.out / "caption_only" / "actor", str(mano_dir), args.out / "evaluation_caption_only")
            methods = {"EMPIRE (tiny)": metrics, "caption-only (tiny)": baseline}
            summary["comparison"] = {"table": markdown(comparison(methods)),
                                     "deployable_order": ordering(methods, "deployable"),
                                     "oracle_order": ordering(methods, "oracle")}
            summary["caption_only"] = {"bundle": str(args.out / "caption_only" / "actor"),
                                       "mpjpe_mm": baseline["mpjpe_mm"],
                                       "deployable_mpjpe_mm": baseline["deployable"]["mpjpe_mm"]}
            summary["serve"] = serve_one_request(args.out, str(mano_dir), str(depth_model))
            summary["predict"] = predict_one_window(args.out, root, str(mano_dir), str(depth_model))
            if "motion" in evaluation:  # the deployable (medoid) MPJPE, in metrics.json's words
                motion = evaluation["motion"]
                summary["stage2"]["mpjpe_mm"] = {"plan": motion["plan"]["deployable"]["mpjpe_mm"],
                                                 "null_condition": motion["null_condition"]["deployable"]["mpjpe_mm"],
                                                 "constant_pose": motion["plan"]["constant_pose"]["mpjpe_mm"]}

    with mlflow_run(cfg, args.out, run_name="demo") as run:
        import mlflow

        mlflow.log_metrics({k: summary[k] for k in ("recordings_seen", "recordings_used", "episodes",
                                                    "windows", "recordings_skipped", "spans_left_out", "windows_skipped")})
        mlflow.log_metrics({f"dataset.{k}": v for k, v in manifest["counts"].items() if isinstance(v, int)})
        if "stage2" in summary and "mpjpe_mm" in summary["stage2"]:
            mlflow.log_metrics({f"stage2.mpjpe_mm.{k}": v for k, v in summary["stage2"]["mpjpe_mm"].items()})
        for stage in ("annotation", "plan_cache", "evaluation", "caption_only"):
            if stage in summary:
                mlflow.log_metrics({f"{stage}.{k}": v for k, v in summary[stage].items() if isinstance(v, (int, float))})
        if "serve" in summary:
            mlflow.log_metrics({f"serve.seconds.{k}": v for k, v in summary["serve"]["seconds"].items()})
        for side, stats in manifest["fit_error_mm"].items():
            if stats["mean"] is not None:
                mlflow.log_metrics({f"fit_error_mm.{side}.mean": stats["mean"], f"fit_error_mm.{side}.p95": stats["p95"]})
        summary["mlflow_run_id"] = run.info.run_id
        (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
        mlflow.log_artifact(str(args.out / "summary.json"))

    print(f"{summary['recordings_seen']} recordings -> {summary['windows']} windows "
          f"({summary['windows_by_split']}); skipped {summary['recordings_skipped']} recordings and "
          f"{summary['windows_skipped']} windows; {summary['spans_left_out']} frame spans in no episode")
    for s in summary["skipped"]:
        print(f"  {s['window_id'] or s['source']}: {s['reason']}")
    d = summary["dataset"]
    print(f"dataset {d['path']}: {d['windows_written']} windows {d['windows_by_split']}, "
          f"{quarantine_line(d)}; MANO fit error (mm) "
          + ", ".join(f"{s} mean {v['mean']:.2f} p95 {v['p95']:.2f}" for s, v in d["fit_error_mm"].items() if v["mean"]))
    if "not_run" in summary:
        print(f"not run: {summary['not_run']['stages']}: {summary['not_run']['why']}\n  next: {summary['not_run']['next']}")
    if "annotation" in summary:
        a = summary["annotation"]
        print(f"annotation: {a['consistent']} consistent, {a['inconsistent']} inconsistent, {a['rejected']} rejected; "
              f"{a['windows_written']} windows under {args.out / 'annotated'}")
    if "stage1" in summary:
        s1 = summary["stage1"]
        line = f"Stage I planner: {s1['bundle']}"
        if "planner" in s1:
            line += "; held-out plans " + ", ".join(
                f"{k} {s1['planner'][k]:.2f} (chance {s1['chance'][k]:.2f})"
                for k in ("template", "slots", "word_similarity", "exact") if k in s1["planner"])
        print(line)
    if "plan_cache" in summary:
        p = summary["plan_cache"]
        print(f"plan cache {p['path']}: {p['plans_written']} plans of {p['windows_in']} windows {p['plans_by_split']} "
              f"({p['closed']} closed, {p['mean_plan_tokens']:.1f} tokens on average), {p['windows_quarantined']} quarantined")
    if "stage2" in summary:
        print(f"Stage II actor: {summary['stage2']['bundle']}")
        print(summary["stage2"]["line"])
    if "evaluation" in summary:
        e = summary["evaluation"]
        print(f"{e['line']}\n  table: {e['path']}/metrics.json, per_task.csv, plots/, renders/")
    if "comparison" in summary:
        c = summary["comparison"]
        print(f"held-out synthetic windows, K = {summary['evaluation']['k']}:\n{c['table']}")
        print("deployable MPJPE order: " + " < ".join(f"{n} {v:.1f}" for n, v in c["deployable_order"]))
    if "serve" in summary:
        r = summary["serve"]
        print(f"served at {r['url']} (Ray Serve, then shut down): POST /v1/forecast for {r['window_id']} "
              f"(\"{r['caption']}\") -> plan: {r['plan']}\n  {r['num_samples']} trajectories, deployable "
              f"{r['deployable']}; seconds " + ", ".join(f"{k} {v:.3f}" for k, v in r["seconds"].items()))
    if "predict" in summary:
        r = summary["predict"]
        print(f"empire predict on {r['window_id']}'s video: {r['forecast']}, {r['video']}\n"
              f"  open its Rerun recording with: rerun {r['recording']}")
    print(f"summary: {args.out / 'summary.json'}; MLflow run {summary['mlflow_run_id']}")
    return summary


if __name__ == "__main__":
    main()
