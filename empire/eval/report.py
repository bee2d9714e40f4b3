"""The evaluation's report, from its predictions alone (docs/EVALUATION.md): metrics.json (the
scores of empire.eval.predictions, the seen/unseen split, the error against the horizon, the
difficulty buckets against a reference), per_task.csv, the plots, the renders on the
observation and the video, and the Rerun recordings. empire/jobs/evaluate.py writes it after its
predictions and after scoring another method's (`score_external`); the demo prints its line.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from empire.data.parts import read_parts
from empire.eval.analysis import difficulty, seen_unseen
from empire.eval import protocols
from empire.eval.predictions import horizon_errors, load_predictions, per_window, score_predictions, with_protocol
from empire.eval.stage import PREDICTION_FILES, PROTOCOL_FILES, protocol_folder
from empire.images import decode_jpeg
from empire.layout import FPS, HORIZON
from empire.storage import RunFolder, Store, local_copy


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
    parts = read_parts(folder.store, PREDICTION_FILES, PROTOCOL_FILES)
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
    if wanted.get("euler_steps") is not None:  # sampled here (not another method's predictions)
        metrics["protocols"] = protocol_blocks(folder, rows, metrics, per_task, wanted)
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


SCORES = ("mpjpe_mm", "wrist_mpjpe_mm", "finger_relative_mpjpe_mm", "fde_mm", "deployable", "sample_mean",
          "constant_pose", "against_arkit", "num_windows", "windows_without_valid_frames", "s_per_window",
          "seconds_per_window")  # a protocol block's scores: metrics.json's top-level words


def protocol_blocks(folder: RunFolder, rows: list[dict], metrics: dict, per_task: dict, wanted: dict) -> dict:
    """metrics.json `protocols` (empire.eval.protocols): the configured sampler under its name
    (the top level's scores again), then each other sampler's, scored on its own predictions of
    the same windows; each block with its settings."""
    steps, guidance = wanted["euler_steps"], wanted["cfg_scale"]
    main = protocols.configured_name(steps, guidance)
    out = {main: {**protocols.settings(main, steps, guidance), **{k: metrics[k] for k in SCORES},
                  "per_task": per_task}}
    for name, setting in wanted.get("protocols", {}).items():
        sampled = with_protocol(rows, folder.store.file_uri(protocol_folder(name))) if rows else []
        scores = score_predictions(sampled)
        out[name] = {**protocols.settings(name, setting["euler_steps"], setting["cfg_scale"]),
                     **{k: scores[k] for k in SCORES}, "per_task": scores["per_task"]}
    return out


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
    _save(plt, fig, ax, "MPJPE per task", folder / "per_task.png")
    fig, ax = plt.subplots(figsize=(5, 3.5))
    seconds = (np.arange(HORIZON) + 1) / FPS
    for which, label in (("pred_joints", "best-of-K (oracle)"), ("deployable_joints", "deployable")):
        ax.plot(seconds, horizon_errors(rows, which), label=label)
    ax.set_xlabel("horizon (s)")
    _save(plt, fig, ax, "error against the horizon", folder / "horizon.png")


def _save(plt, fig, ax, title: str, path: Path) -> None:
    """A plot of MPJPE, titled, with its legend, written and closed."""
    ax.set_ylabel("MPJPE (mm)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def renders(rows: list[dict], dataset: Store, folder: Path) -> None:
    """Per window (docs/EVALUATION.md): <name>.png, the deployable forecast and the true hands on
    the observation image at +0.1 s, +2.5 s and +5 s; <name>_video.png, the same on the video
    frames 2.5 s and 5 s later where the recording's video exists (joints moved into each frame's
    camera); <name>.mp4, the observation then the 60 forecast frames at 12 fps (beside the video
    where it exists). Each with time labels, the legend, the caption and the plan."""
    from empire.data.schema import load_windows
    from empire.eval.render import plan_text, render_video, render_window, upscaled, write_window_video
    from empire.viz.rerun import video_frames

    folder.mkdir(parents=True, exist_ok=True)
    wanted = {r["window_id"]: r for r in rows}
    columns = ["window_id", "split", "recording", "start_frame", "image_jpeg", "intrinsics", "caption"]
    data_root = source_root(dataset)
    for window in load_windows(dataset, columns=columns):
        row = wanted.get(window["window_id"])
        if row is None:
            continue
        image = decode_jpeg(window["image_jpeg"])
        caption, plan = window["caption"] or "", plan_text(row.get("plan"), row.get("closed"))
        pred, truth, valid = row["deployable_joints"], row["gt_joints"], row["valid"]
        name = window["window_id"].replace("/", "_").replace(":", "_")
        _write_png(folder / f"{name}.png", render_window(image, window["intrinsics"], pred, truth, valid,
                                                          label=caption, plan=plan))
        panel, k = upscaled(image, window["intrinsics"])  # the video's frames at the panel's size
        video = video_frames(data_root, window, (panel.shape[1], panel.shape[0]), with_observation=True)
        if video is not None:
            _write_png(folder / f"{name}_video.png", render_video(video, k, pred, truth, valid, caption=caption,
                                                                  plan=plan))
        write_window_video(folder / f"{name}.mp4", image, window["intrinsics"], pred, truth, valid,
                           row["current_joints"], row["current_valid"], caption, plan, video)


def _write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise RuntimeError(f"OpenCV could not write {path}")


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
    if metrics.get("leak_future_mask"):
        protocol += ", LEAK: the ground truth's future validity mask given to the actor"
    line = (f"evaluation ({metrics['num_windows']} windows, K={metrics['k']}, {protocol}): MPJPE best-of-K (oracle) {metrics['mpjpe_mm']:.1f} mm, deployable "
            f"{d['mpjpe_mm']:.1f}, constant pose {c['mpjpe_mm']:.1f}; wrist {metrics['wrist_mpjpe_mm']:.1f}, "
            f"finger-relative {metrics['finger_relative_mpjpe_mm']:.1f}, FDE {metrics['fde_mm']:.1f}; "
            f"{metrics['s_per_window']:.3f} s per window")
    for name, block in protocols.others(metrics).items():
        line += (f"\n  {name} sampler ({block['euler_steps']} Euler steps, guidance {block['cfg_scale']}), same windows, "
                 f"plans and seeds: MPJPE best-of-K (oracle) {block['mpjpe_mm']:.1f} mm, deployable "
                 f"{block['deployable']['mpjpe_mm']:.1f}; FDE {block['fde_mm']:.1f}; {block['s_per_window']:.3f} s per window")
    return line
