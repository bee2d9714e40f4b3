"""Synthetic recordings are in EgoDex's format and carry usable ground-truth annotations."""

import hashlib
import json
import re

import h5py
import numpy as np

from empire.config import SyntheticConfig
from empire.data import TRANSFORM_NAMES, list_recordings, read_recording
from empire.data.synthetic import TASKS, generate, load_annotations, scaled_intrinsics

CAPTION = re.compile(r"^Left hand: [^.]+\. Right hand: [^.]+\.$")
PLAN = re.compile(r"^<cot>(.*)</cot>$", re.DOTALL)


def _layout(path):
    """Every group/dataset with shape and dtype, and every attribute with its Python type."""
    items = {}
    with h5py.File(path) as f:
        f.visititems(lambda name, obj: items.__setitem__(
            name, (obj.shape[1:], obj.dtype.str) if isinstance(obj, h5py.Dataset) else "group"))
        attrs = {k: type(v).__name__ for k, v in f.attrs.items()}
    return items, attrs


def test_same_format_as_real_egodex(synthetic_root, sample_root):
    real_items, real_attrs = _layout(sample_root / "basic_pick_and_place/1.hdf5")
    for path in list_recordings(synthetic_root):
        items, attrs = _layout(path)
        assert items == real_items  # same groups, names, per-frame shapes and dtypes
        assert attrs == real_attrs  # same attribute names and value types
        assert path.with_suffix(".mp4").exists()


def test_read_with_the_same_code_path(synthetic_root, tiny_config):
    cfg = tiny_config.data.synthetic
    for path in list_recordings(synthetic_root):
        with read_recording(path) as rec:
            assert sorted(rec.transform_names) == list(TRANSFORM_NAMES)
            assert rec.num_video_frames == rec.num_frames
            assert rec.video_size == (cfg.width, cfg.height)
            np.testing.assert_allclose(rec.intrinsics, scaled_intrinsics(cfg.width, cfg.height))
            frame = rec.frame(0)
            assert frame.shape == (cfg.height, cfg.width, 3)
            joints = rec.hand_joints()
            conf = rec.hand_confidence()
            seen = conf[:, :, 0] > 0.5
            wrists = joints[:, :, 0][seen]
            assert (wrists[:, 2] > 0).all()
            k = rec.intrinsics
            u = k[0, 0] * wrists[:, 0] / wrists[:, 2] + k[0, 2]
            v = k[1, 1] * wrists[:, 1] / wrists[:, 2] + k[1, 2]
            assert ((u > 0) & (u < cfg.width) & (v > 0) & (v < cfg.height)).mean() > 0.95
            assert rec.attributes["llm_type"] == "reset" and rec.description
            assert rec.task in TASKS


def test_hand_skeleton_is_arkit_like(synthetic_root, sample_root):
    """Bone lengths near the real template; the left hand mirrors the right (wrist frame)."""
    def bone_lengths(path):
        with read_recording(path) as rec:
            j = rec.hand_joints()[0]
        return np.linalg.norm(j[:, 1:] - j[:, [0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19]], axis=-1)

    real = bone_lengths(sample_root / "open_close/1.hdf5")
    synthetic = bone_lengths(list_recordings(synthetic_root)[0])
    np.testing.assert_allclose(synthetic, real, atol=0.012)
    np.testing.assert_allclose(synthetic[0], synthetic[1], atol=1e-5)


def test_deterministic_for_a_seed(tmp_path, tiny_config):
    cfg = SyntheticConfig(recordings=1, seed=3, splits=("part1",), width=64, height=36)

    def digest(root):
        h = hashlib.sha256()
        for path in list_recordings(root):
            with h5py.File(path) as f:
                for name in sorted(f["transforms"]):
                    h.update(f["transforms"][name][:].tobytes())
            h.update(path.with_suffix(".mp4").read_bytes())
        h.update((root / "annotations.jsonl").read_bytes())
        return h.hexdigest()

    generate(tmp_path / "a", cfg, tiny_config.data)
    generate(tmp_path / "b", cfg, tiny_config.data)
    generate(tmp_path / "c", SyntheticConfig(**{**cfg.__dict__, "seed": 4}), tiny_config.data)
    assert digest(tmp_path / "a") == digest(tmp_path / "b")
    assert digest(tmp_path / "a") != digest(tmp_path / "c")


