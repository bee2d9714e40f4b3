"""The synthetic scene and camera: EgoDex's intrinsics and image size, the table, a head camera."""

from __future__ import annotations

import numpy as np


EGODEX_INTRINSICS = np.array([[736.6339, 0.0, 960.0], [0.0, 736.6339, 540.0], [0.0, 0.0, 1.0]])
EGODEX_SIZE = (1920, 1080)
TABLE_Y = 0.72  # table surface height, world frame (ARKit: y up)


def look_at_camera(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world (OpenCV camera: x right, y down, z forward) looking at `target`."""
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    t = np.eye(4)
    t[:3, :3] = np.stack([right, down, forward], axis=1)
    t[:3, 3] = position
    return t


def scaled_intrinsics(width: int, height: int) -> np.ndarray:
    """EgoDex's intrinsics for a video resized from 1920x1080 to width x height."""
    k = EGODEX_INTRINSICS.copy()
    k[0] *= width / EGODEX_SIZE[0]
    k[1] *= height / EGODEX_SIZE[1]
    return k.astype(np.float32)
