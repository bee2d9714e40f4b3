"""Evaluate plan-then-act on held-out windows: the paper's best-of-K protocol, per task, with renders.

    python jobs/evaluate.py --config tiny --dataset ANNOTATED --planner RUN/planner --actor RUN/actor \
        --mano-dir DIR --out OUT [--depth-model D] [key=value ...]
    .venv/bin/ray job submit --working-dir . -- "$PWD/.venv/bin/python" jobs/evaluate.py --config paper ...

One streaming Ray Data execution over every window shard (DATASET/windows/<split>/*.parquet,
splits eval.splits or data.test_splits) not yet evaluated: read (a task per shard) -> a pool of
eval.resources.workers inference actors (empire.eval.stage: the planner decodes each window's
plan once, the actor samples eval.num_samples trajectories from it with eval.euler_steps Euler
steps and guidance eval.cfg_scale) -> parts written by the workers, eval.part_windows windows
each: OUT/predictions.parquet/part-<id>.parquet, then OUT/parts/<id>.json (which marks its
windows done). A rerun leaves out every window a summary holds, so a killed evaluation resumes,
each window once; another planner, actor or protocol in the same OUT is refused. Then, from the
predictions alone (empire.eval.predictions): OUT/metrics.json, OUT/per_task.csv, OUT/plots/*.png
and OUT/renders/*.png (docs/EVALUATION.md), with eval.rerun=true also OUT/rerun/*.rrd (a Rerun
recording of each rendered window, empire.viz.rerun: docs/RERUN.md), all logged to MLflow.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from empire.cli import job_config, job_parser, start_ray  # noqa: E402
from empire.config import save_config  # noqa: E402
from empire.cluster import READ_CPUS, actor_pool, preflight  # noqa: E402
from empire.data.parts import read_parts, shard_stream, shards_to_do, write_summary  # noqa: E402
from empire.errors import Checks, UserError, user_errors  # noqa: E402
from empire.storage import RunFolder, Store, as_store, local_copy, location  # noqa: E402
from empire.models.bundle import planner_fingerprint  # noqa: E402
from empire.eval.analysis import difficulty, seen_unseen  # noqa: E402
from empire.eval.motion import medoid  # noqa: E402
from empire.eval.predictions import (  # noqa: E402
    STAGES,
    anchor_wrists,
    horizon_errors,
    load_predictions,
    per_window,
    records_to_table,
    score_predictions,
    window_record,
)
from empire.eval.stage import INPUT_COLUMNS, PREDICTION_FILES, EvaluateStage, PredictionWriter  # noqa: E402
from empire.images import decode_jpeg  # noqa: E402
from empire.tracking import flatten, mlflow_run  # noqa: E402

logger = logging.getLogger("empire.evaluate")


class Refused(UserError):
    """The inputs do not fit together; the message names them and the fix."""


def protocol(cfg, planner: str, actor: str) -> dict:
    """What makes two evaluations comparable: the models and the sampling protocol."""
    actor = local_copy(actor)
    weights = actor / "actor.safetensors"
    digest = hashlib.sha256((actor / "actor.json").read_bytes())
    with open(weights, "rb") as f:
        digest.update(f.read(1 << 20))
    return {"planner_fingerprint": planner_fingerprint(planner), "actor_fingerprint": digest.hexdigest()[:16],
            "k": cfg.eval.num_samples, "euler_steps": cfg.eval.euler_steps, "cfg_scale": cfg.eval.cfg_scale,
            "seed": cfg.eval.seed}


def trained_planner(actor: Path | str) -> str:
    """The planner bundle an actor bundle names (Stage II writes it into actor.json)."""
    meta = _local_bundle(actor, "--actor") / "actor.json"
    named = json.loads(meta.read_text()).get("planner") if meta.exists() else None
    if not named:
        raise Refused(f"--actor {actor} names no planner bundle{'' if meta.exists() else ' (no actor.json)'}; "
                      f"pass --planner")
    return named


def _local_bundle(where: str, flag: str) -> Path:
    """A bundle on this node (a URI copied once), or the refusal naming the argument."""
    try:
        return local_copy(where)
    except FileNotFoundError as e:
        raise Refused(f"{flag}: {e}") from None


def check_inputs(cfg, dataset: Store, planner: str, actor: str, mano_dir: str) -> list[str]:
    """The test shards of DATASET once the bundles, the MANO folder and the splits fit; every
    one that does not, one line each (empire.errors.Checks)."""
    from empire.hands.mano import check_mano_dir

    checks = Checks()
    local_planner = local_actor = None
    with checks:
        local_planner = _local_bundle(planner, "--planner")
        if not (local_planner / "planner.json").exists():
            raise Refused(f"--planner {planner} is not a planner bundle (no planner.json); jobs/stage1.py writes "
                          f"OUT/planner")
    with checks:
        local_actor = _local_bundle(actor, "--actor")
        if not (local_actor / "actor.json").exists():
            raise Refused(f"--actor {actor} is not an actor bundle (no actor.json); jobs/stage2.py writes OUT/actor")
    if not checks.failed:
        trained = json.loads((local_actor / "actor.json").read_text()).get("planner_fingerprint")
        fingerprint = planner_fingerprint(local_planner)
        with checks:
            if trained and trained != fingerprint:
                raise Refused(f"--actor {actor} was trained against planner {trained}, not --planner {planner} "
                              f"({fingerprint}); pass the planner it was trained with")
    with checks:
        check_mano_dir(mano_dir)
    splits = cfg.eval.splits or cfg.data.test_splits
    shards = [dataset.file_uri(f) for s in splits for f in dataset.list(f"windows/{s}", ".parquet")]
    with checks:
        if not shards:
            found = dataset.folders("windows")
            raise Refused(f"no windows of splits {list(splits)} under {dataset}/windows/ (found: {found or 'none'}); "
                          f"set eval.splits")
    checks.raise_any()
    return shards


def _stream(shards: list[str], skip: set[str], cfg, stage: dict, wanted: dict, out: Store):
    """The evaluation as one streaming Ray Data execution; yields one small row per part."""
    import ray

    resources = cfg.eval.resources
    ds = shard_stream(shards, INPUT_COLUMNS, skip, READ_CPUS)
    ds = ds.map_batches(EvaluateStage, fn_constructor_kwargs={**stage, "carry": ("path",)},
                        batch_size=cfg.eval.batch_size, compute=actor_pool(resources.workers, resources.max_workers),
                        num_cpus=resources.cpus, num_gpus=resources.gpus, batch_format="pyarrow")
    ds = ds.map_batches(PredictionWriter, fn_constructor_kwargs={"out": out, "protocol": wanted},
                        batch_size=cfg.eval.part_windows, compute=ray.data.ActorPoolStrategy(size=1), num_cpus=0,
                        batch_format="pyarrow")
    yield from ds.iter_rows()


def evaluate(cfg, dataset: Store | Path | str, planner: Path | str, actor: Path | str, mano_dir: str,
             out: Path | str, depth_model: str | None = None, reference: Path | str | None = None) -> dict:
    """Evaluate the planner and actor on DATASET into OUT; each of them, the bundles and the MANO
    folder a folder or a filesystem URI. The parts go to OUT itself; the report's files are
    written in OUT's local copy and uploaded at the end (empire.storage.RunFolder)."""
    dataset, planner, actor, mano_dir = as_store(dataset), location(planner), location(actor), location(mano_dir)
    folder = RunFolder(out)
    checks = Checks()  # every shortfall in one message, before any work and any write into OUT
    if depth_model:  # the inference actors load it, where an error comes back wrapped
        from empire.depth.encoder import check_depth_model

        with checks:
            check_depth_model(depth_model)
    shards, parts, wanted = [], [], None
    with checks:
        shards = check_inputs(cfg, dataset, planner, actor, mano_dir)
        wanted = protocol(cfg, planner, actor)
        if folder.store.is_dir("shards"):
            raise Refused(f"{folder.store} was written by an older version (shards/, one Ray Data execution per "
                          f"shard); evaluate into a new --out")
        parts = read_parts(folder.store, PREDICTION_FILES)
        for p in parts:  # never mix two evaluations
            if p["protocol"] != wanted:
                raise Refused(f"{folder.store} holds predictions of another evaluation (parts/{p['part']}.json: "
                              f"{p['protocol']}); this one is {wanted}: use a new --out")
    todo, skip, windows_in = shards_to_do(shards, parts)
    preflight(checks, "evaluate", cfg, needed=bool(todo))
    save_config(cfg, folder.path / "config.yaml")  # once every check has passed
    resources = cfg.eval.resources
    stage = {"planner": planner, "actor": actor, "mano_dir": mano_dir, "depth_model": depth_model,
             "k": cfg.eval.num_samples, "steps": cfg.eval.euler_steps, "cfg_scale": cfg.eval.cfg_scale,
             "seed": cfg.eval.seed, "use_gpu": resources.use_gpu, "bf16": cfg.eval.bf16,
             "threads": 0 if resources.use_gpu else max(1, int(resources.cpus))}
    if cfg.eval.rerun:  # the recordings show all K samples, which the predictions table does not keep
        from empire.viz.rerun import rendered_ids

        stage.update(record=rendered_ids(shards, cfg.eval.renders), samples_out=folder.store)
    logger.info("%d window shard%s to evaluate, %d already evaluated (of %d)%s", len(todo),
                "" if len(todo) == 1 else "s", len(shards) - len(todo), len(shards),
                f"; {len(skip)} windows of those to evaluate were scored by an earlier run" if skip else "")
    if todo:
        start_ray(progress_bars=True)
        started, scored = time.time(), 0
        for part in _stream(todo, skip, cfg, stage, wanted, folder.store):
            scored += int(part["scored"])
            logger.info("part %s written: %d windows scored, %d quarantined (%d windows scored so far, %.1f s)",
                        part["part"], part["scored"], part["quarantined"], scored, time.time() - started)
    metrics = report(cfg, dataset, folder, sum(windows_in.values()), wanted, reference)
    track(cfg, folder, metrics)
    return metrics


