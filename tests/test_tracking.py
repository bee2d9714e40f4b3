"""MLflow runs across reruns (empire.tracking): a rerun continues the run its OUT names when the
tracking store it logs to holds that run, and starts a new one, saying why, when it does not."""

import logging

from empire.config import load_config
from empire.tracking import held_run, mlflow_run


def test_a_rerun_continues_its_run_only_where_the_store_holds_it(tmp_path, monkeypatch, caplog):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)  # each OUT's own SQLite store
    cfg = load_config("tiny")
    demo = tmp_path / "demo"  # as the demo logs every stage into its own database
    with mlflow_run(cfg, demo, run_name="evaluate") as run:
        run_id = run.info.run_id
    assert held_run(cfg, demo, run_id, "demo/evaluation/mlflow_run.json") == run_id
    assert held_run(cfg, demo, None, "demo/evaluation/mlflow_run.json") is None  # a first run
    # The same OUT rerun on its own (a new process: `mlflow.set_tracking_uri` above also set the
    # variable): its default store is OUT/mlflow.db, which never saw the run.
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    with caplog.at_level(logging.WARNING, logger="empire.tracking"):
        assert held_run(cfg, tmp_path / "evaluation", run_id, "demo/evaluation/mlflow_run.json") is None
    assert run_id in caplog.text and "demo/evaluation/mlflow_run.json" in caplog.text and "new run" in caplog.text
    with mlflow_run(cfg, tmp_path / "evaluation", run_name="evaluate", run_id=None) as again:
        assert again.info.run_id != run_id


def test_a_new_local_store_is_a_copy_of_an_empty_one_and_holds_only_its_own_runs(tmp_path, monkeypatch):
    """A job's new SQLite store is copied from a template made once (MLflow's migrations run
    there only): the template holds the schema and no experiment, and each copy gets its own
    Default experiment, its own `empire` experiment beside it and only its own runs. Where the
    template's folder cannot be written, MLflow builds the store itself."""
    import contextlib
    import sqlite3

    import mlflow

    from empire.tracking import store_template

    cfg = load_config("tiny")
    runs = {}
    for name, cache in (("first", tmp_path / "cache"), ("second", tmp_path / "cache"),
                        ("unwritable", tmp_path / "a_file" / "cache")):
        (tmp_path / "a_file").touch()
        monkeypatch.setenv("EMPIRE_MLFLOW_CACHE", str(cache))
        monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
        with mlflow_run(cfg, tmp_path / name, run_name=name) as run:
            mlflow.log_metric("step", len(runs))
        runs[name] = run.info.run_id
        if name == "first":
            made = store_template().stat().st_mtime_ns
    monkeypatch.setenv("EMPIRE_MLFLOW_CACHE", str(tmp_path / "cache"))
    template = store_template()
    assert template.stat().st_mtime_ns == made  # made once, copied after
    with contextlib.closing(sqlite3.connect(template)) as con:
        assert con.execute("SELECT COUNT(*) FROM experiments").fetchone() == (0,)
        (head,) = con.execute("SELECT version_num FROM alembic_version").fetchone()
    assert not list((tmp_path / "cache").glob("tmp*")) and not list(tmp_path.rglob("*.partial"))
    for step, (name, run_id) in enumerate(runs.items()):
        store = tmp_path / name / "mlflow.db"
        client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{store}")
        default = client.get_experiment("0")  # MLflow's own, made on the copy: not the template's
        assert default.name == "Default" and str(tmp_path / "cache") not in default.artifact_location
        experiment = client.get_experiment_by_name(cfg.tracking.experiment)
        assert experiment.artifact_location == (tmp_path / name / "mlartifacts").resolve().as_uri()
        assert [r.info.run_id for r in client.search_runs([experiment.experiment_id])] == [run_id]
        assert client.get_run(run_id).data.metrics == {"step": step}
        with contextlib.closing(sqlite3.connect(store)) as con:
            assert con.execute("SELECT version_num FROM alembic_version").fetchone() == (head,)
