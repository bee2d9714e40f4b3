"""ARKit's hand template as seen in EgoDex, in the right wrist frame (metres).

Right wrist frame: -x from the wrist to the knuckles, +z toward the thumb, +y the back of the
hand; the left hand is the point reflection (positions negated, rotations equal). Numbers are
means over every frame and both hands (left mirrored) of the six sample recordings in
`../shared/egodex-sample` (bone lengths vary +-5 % between sessions: ARKit scales its template).
Both synthetic assets (EgoDex recordings and the MANO stand-in) are built from this one table,
and tests/test_hands.py re-measures it from the sample.
"""

from __future__ import annotations

import numpy as np

FINGERS = ("Index", "Middle", "Ring", "Little")

# Knuckle (MCP; for the thumb its base joint) positions in the wrist frame.
KNUCKLES = {
    "Thumb": (-0.0214, -0.0090, 0.0222),
    "Index": (-0.0884, 0.0015, 0.0285),
    "Middle": (-0.0881, 0.0016, 0.0079),
    "Ring": (-0.0875, 0.0001, -0.0123),
    "Little": (-0.0786, -0.0015, -0.0307),
}
# Bone lengths: knuckle -> intermediate base -> intermediate tip -> tip.
BONES = {
    "Thumb": (0.0501, 0.0306, 0.0278),
    "Index": (0.0429, 0.0231, 0.0204),
    "Middle": (0.0471, 0.0272, 0.0205),
    "Ring": (0.0406, 0.0251, 0.0196),
    "Little": (0.0325, 0.0175, 0.0173),
}
# Straight-finger directions: mostly -x, fanned out toward the thumb or the little finger.
SPREAD = {"Index": 0.06, "Middle": 0.0, "Ring": -0.05, "Little": -0.10}
THUMB_DIRECTION = (-0.7442, -0.5214, 0.3257)  # knuckle -> intermediate base, relaxed hand
PALM = (0.0, -1.0, 0.0)  # fingers curl toward -y


def finger_direction(finger: str) -> np.ndarray:
    if finger == "Thumb":
        d = np.array(THUMB_DIRECTION)
    else:
        d = np.array([-1.0, 0.0, SPREAD[finger]])
    return d / np.linalg.norm(d)


def flexion_axis(finger: str) -> np.ndarray:
    """Rotation axis that curls a straight finger toward the palm (right-hand rule)."""
    toward = np.array([0.0, -0.3, -1.0]) if finger == "Thumb" else np.array(PALM)
    axis = np.cross(finger_direction(finger), toward)
    return axis / np.linalg.norm(axis)


def straight_hand() -> dict[str, np.ndarray]:
    """Joint positions of the open, straight right hand: 'Hand' and '<Finger><Part>' names."""
    out = {"Hand": np.zeros(3)}
    for finger in ("Thumb", *FINGERS):
        prefix = finger if finger == "Thumb" else f"{finger}Finger"
        position = np.array(KNUCKLES[finger])
        d = finger_direction(finger)
        for part, length in zip(("Knuckle", "IntermediateBase", "IntermediateTip", "Tip"), (0.0, *BONES[finger])):
            position = position + length * d
            out[prefix + part] = position.copy()
    return out
