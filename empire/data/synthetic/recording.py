"""Synthetic recordings written in EgoDex's exact on-disk format, and their annotations file."""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np

from empire.config import DataConfig, SyntheticConfig
from empire.data.egodex import SIDES, TRANSFORM_NAMES
from empire.data.windows import make_window_id
from empire.data.synthetic.render import Renderer
from empire.data.synthetic.scene import TABLE_Y, look_at_camera
from empire.data.synthetic.skeleton import (
    OUT_OF_VIEW,
    REST,
    SHOULDER,
    grasp_point,
    hand_local_transforms,
    mirror_local,
    wrist_rotation,
)
from empire.data.synthetic.tasks import TASK_ATTRS, TASKS, Instance, SceneObject, wrist_track

logger = logging.getLogger("empire.data.synthetic")

ANNOTATIONS_FILE = "annotations.jsonl"

# -- recordings -----------------------------------------------------------------------------
@dataclass
class _Segment:
    start: int
    instance: Instance | None  # None: rest (episode tail) or gap (hands out of view)
    length: int
    gap: bool = False
    # A mid-motion episode's one window (SyntheticConfig.mid_motion_episodes): its task played over
    # `stretch` x its 150 frames and entered `lead` frames in, so the hands move at the
    # observation, at the horizon and when the episode ends (hands out of view or the recording's end).
    lead: int = 0
    stretch: float = 1.0

    def keys(self, side: str) -> list[tuple[int, np.ndarray, float]]:
        """The instance's keyframes on this segment's task timeline (frame 0 = the task's start,
        `lead` frames before the segment's first frame)."""
        return [(int(round(t * self.stretch)), p, g) for t, p, g in self.instance.keys[side]]

    def attach(self) -> list[tuple[str, str, int, int]]:
        """The instance's attachments on the same timeline."""
        return [(name, hand, int(round(t0 * self.stretch)), int(round(t1 * self.stretch)))
                for name, hand, t0, t1 in self.instance.attach]


