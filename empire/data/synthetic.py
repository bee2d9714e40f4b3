"""Procedural recordings in exactly EgoDex's on-disk format, with ground-truth annotations.

    python -m empire.data.synthetic --out DIR --recordings N --seed S [--width W --height H]

Writes `DIR/<split>/<task>/<i>.hdf5` + `<i>.mp4` (same groups, 69 transform names, shapes,
dtypes and attributes as EgoDex; intrinsics are EgoDex's scaled to the video size) and
`DIR/annotations.jsonl`, one line per forecasting window with the paper's caption format and a
`<cot>` plan (docs/SYNTHETIC.md). Deterministic for a seed.

The scene is a tabletop seen from a head-mounted camera: rendered objects and two animated
ARKit-style hand skeletons. Every forecasting window holds one task instance. Each task has
variants (which hand acts, where the objects are, which object moves) that the first frame
shows and the coarse caption does not, so a planner must look at the image to plan.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from empire.config import DataConfig, SyntheticConfig
from empire.data.egodex import SIDES, TRANSFORM_NAMES
from empire.data.windows import make_window_id
from empire.hands import template

logger = logging.getLogger(__name__)

EGODEX_INTRINSICS = np.array([[736.6339, 0.0, 960.0], [0.0, 736.6339, 540.0], [0.0, 0.0, 1.0]])
EGODEX_SIZE = (1920, 1080)
TABLE_Y = 0.72  # table surface height, world frame (ARKit: y up)
ANNOTATIONS_FILE = "annotations.jsonl"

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


def _mirror(local: np.ndarray) -> np.ndarray:
    """Left hand from right: point reflection of positions, rotations unchanged (as in EgoDex)."""
    out = local.copy()
    out[:3, 3] *= -1.0
    return out


# Wrist orientations, palm down, fingers pointing away from the body (world -z).
_BASE_ROTATION = {
    "right": np.stack([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]], axis=1),
    "left": np.stack([[0, 0, -1.0], [0, -1.0, 0], [-1.0, 0, 0]], axis=1),
}
_SHOULDER = {"left": np.array([-0.18, 1.05, 0.05]), "right": np.array([0.18, 1.05, 0.05])}
REST = {"left": np.array([-0.19, TABLE_Y + 0.05, -0.25]), "right": np.array([0.19, TABLE_Y + 0.05, -0.25])}
OUT_OF_VIEW = {"left": np.array([-0.30, TABLE_Y - 0.25, 0.05]), "right": np.array([0.30, TABLE_Y - 0.25, 0.05])}


def wrist_rotation(side: str, position: np.ndarray) -> np.ndarray:
    """Palm-down wrist pointing from the shoulder towards the hand's position."""
    d = position - _SHOULDER[side]
    yaw = math.atan2(-d[0], -d[2])
    return _rodrigues(np.array([0.0, 1.0, 0.0]), yaw) @ _rodrigues(np.array([1.0, 0.0, 0.0]), -0.35) @ _BASE_ROTATION[side]


def grasp_point(side: str, position: np.ndarray) -> np.ndarray:
    offset = _GRASP_OFFSET if side == "right" else -_GRASP_OFFSET
    return position + wrist_rotation(side, position) @ offset


def wrist_for_grasp(side: str, target: np.ndarray) -> np.ndarray:
    """Wrist position that puts the grasp point on `target` (two fixed-point steps suffice)."""
    position = target.copy()
    for _ in range(3):
        position = position + (target - grasp_point(side, position))
    return position


# -- task scripts -------------------------------------------------------------------------
@dataclass
class SceneObject:
    name: str
    kind: str  # "box" | "disc" | "ball"
    color: tuple[int, int, int]  # RGB
    size: tuple[float, float, float]  # box: (x, y, z) extents; disc/ball: (radius, height, _)
    position: np.ndarray  # centre, world frame


@dataclass
class Instance:
    """One task instance = one 150-frame forecasting window."""

    task: str
    variant: dict
    caption: str
    plan: str
    objects: list[SceneObject]
    # Per hand: keyframes (frame, wrist position, grip); attachments (object, hand, t0, t1).
    keys: dict[str, list[tuple[int, np.ndarray, float]]]
    attach: list[tuple[str, str, int, int]] = field(default_factory=list)


COLORS = {"red": (200, 40, 40), "blue": (40, 70, 200), "green": (40, 160, 60), "yellow": (220, 190, 30)}
_PLACES = {"left": -0.14, "center": 0.0, "right": 0.14}
_DEPTHS = {"near": -0.36, "far": -0.50}