def test_annotations_follow_the_paper_formats(synthetic_root):
    annotations = load_annotations(synthetic_root)
    assert {a["task"] for a in annotations.values()} == set(TASKS)
    for row in annotations.values():
        assert CAPTION.match(row["caption"]), row["caption"]
        body = PLAN.match(row["plan"]).group(1)
        steps = re.findall(r"(?:^|\s)(\d)\. ", body)
        assert steps == ["1", "2", "3", "4", "5"], row["plan"]
        assert 40 <= len(body.split()) <= 120
        assert row["recording"].endswith(".hdf5") and (synthetic_root / row["recording"]).exists()


def test_variants_are_invisible_in_captions_but_change_plans(tmp_path, tiny_config):
    """Within a task, one caption covers several plans: the image must disambiguate."""
    rng_plans = {}
    for seed in range(40):
        for task, make in TASKS.items():
            inst = make(np.random.default_rng(seed))
            rng_plans.setdefault((task, inst.caption), set()).add(inst.plan)
    for task in TASKS:
        plans_per_caption = [len(p) for (t, _), p in rng_plans.items() if t == task]
        assert max(plans_per_caption) >= 2, task


def test_a_grasp_puts_the_grasp_point_on_its_target_and_a_callers_array_is_its_own():
    """wrist_for_grasp is solved once per (hand, target) (the task scripts' targets recur): the
    answer still holds the grasp point on the target, and changing it changes no later answer."""
    from empire.data.synthetic.skeleton import grasp_point, wrist_for_grasp

    for side in ("left", "right"):
        target = np.array([0.14 if side == "right" else -0.14, 0.75, -0.45])
        wrist = wrist_for_grasp(side, target)
        assert np.linalg.norm(grasp_point(side, wrist) - target) < 1e-4
        wrist += 1.0
        again = wrist_for_grasp(side, target)
        assert again is not wrist and np.linalg.norm(grasp_point(side, again) - target) < 1e-4


def test_cli(tmp_path):
    from empire.data.synthetic import main

    main(["--out", str(tmp_path), "--recordings", "1", "--seed", "1", "--width", "64", "--height", "36",
          "--splits", "test"])
    summary = json.loads((tmp_path / "synthetic.json").read_text())
    assert summary["recordings"] == 1 and summary["splits"] == ["test"]
    assert len(list_recordings(tmp_path)) == 1


def test_unseen_tasks_and_mid_motion_episodes(tmp_path, tiny_config):
    """The held-out split's benchmark: a task the training split never holds, and episodes that
    are one window cut out of a task (the hands move at the observation and at the horizon, so
    holding the pose still has a real final-frame error); the windowing finds exactly the
    generator's windows."""
    from empire.data.windows import windows_from_recording

    cfg = SyntheticConfig(recordings=6, seed=2, splits=("part1", "test"), width=64, height=36,
                          unseen_tasks=("handover",), mid_motion_episodes=1.0)
    generate(tmp_path, cfg, tiny_config.data)
    annotations = load_annotations(tmp_path)
    tasks = {split: {a["task"] for a in annotations.values() if a["split"] == split} for split in cfg.splits}
    assert "handover" in tasks["test"] and "handover" not in tasks["part1"] and tasks["part1"]
    made, moving_now, moved = set(), [], []
    for path in list_recordings(tmp_path):
        result = windows_from_recording(path, tiny_config.data, root=tmp_path)
        assert all(e1 - e0 <= 150 + 20 for e0, e1 in result.episodes)  # one window, a few frames after it
        made |= {w.window_id for w in result.windows}
        with read_recording(path) as rec:
            wrists = rec.hand_joints()[:, :, 0]  # (frames, 2, 3)
        for w in result.windows:
            start = annotations[w.window_id]["start_frame"]
            moving_now.append((np.linalg.norm(wrists[start + 1] - wrists[start], axis=-1) * 30).max())  # m/s
            moved.append(np.linalg.norm(wrists[start + 150] - wrists[start], axis=-1).max())  # m, the faster hand
    assert made == set(annotations) and len(made) >= 6
    # A whole task returns to rest: its wrists end within 1-5 cm of where they started (the
    # tremor and the head's sway) and move at about 0.01 m/s at the observation.
    assert min(moved) > 0.08 and np.mean(moving_now) > 0.1, (moved, moving_now)
    # Off (the default), nothing changes: whole tasks from rest to rest, every task in every split.
    assert SyntheticConfig().unseen_tasks == () and SyntheticConfig().mid_motion_episodes == 0.0
    try:
        generate(tmp_path / "bad", SyntheticConfig(recordings=1, unseen_tasks=("juggle",)), tiny_config.data)
    except ValueError as e:
        assert "juggle" in str(e)
    else:
        raise AssertionError("an unknown unseen task was accepted")