def track(cfg, folder: RunFolder, metrics: dict) -> None:
    """The evaluation's MLflow run (one per OUT: a rerun updates it): numbers and files; then
    the report's files go up to OUT when it is a URI."""
    import mlflow

    out, run_file = folder.path, folder.path / "mlflow_run.json"
    saved = folder.store.read_json("mlflow_run.json") if folder.store.is_file("mlflow_run.json") else {}
    run_id = saved.get("run_id")
    with mlflow_run(cfg, out, run_name="evaluate", run_id=run_id) as run:
        numbers = {k: v for k, v in flatten({k: v for k, v in metrics.items() if k != "per_task"}).items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool)}
        mlflow.log_metrics(numbers)
        for path in [out / "metrics.json", out / "per_task.csv", *sorted((out / "plots").glob("*.png")),
                     *sorted((out / "renders").glob("*.png")), *sorted((out / "rerun").glob("*.rrd"))]:
            mlflow.log_artifact(str(path), artifact_path=path.parent.name if path.suffix in (".png", ".rrd") else None)
        run_file.write_text(json.dumps({"run_id": run.info.run_id}))
    folder.push()


def score_external(cfg, dataset: Store | Path | str, predictions: Path | str, out: Path | str,
                   reference: Path | str | None = None) -> dict:
    """Another method's predictions, scored with the same code (docs/EVALUATION.md: an .npz with
    `window_ids` (n,) and `joints` (n, K, 60, 2, 21, 3), metres, camera frame of the observation)."""
    from empire.data.schema import load_windows

    dataset, folder, named = as_store(dataset), RunFolder(out), location(predictions)
    try:
        predictions = local_copy(predictions)
    except FileNotFoundError:
        predictions = Path(named)
    if not predictions.exists():
        raise Refused(f"--predictions {named} does not exist")
    data = np.load(predictions, allow_pickle=False)
    if "window_ids" not in data or "joints" not in data:
        raise Refused(f"--predictions {predictions} needs arrays window_ids (n,) and joints (n, K, 60, 2, 21, 3); "
                      f"it has {sorted(data.files)}")
    ids, joints = [str(w) for w in data["window_ids"]], np.asarray(data["joints"], np.float64)
    if joints.ndim != 6 or joints.shape[0] != len(ids) or joints.shape[2:] != (60, 2, 21, 3):
        raise Refused(f"--predictions {predictions}: joints have shape {joints.shape}, expected "
                      f"({len(ids)}, K, 60, 2, 21, 3)")
    order = cfg.eval.joint_order
    if order:
        if sorted(order) != list(range(21)):
            raise Refused(f"eval.joint_order must be a permutation of 0..20, got {list(order)}")
        remapped = np.empty_like(joints)
        remapped[..., list(order), :] = joints  # their joint j is our joint order[j]
        joints = remapped
    splits = cfg.eval.splits or cfg.data.test_splits
    columns = ["window_id", "task", "split", "joints", "arkit_joints", "valid"]
    windows = {w["window_id"]: w for s in splits if dataset.is_dir(f"windows/{s}")
               for w in load_windows(dataset, split=s, columns=columns)}
    unknown = [w for w in ids if w not in windows]
    if unknown:
        raise Refused(f"--predictions names {len(unknown)} windows that are not in {dataset} splits {list(splits)} "
                      f"(first: {unknown[0]})")
    records = []
    for window_id, samples in zip(ids, joints):
        row = windows[window_id]
        if cfg.eval.anchor_wrist:
            samples = anchor_wrists(samples, row["joints"][1:], row["valid"][1:])
        records.append(window_record(row, "", False, samples, medoid(samples), [0.0] * len(STAGES)))
    save_config(cfg, folder.path / "config.yaml")
    files = {"predictions": "predictions.parquet/external.parquet"}
    folder.store.write_table(records_to_table(records), files["predictions"])
    wanted = {"predictions": named, "k": int(joints.shape[1]), "anchor_wrist": cfg.eval.anchor_wrist,
              "joint_order": list(order)}
    write_summary(folder.store, {"part": "external", "protocol": wanted, "files": files, "windows": {"external": ids},
                        "quarantined": [], "not_predicted": sorted(set(windows) - set(ids))})
    metrics = report(cfg, dataset, folder, len(ids), {**wanted, "euler_steps": None, "cfg_scale": None}, reference)
    track(cfg, folder, metrics)
    return metrics


