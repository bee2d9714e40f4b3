"""Episodes and 5-second forecasting windows (paper, Dataset (B); docs/WINDOWS.md).

A recording is split into episodes, each episode into non-overlapping windows:

- Episode rule. An episode ends where neither hand is valid for at least
  `episode_gap_frames` consecutive frames (the hands left the view between two takes), or
  where the camera jumps more than `max_camera_step_m` between two frames (ARKit
  relocalisation). The frames of the gap itself belong to no episode. A recording with no
  such event is one episode.
- Window rule. Inside an episode [e0, e1), windows start at e0, e0 + 150, e0 + 300, ...; a window
  starting at s needs frames s .. s + 150, i.e. s + 150 <= e1 - 1. The last future pose of one
  window is the observation frame of the next, so windows share a boundary instant and no
  interval of motion.
- Sampling. The window's first frame is the observation and the current state; the 60 future
  poses are sampled at 12 fps, source times s + 2.5 k for k = 1..60. Positions are linearly
  interpolated between the two neighbouring frames, rotations spherically (slerp). A sample is
  valid when both of its neighbours are.
- Every pose of a window is expressed in the camera frame of its observation frame.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from empire.config import DataConfig
from empire.data.egodex import Recording, RecordingError, fov_from_intrinsics, read_recording
from empire.geometry import slerp_rotations

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Skipped:
    """An input that produced no window, with the reason; `window_id` is set for one window."""

    source: str
    reason: str
    window_id: str | None = None

    def __str__(self) -> str:
        what = self.window_id or self.source
        return f"{what}: {self.reason}"


@dataclass
class Window:
    """One forecasting window. Arrays are float32 unless noted; index 0 is the current frame.

    `joints` (61, 2, 21, 3) and `wrist` (61, 2, 4, 4) are the observation frame's camera frame,
    sampled at target fps; `source_*` hold the window's raw frames at source fps (151), in the
    same camera frame, for fitting at full rate.
    """

    window_id: str
    split: str
    task: str
    recording: str
    episode: int
    start_frame: int
    description: str
    intrinsics: np.ndarray  # (3, 3)
    image_size: tuple[int, int]  # (width, height) of the observation image
    fov: tuple[float, float]  # (horizontal, vertical) radians
    sample_times: np.ndarray  # (61,) source frame times, float64
    joints: np.ndarray  # (61, 2, 21, 3)
    wrist: np.ndarray  # (61, 2, 4, 4)
    confidence: np.ndarray  # (61, 2, 21)
    valid: np.ndarray  # (61, 2) bool
    source_joints: np.ndarray  # (151, 2, 21, 3)
    source_wrist: np.ndarray  # (151, 2, 4, 4)
    source_confidence: np.ndarray  # (151, 2, 21)
    source_valid: np.ndarray  # (151, 2) bool
    has_video: bool = True

    @property
    def future_joints(self) -> np.ndarray:
        return self.joints[1:]


@dataclass
class RecordingWindows:
    """What windowing made of one recording: its windows and everything it skipped."""

    source: str
    num_frames: int = 0
    episodes: list[tuple[int, int]] = field(default_factory=list)
    windows: list[Window] = field(default_factory=list)
    skipped: list[Skipped] = field(default_factory=list)

    def __iter__(self):  # `for window in windows_from_recording(...)` reads as it should
        return iter(self.windows)

    def __len__(self) -> int:
        return len(self.windows)


def make_window_id(split: str, task: str, recording_stem: str, start_frame: int) -> str:
    """Stable window key: `split/task/recording:start_frame`."""
    return f"{split}/{task}/{recording_stem}:{start_frame}"


def sample_at(values: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Linear interpolation of per-frame values (T, ...) at fractional frame times (N,)."""
    lo = np.floor(times).astype(int)
    hi = np.minimum(lo + 1, len(values) - 1)
    alpha = (times - lo).reshape(-1, *([1] * (values.ndim - 1)))
    return (1.0 - alpha) * values[lo] + alpha * values[hi]


