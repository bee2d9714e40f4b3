"""Hands drawn onto images: predicted and ground-truth 21-joint skeletons projected with the
camera intrinsics (left hand blue, right hand red; the ground truth in a lighter shade, thinner).

Joints are in the camera frame of the observation (OpenCV axes: x right, y down, z forward). On
a later video frame they are first moved into that frame's camera: world = T_cam(obs) p,
p' = T_cam(t)^-1 world, with the recording's camera-to-world transforms.
"""

from __future__ import annotations

import numpy as np

# OpenPose order (docs/EGODEX.md): 0 wrist; thumb 1-4, index 5-8, middle 9-12, ring 13-16, little 17-20.
BONES = [(0, 1), (1, 2), (2, 3), (3, 4)] + [(0, s) for s in (5, 9, 13, 17)] + \
    [(s + i, s + i + 1) for s in (5, 9, 13, 17) for i in range(3)]
COLOURS = {"pred": ((40, 60, 255), (255, 60, 40)), "truth": ((170, 190, 255), (255, 190, 170))}  # RGB: left blue, right red


def project(points: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) camera-frame points -> (..., 2) pixels and (...) in front of the camera."""
    z = points[..., 2]
    in_front = z > 1e-3
    uv = points[..., :2] / np.where(in_front, z, 1.0)[..., None]
    pixels = uv @ np.asarray(intrinsics)[:2, :2].T + np.asarray(intrinsics)[:2, 2]
    return pixels, in_front


def move_to_frame(points: np.ndarray, camera_obs: np.ndarray, camera_t: np.ndarray) -> np.ndarray:
    """Points in the observation's camera frame -> the camera frame of frame t (4x4 camera-to-world)."""
    relative = np.linalg.inv(camera_t) @ camera_obs
    return points @ relative[:3, :3].T + relative[:3, 3]


def draw_hands(image: np.ndarray, joints: np.ndarray, intrinsics: np.ndarray, valid: np.ndarray | None = None,
               kind: str = "pred") -> np.ndarray:
    """Draw (2, 21, 3) joints of both hands onto an RGB image (a copy); `valid` (2,) skips hands."""
    import cv2

    out = np.ascontiguousarray(image.copy())
    pixels, in_front = project(np.asarray(joints, np.float64), intrinsics)
    thickness, radius = (2, 3) if kind == "pred" else (1, 2)
    for hand in range(2):
        if valid is not None and not valid[hand]:
            continue
        colour = COLOURS[kind][hand]
        p = pixels[hand]
        for a, b in BONES:
            if in_front[hand, a] and in_front[hand, b] and np.isfinite(p[[a, b]]).all():
                cv2.line(out, tuple(int(v) for v in p[a]), tuple(int(v) for v in p[b]), colour, thickness, cv2.LINE_AA)
        for j in range(21):
            if in_front[hand, j] and np.isfinite(p[j]).all():
                cv2.circle(out, tuple(int(v) for v in p[j]), radius, colour, -1, cv2.LINE_AA)
    return out


def render_window(image: np.ndarray, intrinsics: np.ndarray, pred: np.ndarray, truth: np.ndarray, valid: np.ndarray,
                  frames: tuple[int, ...] = (0, 29, 59), label: str = "") -> np.ndarray:
    """One observation image with predicted and true hands at a few horizon frames, side by side.
    pred, truth (60, 2, 21, 3); valid (60, 2)."""
    import cv2

    panels = []
    for f in frames:
        panel = draw_hands(image, truth[f], intrinsics, valid[f], "truth")
        panel = draw_hands(panel, pred[f], intrinsics, None, "pred")
        cv2.putText(panel, f"+{(f + 1) / 12:.1f}s", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
        panels.append(panel)
    strip = np.concatenate(panels, axis=1)
    if label:
        cv2.putText(strip, label[:90], (6, strip.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1,
                    cv2.LINE_AA)
    return strip
