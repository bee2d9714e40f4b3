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
predictions alone (empire.eval.report): OUT/metrics.json, OUT/per_task.csv, OUT/plots/*.png
and OUT/renders/*.png, *.mp4 (docs/EVALUATION.md), with eval.rerun=true also OUT/rerun/*.rrd (a Rerun
recording of each rendered window, empire.viz.rerun: docs/RERUN.md), all logged to MLflow.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from pathlib import Path

import numpy as np

from empire.cli import job_config, job_parser, start_ray
from empire.config import save_config
from empire.cluster import READ_CPUS, actor_pool, preflight
from empire.data.parts import read_parts, shard_stream, shards_to_do, write_summary
from empire.errors import Checks, UserError, user_errors
from empire.storage import RunFolder, Store, as_store, local_copy, location
from empire.models.bundle import planner_fingerprint
from empire.eval.motion import medoid
from empire.eval.predictions import STAGES, anchor_wrists, records_to_table, window_record
from empire.eval import protocols
from empire.eval.stage import INPUT_COLUMNS, PREDICTION_FILES, PROTOCOL_FILES, EvaluateStage, PredictionWriter
from empire.eval.report import report, summary_line
from empire.tracking import flatten, held_run, mlflow_run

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
            "seed": cfg.eval.seed, "leak_future_mask": cfg.eval.leak_future_mask,
            # The named samplers beside the configured one (empire.eval.protocols): name -> settings.
            "protocols": protocols.extra(cfg.eval.protocols, cfg.eval.euler_steps, cfg.eval.cfg_scale)}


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
        parts = read_parts(folder.store, PREDICTION_FILES, PROTOCOL_FILES)
        for p in parts:  # never mix two evaluations
            # Parts written before a setting existed had its default then: no leak, no other sampler.
            if {"leak_future_mask": False, "protocols": {}, **p["protocol"]} != wanted:
                raise Refused(f"{folder.store} holds predictions of another evaluation (parts/{p['part']}.json: "
                              f"{p['protocol']}); this one is {wanted}: use a new --out")
    todo, skip, windows_in = shards_to_do(shards, parts)
    preflight(checks, "evaluate", cfg, needed=bool(todo))
    save_config(cfg, folder.path / "config.yaml")  # once every check has passed
    resources = cfg.eval.resources
    stage = {"planner": planner, "actor": actor, "mano_dir": mano_dir, "depth_model": depth_model,
             "k": cfg.eval.num_samples, "steps": cfg.eval.euler_steps, "cfg_scale": cfg.eval.cfg_scale,
             "seed": cfg.eval.seed, "leak_future_mask": cfg.eval.leak_future_mask, "use_gpu": resources.use_gpu,
             "bf16": cfg.eval.bf16, "protocols": wanted["protocols"],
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
    inputs = report_inputs(cfg, dataset, folder, sum(windows_in.values()), wanted, reference)
    if not todo and (reported := already_reported(folder, inputs)) is not None:
        return reported
    for copy in (folder.store, as_store(folder.path)):  # an older record never vouches for a redraw cut short
        if copy.is_file(REPORT_RECORD):
            copy.delete(REPORT_RECORD)
    metrics = report(cfg, dataset, folder, sum(windows_in.values()), wanted, reference)
    track(cfg, folder, metrics, {"inputs": inputs})
    return metrics


# What the report was drawn from (docs/EVALUATION.md): a rerun that predicts nothing and finds the
# same inputs here reuses metrics.json, the plots, the renders and the MLflow run instead of
# drawing them again (about 4 s of a core on the tiny preset, renders and MLflow uploads).
REPORT_RECORD = "report.json"


def report_inputs(cfg, dataset: Store, folder: RunFolder, windows_in: int, wanted: dict, reference) -> dict:
    """Everything the report follows from: the parts that hold the predictions, the models and
    sampler, the whole resolved config (renders, analysis splits, ...), the dataset and the reference."""
    from empire.config import config_to_dict
    from empire.provenance import fingerprint

    parts = sorted(p["part"] for p in read_parts(folder.store, PREDICTION_FILES, PROTOCOL_FILES))
    return {"parts": parts, "windows_in": windows_in, "protocol": wanted, "config": config_to_dict(cfg),
            "dataset": str(dataset), "reference": None if reference is None else
            {"path": str(reference), "fingerprint": fingerprint(local_copy(reference))}}


def already_reported(folder: RunFolder, inputs: dict) -> dict | None:
    """metrics.json when the report in OUT was drawn from `inputs` (json round trip: tuples are
    lists there), else None."""
    store = folder.store
    if not (store.is_file(REPORT_RECORD) and store.is_file("metrics.json") and store.is_file("per_task.csv")):
        return None
    if store.read_json(REPORT_RECORD).get("inputs") != json.loads(json.dumps(inputs)):
        return None
    logger.info("report already written from these predictions and settings (%s; remove it to draw it again)",
                store.file_uri(REPORT_RECORD))
    return store.read_json("metrics.json")


def track(cfg, folder: RunFolder, metrics: dict, record: dict | None = None) -> None:
    """The evaluation's MLflow run (one per OUT: a rerun updates it): numbers and files; then
    `record` (what the report was drawn from) as OUT/report.json, once all of it is written, and
    the report's files go up to OUT when it is a URI."""
    import mlflow

    out, run_file = folder.path, folder.path / "mlflow_run.json"
    saved = folder.store.read_json("mlflow_run.json") if folder.store.is_file("mlflow_run.json") else {}
    run_id = held_run(cfg, out, saved.get("run_id"), str(folder.store.file_uri("mlflow_run.json")))
    with mlflow_run(cfg, out, run_name="evaluate", run_id=run_id) as run:
        # Every number but the per-task tables (the top level's and each sampler's): per_task.csv has them.
        numbers = {k: v for k, v in flatten({k: v for k, v in metrics.items() if k != "per_task"}).items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool) and "per_task" not in k.split(".")}
        mlflow.log_metrics(numbers)
        for path in [out / "metrics.json", out / "per_task.csv", *sorted((out / "plots").glob("*.png")),
                     *sorted((out / "renders").glob("*.png")), *sorted((out / "renders").glob("*.mp4")),
                     *sorted((out / "rerun").glob("*.rrd"))]:
            mlflow.log_artifact(str(path), artifact_path=path.parent.name if path.suffix in (".png", ".mp4", ".rrd")
                                else None)
        run_file.write_text(json.dumps({"run_id": run.info.run_id}))
    if record is not None:
        (out / REPORT_RECORD).write_text(json.dumps(record, indent=2))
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
    metrics = report(cfg, dataset, folder, len(ids), {**wanted, "euler_steps": None, "cfg_scale": None,
                                                      "protocols": {}}, reference)
    track(cfg, folder, metrics)
    return metrics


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