def sample_transforms_at(transforms: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(T, ..., 4, 4) rigid transforms at fractional times: lerp translation, slerp rotation."""
    lo = np.floor(times).astype(int)
    hi = np.minimum(lo + 1, len(transforms) - 1)
    alpha = times - lo
    out = np.zeros((len(times), *transforms.shape[1:]))
    out[..., 3, 3] = 1.0
    out[..., :3, 3] = sample_at(transforms[..., :3, 3], times)
    out[..., :3, :3] = slerp_rotations(transforms[lo][..., :3, :3], transforms[hi][..., :3, :3], alpha)
    return out


def sample_mask_at(mask: np.ndarray, times: np.ndarray) -> np.ndarray:
    """A sample is valid where both neighbouring frames are."""
    lo = np.floor(times).astype(int)
    hi = np.minimum(np.ceil(times).astype(int), len(mask) - 1)
    return mask[lo] & mask[hi]


# -- episodes -------------------------------------------------------------------------------
def hand_validity(joints: np.ndarray, confidence: np.ndarray, min_confidence: float) -> np.ndarray:
    """(T, 2) bool: wrist confidence >= threshold and all 21 joints finite."""
    finite = np.isfinite(joints).all(axis=(-1, -2))
    return finite & (confidence[..., 0] >= min_confidence)


def split_episodes(valid: np.ndarray, camera_to_world: np.ndarray, cfg: DataConfig) -> list[tuple[int, int]]:
    """Episodes [start, end) of a recording by the rule in this module's docstring."""
    num_frames = len(valid)
    any_hand = valid.any(axis=1)
    cut = np.zeros(num_frames, dtype=bool)  # frames that belong to no episode
    run_start = None
    for t in range(num_frames + 1):
        if t < num_frames and not any_hand[t]:
            run_start = t if run_start is None else run_start
            continue
        if run_start is not None and t - run_start >= cfg.episode_gap_frames:
            cut[run_start:t] = True
        run_start = None
    position = camera_to_world[:, :3, 3]
    step = np.linalg.norm(np.diff(position, axis=0), axis=1)
    jumps = set((np.flatnonzero(~(step <= cfg.max_camera_step_m)) + 1).tolist())  # NaN jumps too

    episodes, start = [], None
    for t in range(num_frames + 1):
        boundary = t == num_frames or cut[t] or t in jumps
        if boundary and start is not None:
            episodes.append((start, t))
            start = None
        if t < num_frames and not cut[t] and start is None:
            start = t
    return episodes


def _uncovered(episodes: list[tuple[int, int]], num_frames: int) -> list[tuple[int, int]]:
    """Frame ranges outside every episode (tracking gaps)."""
    out, t = [], 0
    for e0, e1 in [*episodes, (num_frames, num_frames)]:
        if e0 > t:
            out.append((t, e0))
        t = e1
    return out


def window_starts(episode: tuple[int, int], cfg: DataConfig) -> list[int]:
    """Start frames of the windows of one episode [e0, e1), each with its `window_frames + 1`
    frames inside the episode: with `data.window_grid=stride` every `window_stride_frames` from
    e0 (non-overlapping when 0); with `target_fps` every frame of the recording's target_fps
    grid rounded onto source frames, rint(k * 2.5) (numpy's rint: halves to even)."""
    e0, e1 = episode
    last = e1 - cfg.window_frames  # starts below this
    if cfg.window_grid == "target_fps":
        step = cfg.source_step
        ks = np.arange(max(0, int(np.floor(e0 / step)) - 1), int(np.ceil(last / step)) + 1)
        grid = np.unique(np.rint(ks * step).astype(int))
        return [int(t) for t in grid if e0 <= t < last]
    return list(range(e0, last, cfg.window_stride_frames or cfg.window_frames))


# -- windows --------------------------------------------------------------------------------
def _check_recording(rec: Recording, cfg: DataConfig) -> None:
    """Raise RecordingError for a file that cannot yield any window, naming why."""
    if "camera" not in rec.transform_names:
        raise RecordingError(rec.path, "has no /transforms/camera")
    _ = rec.intrinsics  # raises on a missing or misshapen /camera/intrinsic
    num_frames = rec.num_frames
    if num_frames < cfg.window_frames + 1:
        raise RecordingError(
            rec.path,
            f"has {num_frames} frames, shorter than one window ({cfg.window_frames + 1} frames: "
            f"{cfg.window_frames / cfg.source_fps:.0f} s at {cfg.source_fps} fps)",
        )
    if not np.isfinite(rec.camera_to_world).all():
        bad = np.flatnonzero(~np.isfinite(rec.camera_to_world).all(axis=(1, 2)))
        raise RecordingError(rec.path, f"/transforms/camera is NaN or infinite in {len(bad)} frames (first {bad[0]})")
    if cfg.require_video:
        if not rec.has_video:
            raise RecordingError(rec.path, f"has no video ({rec.video_path.name} is missing)")
        rec.check_video()


def windows_from_recording(
    path: str | Path, cfg: DataConfig, split: str | None = None, root: str | Path | None = None
) -> RecordingWindows:
    """Every window of one recording, or the reasons it has none. Never raises on bad data.

    `split` defaults to the folder above the task folder (`<split>/<task>/<i>.hdf5`); `root`,
    when given, makes `RecordingWindows.source` relative to it.
    """
    path = Path(path)
    source = str(path.relative_to(root)) if root is not None else str(path)
    result = RecordingWindows(source=source)
    split = split or path.parent.parent.name
    task = path.parent.name
    try:
        rec = read_recording(path)
    except RecordingError as e:
        result.skipped.append(Skipped(source, e.reason))
        return result
    with rec:
        try:
            _check_recording(rec, cfg)
            result.num_frames = rec.num_frames
            transforms = rec.hand_transforms()  # (T, 2, 21, 4, 4) per-frame camera frame
            confidence = rec.hand_confidence()
            image_size = rec.video_size if rec.has_video else _nominal_image_size(rec.intrinsics)
        except RecordingError as e:
            result.skipped.append(Skipped(source, e.reason))
            return result
        except (OSError, KeyError, ValueError, TypeError) as e:  # h5py on a damaged file
            result.skipped.append(Skipped(source, f"unreadable HDF5 content ({type(e).__name__}: {e})"))
            return result

        joints = transforms[..., :3, 3]
        valid = hand_validity(joints, confidence, cfg.min_hand_confidence)
        result.episodes = split_episodes(valid, rec.camera_to_world, cfg)
        for g0, g1 in _uncovered(result.episodes, rec.num_frames):
            result.skipped.append(Skipped(
                source, f"frames {g0}-{g1 - 1} belong to no episode: neither hand valid for {g1 - g0} frames "
                        f"(low confidence or NaN joints)"))
        world_to_camera = rec.world_to_camera
        camera_to_world = rec.camera_to_world
        fov = fov_from_intrinsics(rec.intrinsics, *image_size)
        offsets = np.arange(cfg.future_frames + 1) * cfg.source_step

        for episode_index, episode in enumerate(result.episodes):
            starts = window_starts(episode, cfg)
            if not starts:
                result.skipped.append(
                    Skipped(source, f"episode {episode_index} (frames {episode[0]}-{episode[1] - 1}) "
                            f"is shorter than one window")
                )
            for start in starts:
                window_id = make_window_id(split, task, path.stem, start)
                frames = slice(start, start + cfg.window_frames + 1)
                # Re-express frame t's camera-frame poses in the observation frame's camera:
                # inv(T_cam[s]) @ T_cam[t] @ (inv(T_cam[t]) @ T_world[t]) = inv(T_cam[s]) @ T_world[t].
                relative = world_to_camera[start] @ camera_to_world[frames]  # (151, 4, 4)
                src = np.einsum("tij,thkjl->thkil", relative, transforms[frames])
                src_valid = valid[frames]
                reason = _window_reason(src_valid, offsets, cfg)
                if reason:
                    result.skipped.append(Skipped(source, reason, window_id))
                    continue
                src_joints = np.where(np.isfinite(src[..., :3, 3]), src[..., :3, 3], 0.0)
                src_wrist = np.where(np.isfinite(src[:, :, 0]), src[:, :, 0], np.eye(4))
                result.windows.append(
                    Window(
                        window_id=window_id,
                        split=split,
                        task=task,
                        recording=source,
                        episode=episode_index,
                        start_frame=start,
                        description=rec.description,
                        intrinsics=rec.intrinsics.astype(np.float32),
                        image_size=image_size,
                        fov=fov,
                        sample_times=start + offsets,
                        joints=sample_at(src_joints, offsets).astype(np.float32),
                        wrist=sample_transforms_at(src_wrist, offsets).astype(np.float32),
                        confidence=sample_at(confidence[frames], offsets).astype(np.float32),
                        valid=sample_mask_at(src_valid, offsets),
                        source_joints=src_joints.astype(np.float32),
                        source_wrist=src_wrist.astype(np.float32),
                        source_confidence=confidence[frames].astype(np.float32),
                        source_valid=src_valid,
                        has_video=rec.has_video,
                    )
                )
    return result


def _nominal_image_size(intrinsics: np.ndarray) -> tuple[int, int]:
    """Image size implied by a centred principal point (for recordings without video)."""
    return int(round(2 * intrinsics[0, 2])), int(round(2 * intrinsics[1, 2]))


def _window_reason(src_valid: np.ndarray, offsets: np.ndarray, cfg: DataConfig) -> str | None:
    sampled = sample_mask_at(src_valid, offsets)
    if not sampled[0].any():
        return "no valid hand in the observation frame (low confidence or NaN joints)"
    fraction = sampled.any(axis=1).mean()
    if fraction < cfg.min_valid_fraction:
        return (
            f"only {fraction:.0%} of sampled frames have a valid hand "
            f"(needs {cfg.min_valid_fraction:.0%}; low confidence or NaN joints)"
        )
    return None


def iter_windows(
    paths: list[Path], cfg: DataConfig, root: str | Path | None = None
) -> Iterator[RecordingWindows]:
    for path in paths:
        result = windows_from_recording(path, cfg, root=root)
        for skipped in result.skipped:
            logger.info("skipped %s", skipped)
        yield result


def summarize(results: list[RecordingWindows]) -> dict:
    """Counts for a manifest: recordings seen/used, windows by split and task, every skip."""
    by_split: dict[str, int] = {}
    by_task: dict[str, int] = {}
    for result in results:
        for w in result.windows:
            by_split[w.split] = by_split.get(w.split, 0) + 1
            by_task[w.task] = by_task.get(w.task, 0) + 1
    skipped = [s for r in results for s in r.skipped]
    return {
        "recordings_seen": len(results),
        "recordings_used": sum(1 for r in results if r.windows),
        "episodes": sum(len(r.episodes) for r in results),
        "windows": sum(len(r.windows) for r in results),
        "windows_by_split": dict(sorted(by_split.items())),
        "windows_by_task": dict(sorted(by_task.items())),
        # Every entry of `skipped` is one of three kinds, counted apart (the sum is len(skipped)):
        # a recording that could not be read or checked, a span of frames of a readable
        # recording that belongs to no episode (no hand valid; its frames are simply not used),
        # and a window cut from an episode but rejected.
        "recordings_skipped": sum(1 for r in results if not r.num_frames),
        "spans_left_out": sum(1 for r in results if r.num_frames for s in r.skipped if s.window_id is None),
        "windows_skipped": sum(1 for s in skipped if s.window_id is not None),
        "skipped": [{"source": s.source, "window_id": s.window_id, "reason": s.reason} for s in skipped],
    }
