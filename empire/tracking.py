"""MLflow tracking for every job: local SQLite under the run directory unless configured.

Precedence for the tracking URI: the `MLFLOW_TRACKING_URI` environment variable (a server),
then `tracking.tracking_uri` in the config, then `sqlite:///<run_dir>/mlflow.db`. MLflow 3
refuses the plain file store (unless MLFLOW_ALLOW_FILE_STORE=true), so the local default is SQLite. With a
SQLite store MLflow would put artifacts in `./mlruns` of whatever the working directory is; an
experiment created here keeps them beside its database instead (`<db folder>/mlartifacts`).

A new SQLite store starts as a copy of an empty one (`new_sqlite_store`): MLflow builds a new
database by running every schema migration, 1.5-2.5 s of CPU in each job with a new `--out`,
where a copy takes milliseconds. docs/JOBS.md ("Tracking") describes the template's file.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from empire.config import EmpireConfig, config_to_dict, save_config


def tracking_uri(cfg: EmpireConfig, run_dir: Path | str) -> str:
    if os.environ.get("MLFLOW_TRACKING_URI"):
        return os.environ["MLFLOW_TRACKING_URI"]
    if cfg.tracking.tracking_uri:
        return cfg.tracking.tracking_uri
    return f"sqlite:///{Path(run_dir).resolve() / 'mlflow.db'}"


def store_template() -> Path:
    """The empty SQLite store new local stores are copied from, made once per MLflow version:
    $EMPIRE_MLFLOW_CACHE, default ~/.cache/empire/mlflow, /empty-<version>.db."""
    import mlflow

    cache = Path(os.environ.get("EMPIRE_MLFLOW_CACHE", Path.home() / ".cache" / "empire" / "mlflow"))
    return cache / f"empty-{mlflow.__version__}.db"


def new_sqlite_store(db: Path) -> None:
    """Create the SQLite store `db` (absent) as a copy of `store_template()`, making the template
    first if needed. The template has MLflow's tables at the installed version's schema and no
    experiment: the store MLflow opens on the copy then creates its Default experiment itself,
    with this store's artifact root, as it does in a database it built. Where the cache cannot be
    written, MLflow builds the database as it would without this."""
    import shutil
    import sqlite3
    import tempfile

    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

    template, partial = store_template(), db.with_name(f".{db.name}.{os.getpid()}.partial")
    try:
        if not template.exists():
            template.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=template.parent) as scratch:
                building = Path(scratch) / template.name
                store = SqlAlchemyStore(f"sqlite:///{building}", str(Path(scratch) / "mlruns"))
                store.engine.dispose()
                with contextlib.closing(sqlite3.connect(building)) as con, con:
                    con.execute("DELETE FROM experiment_tags")
                    con.execute("DELETE FROM experiments")
                os.replace(building, template)  # whole or absent, when two jobs make it at once
        db.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(template, partial)
        os.replace(partial, db)  # a job killed mid-copy leaves no half database behind
    except (OSError, sqlite3.Error):  # a cache that cannot be made or read: MLflow builds `db` itself
        with contextlib.suppress(OSError):
            partial.unlink(missing_ok=True)


def flatten(tree: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def use_experiment(cfg: EmpireConfig, run_dir: Path | str) -> str:
    """Point MLflow at the run's store and experiment (created if needed); returns the URI."""
    import mlflow

    uri = tracking_uri(cfg, run_dir)
    if uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///"):]).exists():
        new_sqlite_store(Path(uri[len("sqlite:///"):]))
    mlflow.set_tracking_uri(uri)
    name = cfg.tracking.experiment
    if uri.startswith("sqlite:///") and mlflow.get_experiment_by_name(name) is None:
        artifacts = Path(uri[len("sqlite:///"):]).parent / "mlartifacts"
        mlflow.create_experiment(name, artifact_location=artifacts.resolve().as_uri())
    mlflow.set_experiment(name)
    return uri


def held_run(cfg: EmpireConfig, run_dir: Path | str, run_id: str | None, recorded_in: str) -> str | None:
    """`run_id` (the run a rerun continues, read from `recorded_in`, an OUT's mlflow_run.json)
    if the tracking store this rerun logs to holds it, else None, with a warning: a first run
    logged elsewhere (the demo's database, another server) cannot be continued here, and
    `mlflow.start_run(run_id=...)` would end the rerun in a traceback. The rerun starts a new run."""
    if run_id is None:
        return None
    import logging

    import mlflow
    from mlflow.exceptions import MlflowException

    uri = use_experiment(cfg, run_dir)
    try:
        mlflow.MlflowClient(tracking_uri=uri).get_run(run_id)
        return run_id
    except MlflowException:
        logging.getLogger(__name__).warning(
            "the MLflow run %s named in %s is not in %s (it was logged to another tracking store); "
            "this rerun logs to a new run there", run_id, recorded_in, uri)
        return None


@contextlib.contextmanager
def mlflow_run(cfg: EmpireConfig, run_dir: Path | str, run_name: str, run_id: str | None = None) -> Iterator[Any]:
    """Start an MLflow run with the resolved config logged as params and as an artifact, or,
    given `run_id`, continue that run (a resumed job) without logging them again."""
    import mlflow

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    use_experiment(cfg, run_dir)
    if run_id is not None:
        with mlflow.start_run(run_id=run_id) as run:
            yield run
        return
    with mlflow.start_run(run_name=run_name) as run:
        mlflow.log_params({k: str(v)[:500] for k, v in flatten(config_to_dict(cfg)).items()})
        mlflow.log_artifact(str(save_config(cfg, run_dir / "config.yaml")))
        yield run


def log_manifest(cfg: EmpireConfig, out: Any, manifest: dict, run_name: str, metrics: dict[str, float] | None = None,
                 tags: dict[str, str] | None = None) -> None:
    """One MLflow run for a batch job that ends in a manifest (build, annotation, plan cache,
    LeRobot export): its numeric counts (and `metrics`) as metrics, `tags`, and the manifest as an
    artifact. `out` is the job's output store; under a URI the database and the artifact's local
    copy live in `run_folder(out)`, since MLflow uploads only local files."""
    import json

    import mlflow

    from empire.storage import run_folder

    run_dir = run_folder(out)
    if not out.local:
        (run_dir / "manifest.json").write_text(json.dumps(manifest, indent=2))
    counts = {k: float(v) for k, v in manifest["counts"].items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    with mlflow_run(cfg, run_dir, run_name=run_name):
        mlflow.log_metrics({**counts, **(metrics or {})})
        if tags:
            mlflow.set_tags(tags)
        mlflow.log_artifact(str(run_dir / "manifest.json"))