def _on_table(x: float, z: float, height: float) -> np.ndarray:
    return np.array([x, TABLE_Y + height, z])


def _idle(side: str) -> list[tuple[int, np.ndarray, float]]:
    return [(0, REST[side], 0.1), (150, REST[side], 0.1)]


def _pick_place(rng: np.random.Generator) -> Instance:
    hand = str(rng.choice(SIDES))
    other = "left" if hand == "right" else "right"
    color = str(rng.choice(list(COLORS)))
    start_side = hand if rng.random() < 0.7 else "center"
    target_side = str(rng.choice([s for s in _PLACES if s != start_side]))
    start_depth, target_depth = str(rng.choice(list(_DEPTHS))), str(rng.choice(list(_DEPTHS)))
    half = 0.025
    cube = SceneObject("cube", "box", COLORS[color], (2 * half,) * 3,
                       _on_table(_PLACES[start_side], _DEPTHS[start_depth], half))
    plate = SceneObject("plate", "disc", (235, 235, 235), (0.07, 0.008, 0.0),
                        _on_table(_PLACES[target_side], _DEPTHS[target_depth], 0.004))
    grasp = wrist_for_grasp(hand, cube.position)
    place = wrist_for_grasp(hand, plate.position + np.array([0, 0.008 + half - 0.004, 0]))
    up = np.array([0, 0.09, 0])
    keys = {
        hand: [(0, REST[hand], 0.1), (35, grasp + up, 0.0), (48, grasp, 0.0), (56, grasp, 0.85),
               (80, place + up, 0.85), (92, place, 0.85), (100, place, 0.0), (135, REST[hand], 0.1),
               (150, REST[hand], 0.1)],
        other: _idle(other),
    }
    where_from = f"{start_depth} {start_side}" if start_side != "center" else f"{start_depth} centre"
    where_to = f"{target_depth} {target_side}" if target_side != "center" else f"{target_depth} centre"
    caption = (f"Left hand: Pick up the {color} cube and place it on the plate. Right hand: None." if hand == "left"
               else f"Left hand: None. Right hand: Pick up the {color} cube and place it on the plate.")
    plan = (
        f"<cot>1. First, the {hand} hand reaches toward the {color} cube at the {where_from} of the table. "
        f"2. The {hand} hand closes its fingers around the cube and grasps it. "
        f"3. Then the {hand} hand lifts the cube and carries it toward the plate at the {where_to}. "
        f"4. Next, the {hand} hand lowers the cube onto the plate and releases it. "
        f"5. Finally, the {hand} hand withdraws to rest while the {other} hand stays idle.</cot>"
    )
    return Instance("pick_place", {"hand": hand, "color": color, "from": where_from, "to": where_to},
                    caption, plan, [plate, cube], keys, [("cube", hand, 56, 100)])


def _stack_cubes(rng: np.random.Generator) -> Instance:
    hand = str(rng.choice(SIDES))
    other = "left" if hand == "right" else "right"
    small_color, big_color = (str(c) for c in rng.choice(list(COLORS), size=2, replace=False))
    small_side = str(rng.choice(["left", "right"]))
    big_side = "right" if small_side == "left" else "left"
    big_half, small_half = 0.035, 0.02
    big = SceneObject("big cube", "box", COLORS[big_color], (2 * big_half,) * 3,
                      _on_table(_PLACES[big_side] * 0.8, -0.45, big_half))
    small = SceneObject("small cube", "box", COLORS[small_color], (2 * small_half,) * 3,
                        _on_table(_PLACES[small_side] * 0.8, -0.38, small_half))
    grasp = wrist_for_grasp(hand, small.position)
    place = wrist_for_grasp(hand, big.position + np.array([0, big_half + small_half, 0]))
    up = np.array([0, 0.08, 0])
    keys = {
        hand: [(0, REST[hand], 0.1), (32, grasp + up, 0.0), (45, grasp, 0.0), (53, grasp, 0.9),
               (78, place + up, 0.9), (90, place, 0.9), (98, place, 0.0), (135, REST[hand], 0.1),
               (150, REST[hand], 0.1)],
        other: _idle(other),
    }
    caption = ("Left hand: Stack one cube on the other. Right hand: None." if hand == "left"
               else "Left hand: None. Right hand: Stack one cube on the other.")
    plan = (
        f"<cot>1. First, the {hand} hand reaches to the small {small_color} cube on the {small_side} side. "
        f"2. The {hand} hand pinches the small {small_color} cube between thumb and fingers. "
        f"3. Then it lifts the cube and moves it over the big {big_color} cube on the {big_side}. "
        f"4. Next, the {hand} hand lowers the small cube onto the big cube and opens its grasp. "
        f"5. Finally, the {hand} hand returns to rest; the {other} hand stays inactive.</cot>"
    )
    return Instance("stack_cubes", {"hand": hand, "small": small_color, "big": big_color, "small_side": small_side},
                    caption, plan, [big, small], keys, [("small cube", hand, 53, 98)])