def training_tasks(dataset: Store, cfg) -> set[str]:
    """The tasks of the training splits (what makes a test task "seen")."""
    files = [f for s in cfg.data.train_splits for f in dataset.list(f"windows/{s}", ".parquet")]
    return {t for f in files for t in dataset.read_table(f, columns=["task"]).column("task").to_pylist()}


def analyses(rows: list[dict], per_task: dict, dataset: Store, cfg, reference: Path | str | None) -> dict:
    """Seen/unseen tasks, error against the horizon and, given a reference evaluation's
    metrics.json, the difficulty buckets of the paper's Table 3."""
    scores, tasks = [per_window(r) for r in rows], [r["task"] for r in rows]
    seen = training_tasks(dataset, cfg)
    out = {"seen_unseen": {c: seen_unseen(scores, tasks, seen, c) for c in ("oracle", "deployable")},
           "horizon_mpjpe_mm": {"oracle": horizon_errors(rows, "pred_joints").tolist(),
                                "deployable": horizon_errors(rows, "deployable_joints").tolist()}}
    if reference is not None:
        theirs = json.loads(local_copy(reference).read_text())["per_task"]
        out["difficulty"] = {"reference": str(reference), **{
            c: difficulty({t: m[c]["mpjpe_mm"] if c != "oracle" else m["mpjpe_mm"] for t, m in per_task.items()},
                          {t: m[c]["mpjpe_mm"] if c != "oracle" else m["mpjpe_mm"] for t, m in theirs.items()})
            for c in ("oracle", "deployable")}}
    return out


