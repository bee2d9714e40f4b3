"""The task library of the synthetic data: objects, the four task scripts with their variants,
captions and `<cot>` plans, the plan catalogue, and keyframed wrist tracks."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from empire.data.egodex import SIDES
from empire.data.synthetic.scene import TABLE_Y
from empire.data.synthetic.skeleton import REST, wrist_for_grasp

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
TASK_ATTRS = {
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


def wrist_track(keys: list[tuple[int, np.ndarray, float]], n: int) -> tuple[np.ndarray, np.ndarray]:
    """Wrist positions (n, 3) and grips (n,) for frames 0..n-1 from keyframes."""
    pos, grip = np.zeros((n, 3)), np.zeros(n)
    for (t0, p0, g0), (t1, p1, g1) in zip(keys[:-1], keys[1:]):
        t = np.arange(t0, min(t1, n - 1) + 1)
        u = _smooth((t - t0) / max(t1 - t0, 1))[:, None]
        pos[t] = (1 - u) * p0 + u * p1
        grip[t] = ((1 - u) * g0 + u * g1)[:, 0]
    return pos, grip