def _open_close_box(rng: np.random.Generator) -> Instance:
    lifter = str(rng.choice(SIDES))
    holder = "left" if lifter == "right" else "right"
    color = str(rng.choice(list(COLORS)))
    place = str(rng.choice(list(_PLACES)))
    body_h, lid_h = 0.07, 0.02
    x = _PLACES[place] * 0.8
    body = SceneObject("box", "box", COLORS[color], (0.14, body_h, 0.10), _on_table(x, -0.45, body_h / 2))
    lid = SceneObject("lid", "box", (90, 60, 40), (0.15, lid_h, 0.11), _on_table(x, -0.45, body_h + lid_h / 2))
    # The knob marks the side the lid is lifted from, so the image shows which hand lifts.
    knob_dx = -0.05 if lifter == "left" else 0.05
    knob = SceneObject("knob", "ball", (250, 250, 250), (0.012, 0, 0),
                       _on_table(x + knob_dx, -0.45, body_h + lid_h + 0.012))
    hold = wrist_for_grasp(holder, body.position + np.array([-knob_dx * 1.4, 0.0, 0.0]))
    grasp = wrist_for_grasp(lifter, knob.position)
    up = np.array([0, 0.10, 0.03])
    keys = {
        holder: [(0, REST[holder], 0.1), (30, hold, 0.3), (120, hold, 0.3), (145, REST[holder], 0.1),
                 (150, REST[holder], 0.1)],
        lifter: [(0, REST[lifter], 0.1), (30, grasp + np.array([0, 0.06, 0]), 0.0), (40, grasp, 0.0),
                 (46, grasp, 0.8), (66, grasp + up, 0.8), (82, grasp + up, 0.8), (100, grasp, 0.8),
                 (106, grasp, 0.0), (135, REST[lifter], 0.1), (150, REST[lifter], 0.1)],
    }
    caption = "Left hand: Open and close the box. Right hand: Open and close the box."
    plan = (
        f"<cot>1. First, the {holder} hand reaches to the {color} box at the {place} of the table and steadies it. "
        f"2. While it holds the box, the {lifter} hand grasps the knob on the {lifter} side of the lid. "
        f"3. Then the {lifter} hand lifts the lid up and holds it open above the box. "
        f"4. Next, the {lifter} hand lowers the lid back onto the box and releases the knob. "
        f"5. Finally, both hands let go and return to rest.</cot>"
    )
    return Instance("open_close_box", {"lifter": lifter, "color": color, "place": place}, caption, plan,
                    [body, lid, knob], keys, [("lid", lifter, 46, 106), ("knob", lifter, 46, 106)])