def report(cfg, dataset: Store, folder: RunFolder, windows_in: int, wanted: dict,
           reference: Path | str | None = None) -> dict:
    """metrics.json, per_task.csv, plots and renders (in OUT's local copy), from the predictions
    alone (reconciled with the part summaries: windows in = scored + quarantined, by id)."""
    out = folder.path
    parts = read_parts(folder.store, PREDICTION_FILES)
    scored = [w for p in parts for ids in p["windows"].values() for w in ids]
    quarantined = sorted((q for p in parts for q in p["quarantined"]), key=lambda q: q["window_id"])
    ids = scored + [q["window_id"] for q in quarantined]
    if len(ids) != len(set(ids)) or len(ids) != windows_in:
        raise RuntimeError(f"{folder.store}: {windows_in} windows in, {len(scored)} scored + {len(quarantined)} quarantined "
                           f"out ({len(ids) - len(set(ids))} ids twice)")
    rows = list(load_predictions(folder.store.file_uri("predictions.parquet"))) if scored else []
    metrics = {**score_predictions(rows), **wanted, "windows_in": windows_in,
               "quarantined": [{"window_id": q["window_id"], "reason": q["reason"]} for q in quarantined],
               "windows_not_predicted": sum(len(p.get("not_predicted", [])) for p in parts),
               "choices": "top level = best-of-K, the oracle (lowest MPJPE against the ground truth; every metric from "
                          "that sample); deployable = the medoid of the K samples (no ground truth); sample_mean = the "
                          "mean over the K samples; constant_pose = the current hands held still (hands tracked at the "
                          "observation); against_arkit = the same samples against the tracked ARKit joints; frames: "
                          "each hand tracked then and in the frame before (empire.eval.motion.scored_pairs)",
               "dataset": str(dataset), "splits": sorted({r["split"] for r in rows})}
    per_task = metrics.pop("per_task")
    if rows:
        metrics["analysis"] = analyses(rows, per_task, dataset, cfg, reference)
    (out / "metrics.json").write_text(json.dumps({**metrics, "per_task": per_task}, indent=2))
    with open(out / "per_task.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["task", "windows", "mpjpe_mm", "wrist_mpjpe_mm", "finger_relative_mpjpe_mm", "fde_mm",
                         "deployable_mpjpe_mm", "constant_pose_mpjpe_mm"])
        for task, m in per_task.items():
            writer.writerow([task, m["num_windows"], m["mpjpe_mm"], m["wrist_mpjpe_mm"], m["finger_relative_mpjpe_mm"],
                             m["fde_mm"], m["deployable"]["mpjpe_mm"], m["constant_pose"]["mpjpe_mm"]])
    if rows:
        plots(rows, per_task, out / "plots")
        rendered = sorted(rows, key=lambda r: r["window_id"])[: cfg.eval.renders]  # empire.viz.rerun.rendered_ids
        renders(rendered, dataset, out / "renders")
        if cfg.eval.rerun:
            from empire.viz.rerun import record_windows

            record_windows(rendered, dataset, source_root(dataset), out / "rerun", folder.store)
    return {**metrics, "per_task": per_task}


