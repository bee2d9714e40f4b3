"""ARKit-style hand skeletons posed by a grip in [0, 1] and placed by their wrists (synthetic data)."""

from __future__ import annotations

import functools
import math

import numpy as np

from empire.hands import template
from empire.data.synthetic.scene import TABLE_Y

# -- hand skeleton: ARKit's template (empire.hands.template), posed by a grip in [0, 1] -------
_METACARPAL_X = -0.025
_GRASP_OFFSET = np.array([-0.085, -0.045, 0.012])  # where a held object's centre sits (right hand)


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _frame_for(direction: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Joint frame with x opposite the bone direction (ARKit, right hand) and z along `axis`."""
    x = -direction / np.linalg.norm(direction)
    z = axis - np.dot(axis, x) * x
    z /= np.linalg.norm(z)
    return np.stack([x, np.cross(z, x), z], axis=1)


def hand_local_transforms(grip: float) -> dict[str, np.ndarray]:
    """4x4 transforms of a right hand's 25 joints in its wrist frame for a grip in [0, 1]."""
    return _hand_local_transforms(round(float(grip), 3))  # 1e-3 of grip moves a tip < 0.1 mm


@functools.lru_cache(maxsize=2048)
def _hand_local_transforms(grip: float) -> dict[str, np.ndarray]:
    out = {"Hand": np.eye(4)}

    def put(name: str, position: np.ndarray, rotation: np.ndarray) -> None:
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = rotation, position
        out[name] = t

    for finger in ("Thumb", *template.FINGERS):
        d0, axis = template.finger_direction(finger), template.flexion_axis(finger)
        base = _frame_for(d0, axis)
        knuckle = np.array(template.KNUCKLES[finger])
        if finger == "Thumb":
            prefix, flex = "Thumb", np.cumsum([0.5 * grip, 0.1 + 0.4 * grip, 0.1 + 0.4 * grip])
        else:
            prefix, flex = f"{finger}Finger", np.cumsum([0.15 + 1.0 * grip, 0.2 + 1.2 * grip, 0.1 + 0.7 * grip])
            put(f"{prefix}Metacarpal", np.array([_METACARPAL_X, knuckle[1], knuckle[2] * 0.7]), base)
        position = knuckle
        for part, length, angle in zip(("Knuckle", "IntermediateBase", "IntermediateTip"),
                                       template.BONES[finger], flex):
            rotation = _rodrigues(axis, angle) @ base
            put(prefix + part, position, rotation)
            position = position + length * (_rodrigues(axis, angle) @ d0)
        put(f"{prefix}Tip", position, rotation)
    return out


def mirror_local(local: np.ndarray) -> np.ndarray:
    """Left hand from right: point reflection of positions, rotations unchanged (as in EgoDex)."""
    out = local.copy()
    out[:3, 3] *= -1.0
    return out


# Wrist orientations, palm down, fingers pointing away from the body (world -z).
_BASE_ROTATION = {
    "right": np.stack([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]], axis=1),
    "left": np.stack([[0, 0, -1.0], [0, -1.0, 0], [-1.0, 0, 0]], axis=1),
}
SHOULDER = {"left": np.array([-0.18, 1.05, 0.05]), "right": np.array([0.18, 1.05, 0.05])}
REST = {"left": np.array([-0.19, TABLE_Y + 0.05, -0.25]), "right": np.array([0.19, TABLE_Y + 0.05, -0.25])}
OUT_OF_VIEW = {"left": np.array([-0.30, TABLE_Y - 0.25, 0.05]), "right": np.array([0.30, TABLE_Y - 0.25, 0.05])}


def wrist_rotation(side: str, position: np.ndarray) -> np.ndarray:
    """Palm-down wrist pointing from the shoulder towards the hand's position."""
    d = position - SHOULDER[side]
    yaw = math.atan2(-d[0], -d[2])
    return _rodrigues(np.array([0.0, 1.0, 0.0]), yaw) @ _rodrigues(np.array([1.0, 0.0, 0.0]), -0.35) @ _BASE_ROTATION[side]


def grasp_point(side: str, position: np.ndarray) -> np.ndarray:
    offset = _GRASP_OFFSET if side == "right" else -_GRASP_OFFSET
    return position + wrist_rotation(side, position) @ offset


def wrist_for_grasp(side: str, target: np.ndarray) -> np.ndarray:
    """Wrist position that puts the grasp point on `target` (two fixed-point steps suffice)."""
    return np.array(_wrist_for_grasp(side, tuple(float(v) for v in target)))


# The task scripts place objects on a small grid (hands x places x depths), so a few dozen targets
# recur in every instance: `plan_catalogue` samples 8,000 instances, which took Stage I's scoring
# 2.7 s of solving the same targets again (0.5 s with this cache, in a fresh process).
@functools.lru_cache(maxsize=4096)
def _wrist_for_grasp(side: str, target: tuple[float, float, float]) -> tuple[float, float, float]:
    goal = np.array(target)
    position = goal.copy()
    for _ in range(3):
        position = position + (goal - grasp_point(side, position))
    return tuple(float(v) for v in position)