def _handover(rng: np.random.Generator) -> Instance:
    giver = str(rng.choice(SIDES))
    taker = "left" if giver == "right" else "right"
    color = str(rng.choice(list(COLORS)))
    radius = 0.025
    sign = -1.0 if giver == "left" else 1.0
    ball = SceneObject("ball", "ball", COLORS[color], (radius, 0, 0), _on_table(sign * 0.15, -0.40, radius))
    target = _on_table(-sign * 0.15, -0.40, radius)
    middle = _on_table(0.0, -0.34, 0.14)
    g_grasp, g_mid = wrist_for_grasp(giver, ball.position), wrist_for_grasp(giver, middle)
    t_mid, t_place = wrist_for_grasp(taker, middle), wrist_for_grasp(taker, target)
    up = np.array([0, 0.07, 0])
    keys = {
        giver: [(0, REST[giver], 0.1), (25, g_grasp + up, 0.0), (36, g_grasp, 0.0), (42, g_grasp, 0.85),
                (68, g_mid, 0.85), (76, g_mid, 0.85), (82, g_mid, 0.0), (115, REST[giver], 0.1),
                (150, REST[giver], 0.1)],
        taker: [(0, REST[taker], 0.1), (45, REST[taker], 0.1), (70, t_mid + np.array([0, 0.0, -0.02]), 0.0),
                (76, t_mid, 0.85), (100, t_place + up, 0.85), (110, t_place, 0.85), (116, t_place, 0.0),
                (145, REST[taker], 0.1), (150, REST[taker], 0.1)],
    }
    caption = "Left hand: Pass the ball to the other hand. Right hand: Pass the ball to the other hand."
    plan = (
        f"<cot>1. First, the {giver} hand reaches to the {color} ball on the {giver} side and grasps it. "
        f"2. Then the {giver} hand lifts the ball and brings it to the middle, above the table. "
        f"3. Meanwhile the {taker} hand moves in, takes the ball, and the {giver} hand releases it. "
        f"4. Next, the {taker} hand carries the ball to the {taker} side and places it down. "
        f"5. Finally, both hands return to rest.</cot>"
    )
    return Instance("handover", {"giver": giver, "color": color}, caption, plan, [ball], keys,
                    [("ball", giver, 42, 76), ("ball", taker, 76, 116)])


TASKS = {"pick_place": _pick_place, "stack_cubes": _stack_cubes, "open_close_box": _open_close_box,
         "handover": _handover}
_TASK_ATTRS = {
    "pick_place": ("Pick up a cube from the table and place it on the plate.", ["cube", "plate"], ["pick", "place"]),
    "stack_cubes": ("Stack the small cube on the big cube.", ["cube"], ["pick", "stack"]),
    "open_close_box": ("Open the lid of the box, then close it again.", ["box", "lid"], ["open", "close"]),
    "handover": ("Pass a ball from one hand to the other.", ["ball"], ["pick", "pass", "place"]),
}


def plan_catalogue(samples_per_task: int = 2000, seed: int = 0) -> dict[str, tuple[str, dict]]:
    """Every distinct synthetic plan -> (task, variant), from sampled instances of each task.

    The variants are few (hands x colours x places), so a few hundred samples per task name
    them all (2,000 per task do). Used to build the tiny planner's tokenizer and to score decoded plans
    (`empire.eval.plans`): a decoded plan is a valid plan of some variant, or it is not.
    """
    rng = np.random.default_rng(seed)
    catalogue: dict[str, tuple[str, dict]] = {}
    for task, make in TASKS.items():
        for _ in range(samples_per_task):
            instance = make(rng)
            catalogue.setdefault(instance.plan, (task, instance.variant))
    return catalogue


def text_corpus(samples_per_task: int = 100, seed: int = 0) -> list[str]:
    """Captions and plans of sampled instances (the tiny planner's tokenizer corpus)."""
    rng = np.random.default_rng(seed)
    return [text for make in TASKS.values() for _ in range(samples_per_task)
            for instance in [make(rng)] for text in (instance.caption, instance.plan)]


