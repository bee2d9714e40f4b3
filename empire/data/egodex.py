"""EgoDex recordings on disk: `<split>/<task>/<i>.hdf5` with a sibling `<i>.mp4`.

Facts this reader relies on (docs/EGODEX.md): row t of every dataset is video frame t;
`/transforms/<name>` holds (T, 4, 4) world-frame rigid transforms in metres; `camera` is
camera-to-world with an OpenCV-style camera frame (x right, y down, z forward), so a joint in
the camera frame of frame t is `inv(T_camera[t]) @ T_joint[t]`; `/confidences/<name>` is
optional. Files are opened lazily and datasets read on first use.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

SIDES = ("left", "right")  # hand index 0 = left, 1 = right

# The 21-joint MANO/OpenPose order: wrist, then thumb, index, middle, ring, little, each from
# the knuckle to the tip. ARKit's *Metacarpal joints are dropped (never tracked).
_FINGER_PARTS = ("Knuckle", "IntermediateBase", "IntermediateTip", "Tip")
HAND_JOINT_SUFFIXES: tuple[str, ...] = (
    "Hand",
    *(f"Thumb{p}" for p in _FINGER_PARTS),
    *(f"{finger}Finger{p}" for finger in ("Index", "Middle", "Ring", "Little") for p in _FINGER_PARTS),
)
assert len(HAND_JOINT_SUFFIXES) == 21

_BODY = ("hip", *(f"spine{i}" for i in range(1, 8)), *(f"neck{i}" for i in range(1, 5)))
_ARM = ("Shoulder", "Arm", "Forearm", "Hand")
_THUMB = tuple(f"Thumb{p}" for p in _FINGER_PARTS)
_FINGERS = tuple(
    f"{finger}Finger{p}"
    for finger in ("Index", "Middle", "Ring", "Little")
    for p in ("Metacarpal", *_FINGER_PARTS)
)
# All 69 transform names of an EgoDex file, in the files' (alphabetical) order.
TRANSFORM_NAMES: tuple[str, ...] = tuple(
    sorted(("camera", *_BODY, *(f"{s}{j}" for s in SIDES for j in (*_ARM, *_THUMB, *_FINGERS))))
)
assert len(TRANSFORM_NAMES) == 69


def hand_joint_names(side: str) -> tuple[str, ...]:
    """The 21 transform names of one hand ('left' or 'right') in MANO/OpenPose order."""
    if side not in SIDES:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    return tuple(side + suffix for suffix in HAND_JOINT_SUFFIXES)


class RecordingError(Exception):
    """A recording that cannot be used; the message names the file and the reason."""

    def __init__(self, path: os.PathLike | str, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


def _decode_attr(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray):
        return [_decode_attr(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        return value.item()
    return value


def fov_from_intrinsics(intrinsics: np.ndarray, width: int, height: int) -> tuple[float, float]:
    """Horizontal and vertical field of view in radians: 2 atan(w / 2 fx), 2 atan(h / 2 fy)."""
    fx, fy = float(intrinsics[0, 0]), float(intrinsics[1, 1])
    return 2.0 * math.atan(width / (2.0 * fx)), 2.0 * math.atan(height / (2.0 * fy))


class Recording:
    """One EgoDex recording. Use `read_recording(path)`; close it (or use `with`) when done."""

    def __init__(self, path: os.PathLike | str):
        import h5py

        self.path = Path(path)
        if not self.path.exists():
            raise RecordingError(self.path, "file does not exist")
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as e:  # truncated or not HDF5 at all
            raise RecordingError(self.path, f"cannot open as HDF5 ({e})") from e
        self._video: Any = None
        self._video_next = 0

    # -- context management ------------------------------------------------------------------
    def close(self) -> None:
        if self._video is not None:
            self._video.release()
            self._video = None
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Recording({str(self.path)!r}, frames={self.num_frames})"

    # -- structure ---------------------------------------------------------------------------
    def _dataset(self, key: str) -> Any:
        try:
            return self._h5[key]
        except KeyError:
            raise RecordingError(self.path, f"has no /{key}") from None

    @cached_property
    def num_frames(self) -> int:
        camera = self._dataset("transforms/camera")
        if camera.ndim != 3 or camera.shape[1:] != (4, 4):
            raise RecordingError(self.path, f"/transforms/camera has shape {camera.shape}, expected (T, 4, 4)")
        return int(camera.shape[0])

    @cached_property
    def intrinsics(self) -> np.ndarray:
        k = np.asarray(self._dataset("camera/intrinsic")[()], dtype=np.float32)
        if k.shape != (3, 3):
            raise RecordingError(self.path, f"/camera/intrinsic has shape {k.shape}, expected (3, 3)")
        return k

    @property
    def transform_names(self) -> list[str]:
        return list(self._dataset("transforms").keys())

    @property
    def has_confidences(self) -> bool:
        return "confidences" in self._h5

    @cached_property
    def attributes(self) -> dict[str, Any]:
        """The file's attributes with numpy and bytes values turned into Python ones."""
        return {k: _decode_attr(v) for k, v in self._h5.attrs.items()}

    @property
    def task(self) -> str:
        """The task folder name (the `task` attribute is spelled inconsistently across files)."""
        return self.path.parent.name

    @property
    def description(self) -> str:
        """Task description, selected as the official EgoDex loader does.

        Reversible tasks (`llm_type == 'reversible'`) carry two descriptions, one per direction;
        `which_llm_description` says which one this recording shows.
        """
        attrs = self.attributes
        if attrs.get("llm_type") == "reversible" and str(attrs.get("which_llm_description")) == "2":
            return str(attrs.get("llm_description2", ""))
        return str(attrs.get("llm_description", attrs.get("description", "")))

    # -- poses ---------------------------------------------------------------------------------
    def _read_transform(self, name: str) -> np.ndarray:
        data = np.asarray(self._dataset(f"transforms/{name}")[()], dtype=np.float64)
        if data.shape != (self.num_frames, 4, 4):
            raise RecordingError(
                self.path, f"/transforms/{name} has shape {data.shape}, expected ({self.num_frames}, 4, 4)"
            )
        return data

    def transforms_world(self, name: str) -> np.ndarray:
        """(T, 4, 4) world-frame transform of one of the 69 names."""
        return self._read_transform(name)

    @cached_property
    def camera_to_world(self) -> np.ndarray:
        return self._read_transform("camera")

    @cached_property
    def world_to_camera(self) -> np.ndarray:
        return np.linalg.inv(self.camera_to_world)

    def transforms_camera(self, name: str) -> np.ndarray:
        """(T, 4, 4) transform in the camera frame of the same frame: inv(T_camera[t]) @ T[t]."""
        return self.world_to_camera @ self._read_transform(name)

    def hand_transforms(self) -> np.ndarray:
        """(T, 2, 21, 4, 4) camera-frame transforms of both hands' 21 joints (0 = left)."""
        return np.stack(
            [np.stack([self.transforms_camera(n) for n in hand_joint_names(s)], axis=1) for s in SIDES],
            axis=1,
        )

    def hand_joints(self) -> np.ndarray:
        """(T, 2, 21, 3) joint positions in metres, camera frame of each frame; hand 0 = left."""
        return self.hand_transforms()[..., :3, 3]

    def hand_confidence(self) -> np.ndarray:
        """(T, 2, 21) tracking confidence; ones where the file has no /confidences group."""
        out = np.ones((self.num_frames, 2, 21), dtype=np.float32)
        if not self.has_confidences:
            return out
        for h, side in enumerate(SIDES):
            for j, name in enumerate(hand_joint_names(side)):
                conf = np.asarray(self._dataset(f"confidences/{name}")[()], dtype=np.float32)
                if conf.shape != (self.num_frames,):
                    raise RecordingError(
                        self.path, f"/confidences/{name} has shape {conf.shape}, expected ({self.num_frames},)"
                    )
                out[:, h, j] = conf
        return out

    # -- video ---------------------------------------------------------------------------------
    @property
    def video_path(self) -> Path:
        return self.path.with_suffix(".mp4")

    @property
    def has_video(self) -> bool:
        return self.video_path.exists()

    def _capture(self) -> Any:
        import cv2

        if self._video is None:
            if not self.has_video:
                raise RecordingError(self.path, f"has no video ({self.video_path.name} is missing)")
            cap = cv2.VideoCapture(str(self.video_path))
            if not cap.isOpened():
                raise RecordingError(self.path, f"video {self.video_path.name} cannot be opened")
            self._video, self._video_next = cap, 0
        return self._video

    @cached_property
    def video_size(self) -> tuple[int, int]:
        """(width, height) of the video in pixels."""
        import cv2

        cap = self._capture()
        return int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))

    @cached_property
    def num_video_frames(self) -> int:
        """Frame count from the container header (checked against decoding by `check_video`)."""
        import cv2

        return int(self._capture().get(cv2.CAP_PROP_FRAME_COUNT))

    def check_video(self) -> None:
        """Raise RecordingError unless the video exists and decodes frame T - 1 (row t = frame t)."""
        count = self.num_video_frames
        if count < self.num_frames:
            raise RecordingError(
                self.path, f"video {self.video_path.name} has {count} frames, the HDF5 has {self.num_frames}"
            )
        try:
            self.frame(self.num_frames - 1)
        except RecordingError:
            raise RecordingError(
                self.path, f"video {self.video_path.name} does not decode frame {self.num_frames - 1} "
                f"(truncated; the HDF5 has {self.num_frames} frames)"
            ) from None

    def frame(self, t: int) -> np.ndarray:
        """Video frame t as an RGB uint8 image of shape (H, W, 3)."""
        import cv2

        if not 0 <= t < self.num_frames:
            raise IndexError(f"{self.path}: frame {t} outside [0, {self.num_frames})")
        cap = self._capture()
        if t != self._video_next:  # sequential reads skip the seek
            cap.set(cv2.CAP_PROP_POS_FRAMES, t)
        ok, bgr = cap.read()
        if not ok:
            self._video_next = -1
            raise RecordingError(self.path, f"video {self.video_path.name} has no frame {t}")
        self._video_next = t + 1
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def frames(self) -> Iterator[np.ndarray]:
        """Every frame in order, RGB uint8."""
        for t in range(self.num_frames):
            yield self.frame(t)