def _body_transforms(camera_to_world: np.ndarray, wrists: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Approximate torso and arm joints so all 69 transforms are present and plausible."""
    n = len(camera_to_world)
    out = {}

    def pose(position: np.ndarray) -> np.ndarray:
        t = np.tile(np.eye(4), (n, 1, 1))
        t[:, :3, 3] = position
        return t

    head = camera_to_world[:, :3, 3]
    hip = np.array([0.0, 0.55, 0.12])
    out["hip"] = pose(np.broadcast_to(hip, (n, 3)))
    neck_base = head + np.array([0.0, -0.18, 0.08])
    for i in range(1, 8):
        out[f"spine{i}"] = pose(hip + (neck_base - hip) * i / 8)
    for i in range(1, 5):
        out[f"neck{i}"] = pose(neck_base + (head - neck_base) * i / 5)
    for side in SIDES:
        shoulder = np.broadcast_to(SHOULDER[side], (n, 3))
        wrist = wrists[side][:, :3, 3]
        elbow = (shoulder + wrist) / 2 + np.array([0.08 if side == "right" else -0.08, -0.12, 0.05])
        out[f"{side}Shoulder"] = pose(shoulder + np.array([-0.06 if side == "right" else 0.06, 0, 0]))
        out[f"{side}Arm"] = pose(shoulder)
        out[f"{side}Forearm"] = pose(elbow)
    return out


def generate_recording(path: Path, rng: np.random.Generator, task: str, split: str, cfg: SyntheticConfig,
                       data_cfg: DataConfig) -> list[dict]:
    """Write one recording (hdf5 + mp4); return its windows' ground-truth annotations."""

    segments: list[_Segment] = []
    frame = 0
    num_episodes = int(rng.integers(cfg.episodes_per_recording[0], cfg.episodes_per_recording[1] + 1))
    window = data_cfg.window_frames
    for episode in range(num_episodes):
        if episode:
            segments.append(_Segment(frame, None, cfg.gap_frames, gap=True))
            frame += cfg.gap_frames
        # (The draw only when asked for: data generated without mid-motion episodes stays as it was.)
        if cfg.mid_motion_episodes and rng.random() < cfg.mid_motion_episodes:
            # One window, its task entered 10-25% in and left 17-27% before its end: at rest
            # nowhere (a constant pose has a real final-frame error), and the episode ends as the
            # hands move (a few more frames of the task, then out of view or the recording's end).
            lead, trail, tail = int(rng.integers(15, 38)), int(rng.integers(25, 41)), 1 + int(rng.integers(0, 20))
            segments.append(_Segment(frame, TASKS[task](rng), window + tail, lead=lead,
                                     stretch=(window + lead + trail) / window))
            frame += window + tail
            continue
        for _ in range(int(rng.integers(cfg.windows_per_episode[0], cfg.windows_per_episode[1] + 1))):
            segments.append(_Segment(frame, TASKS[task](rng), window))
            frame += window
        tail = 1 + int(rng.integers(0, 20))  # the last window's final pose, then a short rest
        segments.append(_Segment(frame, None, tail))
        frame += tail
    num_frames = frame

    # Wrist tracks and grips; object states per frame.
    wrist_pos = {s: np.zeros((num_frames, 3)) for s in SIDES}
    grip = {s: np.zeros(num_frames) for s in SIDES}
    visible = np.ones(num_frames, dtype=bool)
    scene: list[list[SceneObject]] = [[] for _ in range(num_frames)]
    for seg in segments:
        frames = np.arange(seg.start, seg.start + seg.length)
        if seg.instance is None:
            for s in SIDES:
                wrist_pos[s][frames] = OUT_OF_VIEW[s] if seg.gap else REST[s]
                grip[s][frames] = 0.1
            visible[frames] = not seg.gap
            continue
        inst = seg.instance
        # The task from its start; the segment holds its frames from `lead` on (objects moved
        # before then are where the hands left them).
        track = {s: wrist_track(seg.keys(s), seg.lead + seg.length) for s in SIDES}
        for s in SIDES:
            wrist_pos[s][frames], grip[s][frames] = track[s][0][seg.lead:], track[s][1][seg.lead:]
        state = {o.name: o.position.copy() for o in inst.objects}
        attach = seg.attach()
        for local_t in range(seg.lead + seg.length):
            t = seg.start + local_t - seg.lead
            for name, hand, t0, t1 in attach:
                if t0 <= local_t < t1:
                    # Held objects follow the grasp point; the lid keeps its offset to the knob.
                    anchor = grasp_point(hand, track[hand][0][local_t])
                    knob0 = next((o.position for o in inst.objects if o.name == "knob"), None)
                    if name == "lid" and knob0 is not None:
                        lid0 = next(o.position for o in inst.objects if o.name == "lid")
                        state[name] = anchor + (lid0 - knob0)
                    else:
                        state[name] = anchor
            if local_t >= seg.lead:
                scene[t] = [SceneObject(o.name, o.kind, o.color, o.size, state[o.name].copy()) for o in inst.objects]
    for t in range(num_frames):  # rest frames keep the last scene
        if not scene[t] and t:
            scene[t] = scene[t - 1]

    # Small tremor so trajectories are not piecewise-perfect.
    for s in SIDES:
        wrist_pos[s] += np.cumsum(rng.normal(0, 0.0004, size=(num_frames, 3)), axis=0) * 0.1

    # Head-mounted camera with a gentle sway.
    t_sec = np.arange(num_frames) / data_cfg.source_fps
    phase = rng.uniform(0, 2 * np.pi, size=3)
    head = np.array([0.0, 1.20, 0.05]) + 0.012 * np.stack(
        [np.sin(0.7 * t_sec + phase[0]), np.sin(0.5 * t_sec + phase[1]), np.sin(0.3 * t_sec + phase[2])], 1)
    target = np.array([0.0, TABLE_Y, -0.42]) + 0.02 * np.stack(
        [np.sin(0.4 * t_sec + phase[1]), np.zeros_like(t_sec), np.sin(0.6 * t_sec + phase[2])], 1)
    camera_to_world = np.stack([look_at_camera(h, g) for h, g in zip(head, target)])

    transforms: dict[str, np.ndarray] = {"camera": camera_to_world}
    wrists = {}
    for s in SIDES:
        local = [hand_local_transforms(g) for g in grip[s]]
        world_wrist = np.tile(np.eye(4), (num_frames, 1, 1))
        for t in range(num_frames):
            world_wrist[t, :3, :3] = wrist_rotation(s, wrist_pos[s][t])
            world_wrist[t, :3, 3] = wrist_pos[s][t]
        wrists[s] = world_wrist
        for joint in local[0]:
            stack = np.stack([lt[joint] if s == "right" else mirror_local(lt[joint]) for lt in local])
            transforms[s + joint] = world_wrist @ stack
    transforms.update(_body_transforms(camera_to_world, wrists))
    assert sorted(transforms) == list(TRANSFORM_NAMES), set(TRANSFORM_NAMES) ^ set(transforms)

    # Confidences as ARKit reports them: wrists high, tips lower, metacarpals never tracked.
    confidences = {}
    for name in TRANSFORM_NAMES:
        if name == "camera":
            continue
        if "Metacarpal" in name:
            conf = np.full(num_frames, 0.0032)
        else:
            level = 0.95 if name.endswith("Hand") else 0.5 if name.endswith("Tip") else 0.8
            conf = np.clip(level + rng.normal(0, 0.03, num_frames), 0.05, 1.0)
            conf[~visible] = rng.uniform(0.0, 0.1, size=int((~visible).sum()))
        confidences[name] = conf

    path.parent.mkdir(parents=True, exist_ok=True)
    renderer = Renderer(cfg.width, cfg.height, rng)
    writer = cv2.VideoWriter(str(path.with_suffix(".mp4")), cv2.VideoWriter_fourcc(*"mp4v"),
                             float(data_cfg.source_fps), (cfg.width, cfg.height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write MPEG-4 video {path.with_suffix('.mp4')}")
    world_to_camera = np.linalg.inv(camera_to_world)
    for t in range(num_frames):
        joints = {s: {n: transforms[n][t] for n in TRANSFORM_NAMES if n.startswith(s) and
                      not n.endswith(("Shoulder", "Arm", "Forearm")) and "Metacarpal" not in n} for s in SIDES}
        image = renderer.render(world_to_camera[t], scene[t], joints, bool(visible[t]))
        writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    writer.release()

    description, objects, verbs = TASK_ATTRS[task]
    with h5py.File(path, "w") as f:
        f.create_dataset("camera/intrinsic", data=renderer.intrinsics.astype(np.float32))
        for name in TRANSFORM_NAMES:
            f.create_dataset(f"transforms/{name}", data=transforms[name].astype(np.float32))
        for name, conf in confidences.items():
            f.create_dataset(f"confidences/{name}", data=conf.astype(np.float32))
        strings = h5py.string_dtype()
        f.attrs["annotated"] = np.True_
        f.attrs["annotator_version"] = np.float64(0.3)
        f.attrs["environment"] = "table:synthetic, position:sitting, background:plain"
        f.attrs["extra"] = "synthetic"
        f.attrs["llm_description"] = description
        f.attrs["llm_description2"] = "None"
        f.attrs.create("llm_objects", np.array(objects, dtype=object), dtype=strings)
        f.attrs["llm_type"] = "reset"
        f.attrs.create("llm_verbs", np.array(verbs, dtype=object), dtype=strings)
        f.attrs["object"] = ", ".join(f"object:{o}" for o in objects)
        f.attrs["session_name"] = f"synthetic-{split}-{task}-{path.stem}.mov"
        f.attrs["task"] = task
        f.attrs["description"] = description
        f.attrs["type"] = "reset"

    annotations = []
    for seg in segments:
        if seg.instance is None:
            continue
        inst = seg.instance
        annotations.append({
            "window_id": make_window_id(split, task, path.stem, seg.start),
            "split": split, "task": task, "recording": f"{split}/{task}/{path.name}",
            "start_frame": seg.start, "variant": inst.variant, "caption": inst.caption, "plan": inst.plan,
        })
    return annotations


def generate(out: Path | str, cfg: SyntheticConfig | None = None, data_cfg: DataConfig | None = None) -> dict:
    """Write `cfg.recordings` recordings, spread over the configured splits and all tasks."""
    cfg = cfg or SyntheticConfig()
    recordings, seed = cfg.recordings, cfg.seed
    data_cfg = data_cfg or DataConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = sorted(TASKS)
    unknown = sorted(set(cfg.unseen_tasks) - set(tasks))
    if unknown:
        raise ValueError(f"data.synthetic.unseen_tasks: {unknown} are not tasks of the synthetic data ({tasks})")
    seen = [t for t in tasks if t not in cfg.unseen_tasks]
    if not seen:
        raise ValueError("data.synthetic.unseen_tasks holds every task: the training splits would have none")
    annotations = []
    counts: dict[str, int] = {}
    for i in range(recordings):
        split = cfg.splits[i % len(cfg.splits)]
        # A test split's recordings go over every task, a training split's over the seen ones.
        allowed = tasks if split in data_cfg.test_splits else seen
        task = allowed[(i // len(cfg.splits)) % len(allowed)]
        index = counts.get(f"{split}/{task}", 0)
        counts[f"{split}/{task}"] = index + 1
        rng = np.random.default_rng([seed, i])
        path = out / split / task / f"{index}.hdf5"
        logger.info("writing %s", path)
        annotations += generate_recording(path, rng, task, split, cfg, data_cfg)
    with open(out / ANNOTATIONS_FILE, "w") as f:
        f.writelines(json.dumps(row) + "\n" for row in annotations)
    summary = {"recordings": recordings, "seed": seed, "windows": len(annotations),
               "width": cfg.width, "height": cfg.height, "tasks": tasks, "splits": list(cfg.splits),
               "unseen_tasks": list(cfg.unseen_tasks), "mid_motion_episodes": cfg.mid_motion_episodes}
    with open(out / "synthetic.json", "w") as f:
        json.dump(summary, f, indent=2)
    return summary


def load_annotations(root: Path | str) -> dict[str, dict]:
    """The ground-truth sidecar, keyed by window_id."""
    with open(Path(root) / ANNOTATIONS_FILE) as f:
        return {row["window_id"]: row for row in map(json.loads, f)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m empire.data.synthetic",
                                     description="Procedural recordings in exactly EgoDex's on-disk format.")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--recordings", type=int, default=SyntheticConfig.recordings)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width", type=int, default=SyntheticConfig.width)
    parser.add_argument("--height", type=int, default=SyntheticConfig.height)
    parser.add_argument("--splits", default=",".join(SyntheticConfig.splits))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = SyntheticConfig(recordings=args.recordings, seed=args.seed, width=args.width, height=args.height,
                          splits=tuple(args.splits.split(",")))
    summary = generate(args.out, cfg)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