def _smooth(u: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile 10u^3 - 15u^4 + 6u^5: zero velocity and acceleration at both ends."""
    return u * u * u * (10 - 15 * u + 6 * u * u)


def _track(keys: list[tuple[int, np.ndarray, float]], n: int) -> tuple[np.ndarray, np.ndarray]:
    """Wrist positions (n, 3) and grips (n,) for frames 0..n-1 from keyframes."""
    pos, grip = np.zeros((n, 3)), np.zeros(n)
    for (t0, p0, g0), (t1, p1, g1) in zip(keys[:-1], keys[1:]):
        t = np.arange(t0, min(t1, n - 1) + 1)
        u = _smooth((t - t0) / max(t1 - t0, 1))[:, None]
        pos[t] = (1 - u) * p0 + u * p1
        grip[t] = ((1 - u) * g0 + u * g1)[:, 0]
    return pos, grip


# -- rendering ------------------------------------------------------------------------------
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


class Renderer:
    def __init__(self, width: int, height: int, rng: np.random.Generator):
        self.width, self.height = width, height
        self.intrinsics = scaled_intrinsics(width, height)
        self.table_color = tuple(int(c) for c in rng.integers(110, 170, size=3))
        self.background = tuple(int(c) for c in rng.integers(200, 245, size=3))

    def project(self, world_to_camera: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cam = points @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
        z = np.maximum(cam[:, 2], 1e-3)
        k = self.intrinsics
        uv = np.stack([k[0, 0] * cam[:, 0] / z + k[0, 2], k[1, 1] * cam[:, 1] / z + k[1, 2]], axis=1)
        return uv, cam[:, 2]

    def render(self, world_to_camera: np.ndarray, objects: list[SceneObject],
               hands: dict[str, dict[str, np.ndarray]], hands_visible: bool) -> np.ndarray:
        import cv2

        image = np.empty((self.height, self.width, 3), dtype=np.uint8)
        image[:] = self.background
        s = 16  # sub-pixel precision for anti-aliased drawing
        table = np.array([[-0.6, TABLE_Y, -0.15], [0.6, TABLE_Y, -0.15], [0.6, TABLE_Y, -1.0], [-0.6, TABLE_Y, -1.0]])
        uv, _ = self.project(world_to_camera, table)
        cv2.fillConvexPoly(image, np.round(uv * s).astype(np.int32), self.table_color, cv2.LINE_AA, 4)
        polygons = []  # (depth, points, color)
        for obj in objects:
            polygons += self._object_polygons(world_to_camera, obj)
        for _, points, color in sorted(polygons, key=lambda p: -p[0]):
            cv2.fillConvexPoly(image, np.round(points * s).astype(np.int32), color, cv2.LINE_AA, 4)
        if hands_visible:
            for side in SIDES:
                self._draw_hand(image, world_to_camera, hands[side], side)
        return image

    def _object_polygons(self, world_to_camera: np.ndarray, obj: SceneObject) -> list:
        polygons = []
        if obj.kind == "box":
            half = np.array(obj.size) / 2
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half + obj.position
            uv, depth = self.project(world_to_camera, corners)
            faces = [((0, 1, 3, 2), 0.55), ((4, 5, 7, 6), 0.75), ((0, 1, 5, 4), 0.4), ((2, 3, 7, 6), 1.0),
                     ((0, 2, 6, 4), 0.65), ((1, 3, 7, 5), 0.85)]
            camera_position = -world_to_camera[:3, :3].T @ world_to_camera[:3, 3]
            for face, shade in faces:
                centre = corners[list(face)].mean(0)
                normal = centre - obj.position
                if np.dot(normal, camera_position - centre) <= 0:
                    continue  # back face
                color = tuple(int(c * shade) for c in obj.color)
                polygons.append((float(depth[list(face)].mean()), uv[list(face)], color))
        elif obj.kind == "disc":
            angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
            ring = obj.position + np.stack([np.cos(angles), np.zeros_like(angles), np.sin(angles)], 1) * obj.size[0]
            uv, depth = self.project(world_to_camera, ring + np.array([0, obj.size[1] / 2, 0]))
            polygons.append((float(depth.mean()) + 0.01, uv, obj.color))
        else:  # ball: a shaded disc of the projected radius
            uv, depth = self.project(world_to_camera, obj.position[None])
            radius = obj.size[0] * self.intrinsics[0, 0] / depth[0]
            angles = np.linspace(0, 2 * np.pi, 20, endpoint=False)
            circle = uv[0] + radius * np.stack([np.cos(angles), np.sin(angles)], 1)
            polygons.append((float(depth[0]), circle, obj.color))
        return polygons

    def _draw_hand(self, image: np.ndarray, world_to_camera: np.ndarray, joints: dict[str, np.ndarray], side: str) -> None:
        import cv2

        skin = (225, 180, 150) if side == "left" else (205, 160, 130)
        names = list(joints)
        uv, depth = self.project(world_to_camera, np.stack([joints[n][:3, 3] for n in names]))
        if (depth < 0.05).any():
            return
        point = {n: uv[i] for i, n in enumerate(names)}
        width = max(1, int(round(0.014 * self.intrinsics[0, 0] / float(np.median(depth)))))
        s = 16
        palm = np.stack([point[f"{side}Hand"], point[f"{side}IndexFingerKnuckle"], point[f"{side}LittleFingerKnuckle"]])
        cv2.fillConvexPoly(image, np.round(palm * s).astype(np.int32), skin, cv2.LINE_AA, 4)
        chains = [["Hand", "ThumbKnuckle", "ThumbIntermediateBase", "ThumbIntermediateTip", "ThumbTip"]]
        chains += [[f"{f}FingerKnuckle", f"{f}FingerIntermediateBase", f"{f}FingerIntermediateTip", f"{f}FingerTip"]
                   for f in ("Index", "Middle", "Ring", "Little")]
        for chain in chains:
            pts = np.round(np.stack([point[side + n] for n in chain]) * s).astype(np.int32)
            cv2.polylines(image, [pts], False, skin, width, cv2.LINE_AA, 4)


def scaled_intrinsics(width: int, height: int) -> np.ndarray:
    """EgoDex's intrinsics for a video resized from 1920x1080 to width x height."""
    k = EGODEX_INTRINSICS.copy()
    k[0] *= width / EGODEX_SIZE[0]
    k[1] *= height / EGODEX_SIZE[1]
    return k.astype(np.float32)


# -- recordings -----------------------------------------------------------------------------
@dataclass
class _Segment:
    start: int
    instance: Instance | None  # None: rest (episode tail) or gap (hands out of view)
    length: int
    gap: bool = False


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
        shoulder = np.broadcast_to(_SHOULDER[side], (n, 3))
        wrist = wrists[side][:, :3, 3]
        elbow = (shoulder + wrist) / 2 + np.array([0.08 if side == "right" else -0.08, -0.12, 0.05])
        out[f"{side}Shoulder"] = pose(shoulder + np.array([-0.06 if side == "right" else 0.06, 0, 0]))
        out[f"{side}Arm"] = pose(shoulder)
        out[f"{side}Forearm"] = pose(elbow)
    return out


def generate_recording(path: Path, rng: np.random.Generator, task: str, split: str, cfg: SyntheticConfig,
                       data_cfg: DataConfig) -> list[dict]:
    """Write one recording (hdf5 + mp4); return its windows' ground-truth annotations."""
    import cv2
    import h5py

    segments: list[_Segment] = []
    frame = 0
    num_episodes = int(rng.integers(cfg.episodes_per_recording[0], cfg.episodes_per_recording[1] + 1))
    for episode in range(num_episodes):
        if episode:
            segments.append(_Segment(frame, None, cfg.gap_frames, gap=True))
            frame += cfg.gap_frames
        for _ in range(int(rng.integers(cfg.windows_per_episode[0], cfg.windows_per_episode[1] + 1))):
            segments.append(_Segment(frame, TASKS[task](rng), data_cfg.window_frames))
            frame += data_cfg.window_frames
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
        for s in SIDES:
            p, g = _track(inst.keys[s], seg.length)
            wrist_pos[s][frames], grip[s][frames] = p, g
        state = {o.name: o.position.copy() for o in inst.objects}
        for local_t, t in enumerate(frames):
            for name, hand, t0, t1 in inst.attach:
                if t0 <= local_t < t1:
                    # Held objects follow the grasp point; the lid keeps its offset to the knob.
                    anchor = grasp_point(hand, wrist_pos[hand][t])
                    knob0 = next((o.position for o in inst.objects if o.name == "knob"), None)
                    if name == "lid" and knob0 is not None:
                        lid0 = next(o.position for o in inst.objects if o.name == "lid")
                        state[name] = anchor + (lid0 - knob0)
                    else:
                        state[name] = anchor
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
            stack = np.stack([lt[joint] if s == "right" else _mirror(lt[joint]) for lt in local])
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

    description, objects, verbs = _TASK_ATTRS[task]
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
    annotations = []
    counts: dict[str, int] = {}
    for i in range(recordings):
        split = cfg.splits[i % len(cfg.splits)]
        task = tasks[(i // len(cfg.splits)) % len(tasks)]
        index = counts.get(f"{split}/{task}", 0)
        counts[f"{split}/{task}"] = index + 1
        rng = np.random.default_rng([seed, i])
        path = out / split / task / f"{index}.hdf5"
        logger.info("writing %s", path)
        annotations += generate_recording(path, rng, task, split, cfg, data_cfg)
    with open(out / ANNOTATIONS_FILE, "w") as f:
        f.writelines(json.dumps(row) + "\n" for row in annotations)
    summary = {"recordings": recordings, "seed": seed, "windows": len(annotations),
               "width": cfg.width, "height": cfg.height, "tasks": tasks, "splits": list(cfg.splits)}
    with open(out / "synthetic.json", "w") as f:
        json.dump(summary, f, indent=2)
    return summary


def load_annotations(root: Path | str) -> dict[str, dict]:
    """The ground-truth sidecar, keyed by window_id."""
    with open(Path(root) / ANNOTATIONS_FILE) as f:
        return {row["window_id"]: row for row in map(json.loads, f)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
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
