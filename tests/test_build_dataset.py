"""The dataset build through Ray Data: locally, resumed, and by `ray job submit` to a real head."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, SAMPLE_RECORDINGS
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
    cmd = runner or [sys.executable, str(JOB)]
    cmd = [*cmd, "--config", "tiny", "--data-root", str(data_root), "--out", str(out), "--mano-dir", str(mano_dir),
           "--depth-model", str(depth_model), "data.recordings_per_shard=4", *extra]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=REPO, check=False)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    return done


def test_build_counts_schema_statistics_and_resume(tmp_path, data_root, mano_dir, depth_model):
    root, annotations = data_root
    out = tmp_path / "dataset"
    done = _build(root, out, mano_dir, depth_model)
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

    # A rerun skips finished shards and rewrites nothing.
    files = sorted((out / "windows").rglob("*.parquet"))
    before = {f: f.stat().st_mtime_ns for f in files}
    done = _build(root, out, mano_dir, depth_model)
    assert done.stderr.count("already written; skipped") == 3
    assert {f: f.stat().st_mtime_ns for f in files} == before
    # Losing one shard's marker (a run killed mid-shard) rebuilds that shard only.
    (out / "shards" / "shard-00001.json").unlink()
    done = _build(root, out, mano_dir, depth_model)
    assert done.stderr.count("already written; skipped") == 2
    assert json.loads((out / "manifest.json").read_text())["counts"] == counts


def test_ray_job_submit(tmp_path, data_root, mano_dir, depth_model, ray_head):
    ray_cli, address = ray_head
    root, annotations = data_root
    out = tmp_path / "submitted"
    runner = [ray_cli, "job", "submit", "--address", address, "--working-dir", str(REPO), "--",
              "python", "jobs/build_dataset.py"]
    done = _build(root, out, mano_dir, depth_model, runner=runner)
    assert "succeeded" in (done.stdout + done.stderr).lower()
    counts = json.loads((out / "manifest.json").read_text())["counts"]
    assert counts["windows_by_split"] == {"part1": len(annotations), "sample": 2}