def read_recording(path: os.PathLike | str) -> Recording:
    """Open one EgoDex `.hdf5` (and its sibling `.mp4`) lazily."""
    return Recording(path)


def list_recordings(root: os.PathLike | str) -> list[Path]:
    """Every `.hdf5` under `root` (any depth), sorted, so a split, a task or a whole dataset works."""
    root = Path(root)
    if root.is_file():
        return [root]
    if not root.is_dir():
        raise FileNotFoundError(f"EgoDex root {root} does not exist")
    return sorted(root.rglob("*.hdf5"), key=lambda p: (str(p.parent), _index_key(p.stem)))


def recording_names(root) -> list[str]:
    """Every `.hdf5` under `root` (a folder, a filesystem URI or a Store: empire.storage) as
    paths relative to it, in `list_recordings`' order."""
    from empire.storage import as_store

    store = as_store(root)
    if store.local:
        base = Path(store.root)
        return [str(p.relative_to(base)) for p in list_recordings(base)] if base.is_dir() else []
    names = store.list("", ".hdf5", recursive=True)
    return sorted(names, key=lambda n: (os.path.dirname(n), _index_key(Path(n).stem)))


@contextmanager
def staged_recording(root, name: str) -> Iterator[tuple[Path, Path]]:
    """(root, recording) as local paths for recording `name` (<split>/<task>/<i>.hdf5) under
    `root` (a folder, a filesystem URI or a Store). HDF5 and video decoding read local files:
    a recording on an object store is copied, with its video, into a temporary folder under the
    same relative path (so its window ids are the same), removed on exit."""
    import tempfile

    import pyarrow.fs as pafs

    from empire.storage import as_store

    store = as_store(root)
    if store.local:
        yield Path(store.root), Path(store.root) / name
        return
    with tempfile.TemporaryDirectory(prefix="empire-recording-") as tmp:
        for rel in (name, str(Path(name).with_suffix(".mp4"))):
            if store.is_file(rel):
                (Path(tmp) / rel).parent.mkdir(parents=True, exist_ok=True)
                pafs.copy_files(store.path(rel), str(Path(tmp) / rel), source_filesystem=store.fs,
                                destination_filesystem=pafs.LocalFileSystem())
        yield Path(tmp), Path(tmp) / name


def _index_key(stem: str) -> tuple[int, str]:
    return (int(stem), "") if stem.isdigit() else (1 << 62, stem)