def plots(rows: list[dict], per_task: dict, folder: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    tasks = list(per_task)
    x = np.arange(len(tasks))
    fig, ax = plt.subplots(figsize=(max(5, 0.8 * len(tasks) + 2), 3.5))
    for i, (label, get) in enumerate((("best-of-K (oracle)", lambda m: m["mpjpe_mm"]),
                                      ("deployable", lambda m: m["deployable"]["mpjpe_mm"]),
                                      ("constant pose", lambda m: m["constant_pose"]["mpjpe_mm"]))):
        ax.bar(x + (i - 1) * 0.27, [get(per_task[t]) or 0.0 for t in tasks], 0.27, label=label)
    ax.set_xticks(x, tasks, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("MPJPE (mm)")
    ax.set_title("MPJPE per task")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "per_task.png", dpi=100)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    seconds = (np.arange(60) + 1) / 12
    for which, label in (("pred_joints", "best-of-K (oracle)"), ("deployable_joints", "deployable")):
        ax.plot(seconds, horizon_errors(rows, which), label=label)
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("MPJPE (mm)")
    ax.set_title("error against the horizon")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "horizon.png", dpi=100)
    plt.close(fig)


def renders(rows: list[dict], dataset: Store, folder: Path) -> None:
    """Predicted (deployable) and true hands on the observation image and, where the recording's
    video exists, on the video frames 2.5 s and 5 s later."""
    import cv2

    from empire.data.schema import load_windows
    from empire.eval.render import draw_hands, move_to_frame, render_window

    folder.mkdir(parents=True, exist_ok=True)
    wanted = {r["window_id"]: r for r in rows}
    columns = ["window_id", "split", "recording", "start_frame", "image_jpeg", "intrinsics", "caption"]
    data_root = source_root(dataset)
    for window in load_windows(dataset, columns=columns):
        row = wanted.get(window["window_id"])
        if row is None:
            continue
        image = decode_jpeg(window["image_jpeg"])
        strip = render_window(image, window["intrinsics"], row["deployable_joints"], row["gt_joints"], row["valid"],
                              label=window["caption"])
        panels = [strip]
        name = next((n for n in (f"{window['split']}/{window['recording']}", window["recording"])
                     if data_root and data_root.is_file(n) and data_root.is_file(str(Path(n).with_suffix(".mp4")))),
                    None)
        if name is not None:
            from empire.data.egodex import read_recording, staged_recording

            with staged_recording(data_root, name) as (_, recording), read_recording(recording) as rec:
                cameras = rec.camera_to_world
                later = []
                for f in (29, 59):
                    t = min(int(round(window["start_frame"] + 2.5 * (f + 1))), rec.num_frames - 1)
                    frame = rec.frame(t)
                    moved_pred = move_to_frame(row["deployable_joints"][f], cameras[window["start_frame"]], cameras[t])
                    moved_truth = move_to_frame(row["gt_joints"][f], cameras[window["start_frame"]], cameras[t])
                    frame = draw_hands(frame, moved_truth, rec.intrinsics, row["valid"][f], "truth")
                    frame = draw_hands(frame, moved_pred, rec.intrinsics, None, "pred")
                    scale = strip.shape[0] / frame.shape[0]
                    later.append(cv2.resize(frame, (int(frame.shape[1] * scale), strip.shape[0])))
                panels.append(np.concatenate(later, axis=1))
        name = window["window_id"].replace("/", "_").replace(":", "_")
        for i, panel in enumerate(panels):
            suffix = "" if i == 0 else "_video"
            cv2.imwrite(str(folder / f"{name}{suffix}.png"), cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))


