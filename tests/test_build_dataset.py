"""The dataset build through Ray Data: by `ray job submit` to a real head, locally, resumed."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, SAMPLE_RECORDINGS, kill_after_first_part, run_job
from empire.config import SyntheticConfig, load_config
from empire.data.schema import COLUMNS, load_windows
from empire.data.synthetic import generate, load_annotations

JOB = REPO / "jobs" / "build_dataset.py"


@pytest.fixture(scope="module")
def data_root(tmp_path_factory, sample_root, tiny_config):
    """The real sample (linked, not copied), two synthetic recordings and one damaged file."""
    root = tmp_path_factory.mktemp("egodex")
    for relative in SAMPLE_RECORDINGS:
        for src in (sample_root / relative, (sample_root / relative).with_suffix(".mp4")):
            if src.exists():
                dst = root / "sample" / src.parent.name / src.name
                dst.parent.mkdir(parents=True, exist_ok=True)
                dst.symlink_to(src)
    synthetic = tmp_path_factory.mktemp("synthetic")
    generate(synthetic, SyntheticConfig(recordings=2, seed=5, splits=("part1",), width=128, height=72), tiny_config.data)
    shutil.copytree(synthetic / "part1", root / "part1")
    broken = root / "part1" / "broken" / "0.hdf5"
    broken.parent.mkdir()
    broken.write_bytes((sample_root / "open_close/1.hdf5").read_bytes()[:5000])
    return root, load_annotations(synthetic)


def _build(data_root, out, mano_dir, depth_model, *extra, runner=None):
    """The build to its end: by `runner` (a command line: `ray job submit ...`), else its `main`
    in this process (conftest.run_job: a driver on the session's cluster)."""
    args = ["--config", "tiny", "--data-root", str(data_root), "--out", str(out), "--mano-dir", str(mano_dir),
            "--depth-model", str(depth_model), *extra]
    if runner:
        done = subprocess.run([*runner, *args], capture_output=True, text=True, timeout=900, cwd=REPO, check=False)
    else:
        done = run_job(JOB.name, *args)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    return done


def test_a_killed_build_resumes_under_ray_job_submit_with_counts_schema_statistics_and_every_window_once(
        tmp_path, data_root, mano_dir, depth_model, ray_head):
    """A build killed after its first part (a driver on the session's cluster, SIGKILL to its
    process group), then resumed by `ray job submit` to a real `ray start --head` (the
    session's): every window once, and the counts, schema and statistics of a whole build. Then
    rerun as a driver joining the cluster: nothing rebuilt, and a lost part summary rebuilt once."""
    root, annotations = data_root
    out = tmp_path / "dataset"
    ray_cli, address = ray_head
    small = ["data.part_windows=2", "data.fit_batch_windows=2", "data.depth_batch_windows=2"]  # parts one by one
    kill_after_first_part([sys.executable, str(JOB), "--config", "tiny", "--data-root", str(root), "--out", str(out),
                           "--mano-dir", str(mano_dir), "--depth-model", str(depth_model), *small], out,
                          "manifest.json")
    runner = [ray_cli, "job", "submit", "--address", address, "--working-dir", str(REPO), "--",
              "python", "jobs/build_dataset.py"]
    done = _build(root, out, mano_dir, depth_model, *small, runner=runner)
    assert "succeeded" in (done.stdout + done.stderr).lower()
    assert " to build" in done.stdout + done.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    counts = manifest["counts"]
    assert counts["recordings_seen"] == 9  # 6 sample + 2 synthetic + 1 broken
    assert counts["windows_by_split"] == {"part1": len(annotations), "sample": 2}
    assert counts["windows_in"] == counts["windows_written"] + counts["windows_quarantined"]
    reasons = {q["source"]: q["reason"] for q in manifest["quarantined"] if not q["window_id"]}
    assert "cannot open as HDF5" in reasons["part1/broken/0.hdf5"]
    assert "has no video" in reasons["sample/insert_remove/1.hdf5"]
    assert "shorter than one window" in reasons["sample/add_remove_lid/0.hdf5"]
    for side in ("left", "right"):
        assert manifest["fit_error_mm"][side]["mean"] > 0 and manifest["fit_error_mm"][side]["p95"] > 0
    assert manifest["schema_version"] == 1 and len(manifest["source_files"]) == 9
    assert "fit error mm" in done.stdout
    assert counts["recordings_quarantined"] == counts["recordings_seen"] - counts["recordings_used"] > 0
    assert f"{counts['recordings_quarantined']} recordings and 0 windows quarantined" in done.stdout
    # What the windows were made from, path and content, in the manifest and the saved config.
    from empire.provenance import fingerprint, mano_asset

    provenance = manifest["provenance"]
    assert provenance["mano"] == mano_asset(mano_dir) and provenance["mano"]["path"] == str(Path(mano_dir).resolve())
    assert provenance["depth_encoder"] == {"path": str(Path(depth_model).resolve()), "fingerprint": fingerprint(depth_model)}
    assert provenance["source"] == ("synthetic" if (root / "synthetic.json").exists() else "egodex")
    saved = load_config(out / "config.yaml")
    assert saved.hands.mano_dir == manifest["config"]["hands"]["mano_dir"] == provenance["mano"]["path"]
    assert saved.planner.depth_encoder == provenance["depth_encoder"]["path"]
    # The standalone build is an MLflow run too (SQLite beside the output by default).
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{out.resolve() / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name(saved.tracking.experiment).experiment_id],
                              "attributes.run_name = 'build_dataset'")
    assert len(runs) == 1 and runs[0].data.metrics["windows_written"] == counts["windows_written"]
    assert runs[0].data.tags["provenance.mano.fingerprint"] == provenance["mano"]["fingerprint"]

    windows = list(load_windows(out))
    assert {w["window_id"] for w in windows if w["split"] == "part1"} == set(annotations)
    assert len(windows) == len({w["window_id"] for w in windows}) == counts["windows_written"]  # each once
    keys = [(q["source"], q["window_id"], q["reason"]) for q in manifest["quarantined"]]
    assert len(keys) == len(set(keys))  # no quarantine entry twice either
    for w in windows:
        for c in COLUMNS:
            assert c.name in w
        assert w["states"].shape == (61, 2, 51) and w["joints"].shape == (61, 2, 21, 3)
        assert w["depth_features"].shape == (16, 32) and w["image_width"] == 256
        np.testing.assert_allclose(w["states"][:, :, :3], w["joints"][:, :, 0], atol=1e-5)  # wrist = joint 0
        np.testing.assert_allclose(w["states"][:, :, :3], w["arkit_joints"][:, :, 0], atol=1e-5)
        error = np.linalg.norm(w["joints"] - w["arkit_joints"], axis=-1)[w["valid"]]
        assert error.mean() < 0.02  # MANO joints follow the tracked skeleton
        assert w["caption"] == "" and w["plan"] == ""
    statistics = json.loads((out / "statistics.json").read_text())
    assert statistics["splits"] == ["part1"]
    assert np.array(statistics["action"]["mean"]).shape == (2, 51)
    assert (np.array(statistics["action"]["std"]) > 0).all()

    # The statistics are exact: the streamed sums give what one pass over every window gives.
    train = [w for w in windows if w["split"] == "part1"]
    for part, frames in (("state", slice(0, 1)), ("action", slice(1, None))):
        x = np.stack([w["states"][frames] for w in train]).reshape(-1, 2, 51).astype(np.float64)
        m = np.stack([w["valid"][frames] for w in train]).reshape(-1, 2)
        for h in range(2):
            np.testing.assert_allclose(statistics[part]["mean"][h], x[m[:, h], h].mean(0), rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(statistics[part]["std"][h], np.maximum(x[m[:, h], h].std(0), 1e-6),
                                       rtol=1e-6, atol=1e-9)
    assert manifest["layout_version"] == 2 and manifest["parts"] == len(list((out / "parts").glob("*.json"))) > 1

    # A rerun skips the recordings whose rows are all written, rewrites nothing and, with nothing
    # to build, joins no cluster (in this process, conftest.run_job: Ray stays unconnected here).
    import ray

    files = sorted((out / "windows").rglob("*.parquet"))
    before = {f: f.stat().st_mtime_ns for f in files}
    done = run_job("build_dataset.py", "--config", "tiny", "--data-root", str(root), "--out", str(out),
                   "--mano-dir", str(mano_dir), "--depth-model", str(depth_model), *small)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "0 recordings to build, 9 already built (of 9)" in done.stderr
    assert not done.ray and not ray.is_initialized()  # connected when the job returned, or now
    assert {f: f.stat().st_mtime_ns for f in files} == before
    assert json.loads((out / "manifest.json").read_text())["counts"] == counts
    # A part whose summary is lost (a run killed between the Parquet write and the summary) is
    # deleted and its rows built again, once.
    lost = sorted((out / "parts").glob("*.json"))[0]
    lost_files = [out / f for f in json.loads(lost.read_text())["files"].values()]
    lost.unlink()
    done = _build(root, out, mano_dir, depth_model, *small)
    assert "an interrupted write" in done.stderr and " to build" in done.stderr
    assert not any(f.exists() for f in lost_files) or all(f.stat().st_mtime_ns not in before.values() for f in lost_files)
    ids = [w["window_id"] for w in load_windows(out, columns=["window_id"])]
    assert len(ids) == len(set(ids)) == counts["windows_written"]
    assert json.loads((out / "manifest.json").read_text())["counts"] == counts


def test_fit_error_statistics_merge_exactly():
    from empire.data.build import ERROR_BIN_MM, error_stats, error_summary

    rng = np.random.default_rng(0)
    errors = [rng.gamma(2.0, 0.0008, size=n) for n in (5000, 300, 12000)]  # metres
    merged = error_stats([error_summary([e]) for e in errors])
    whole = np.concatenate(errors) * 1000
    assert merged["joints"] == whole.size and merged == error_stats([error_summary(errors)])
    assert abs(merged["mean"] - whole.mean()) < 1e-9
    assert abs(merged["p95"] - np.percentile(whole, 95)) <= ERROR_BIN_MM