def source_root(dataset: Store) -> Store | None:
    """The EgoDex data root the windows were built from (through an annotated dataset's manifest)."""
    if not dataset.is_file("manifest.json"):
        return None
    meta = dataset.read_json("manifest.json")
    if "data_root" not in meta and meta.get("dataset"):
        return source_root(Store(meta["dataset"]))
    return Store(meta["data_root"]) if meta.get("data_root") else None


def summary_line(metrics: dict) -> str:
    if not metrics["num_windows"]:
        return "evaluation: no window scored"
    d, c = metrics["deployable"], metrics["constant_pose"]
    protocol = f"{metrics['euler_steps']} Euler steps, guidance {metrics['cfg_scale']}" if metrics["euler_steps"] \
        else f"predictions {metrics['predictions']}"
    return (f"evaluation ({metrics['num_windows']} windows, K={metrics['k']}, {protocol}): MPJPE best-of-K (oracle) {metrics['mpjpe_mm']:.1f} mm, deployable "
            f"{d['mpjpe_mm']:.1f}, constant pose {c['mpjpe_mm']:.1f}; wrist {metrics['wrist_mpjpe_mm']:.1f}, "
            f"finger-relative {metrics['finger_relative_mpjpe_mm']:.1f}, FDE {metrics['fde_mm']:.1f}; "
            f"{metrics['s_per_window']:.3f} s per window")


@user_errors("jobs/evaluate.py")
def main(argv: list[str] | None = None) -> dict:
    parser = job_parser(__doc__)
    parser.add_argument("--dataset", required=True, help="annotated dataset (jobs/annotate.py's output; a folder or a URI)")
    # Every path: a folder or file, or a filesystem URI (models are copied to each node once).
    parser.add_argument("--planner", help="planner bundle (default: the one the actor was trained with)")
    parser.add_argument("--actor", help="Stage II actor bundle")
    parser.add_argument("--predictions", help="score another method's predictions (.npz) instead")
    parser.add_argument("--reference", help="a reference evaluation's metrics.json (difficulty buckets)")
    parser.add_argument("--mano-dir", help="MANO folder (default: hands.mano_dir)")
    parser.add_argument("--depth-model", help="depth encoder, for windows without depth features")
    parser.add_argument("--out", required=True, help="a folder, or a filesystem URI")
    args = parser.parse_args(argv)
    cfg = job_config(args)
    if args.predictions:
        metrics = score_external(cfg, args.dataset, args.predictions, args.out, args.reference)
    else:
        mano_dir = args.mano_dir or cfg.hands.mano_dir
        if not args.actor:
            raise Refused("--actor is required (or --predictions for another method's)")
        planner = args.planner or trained_planner(args.actor)
        if not mano_dir:
            raise Refused("--mano-dir is required (or hands.mano_dir): predicted states become joints through MANO")
        metrics = evaluate(cfg, args.dataset, planner, args.actor, mano_dir, args.out, args.depth_model,
                           args.reference)
    print(summary_line(metrics))
    print(f"metrics: {as_store(args.out).file_uri('metrics.json')}")
    if cfg.eval.rerun:
        from empire.viz.rerun import opening_line

        print(opening_line(as_store(args.out)))
    return metrics


if __name__ == "__main__":
    main()
