"""A MANO-format stand-in for the licence-gated MANO model files.

    python -m empire.hands.synthetic_mano --out DIR [--seed 0]

Writes `DIR/MANO_RIGHT.pkl` and `DIR/MANO_LEFT.pkl` with the official keys, shapes and dtypes
(`J_regressor` a scipy sparse matrix, `kintree_table` rooted at 4294967295, `f` uint32), as
plain numpy (so smplx loads them without chumpy). It is not MANO: the geometry is a tube hand
around ARKit's hand template (`empire.hands.template`), so fitting EgoDex skeletons to it
behaves like fitting to MANO with a hand of ARKit's proportions.

- Joints (MANO order: wrist; index, middle, pinky, ring, thumb from the base out) are exact
  centroids of vertex rings, so `J_regressor @ v_template` is the template skeleton.
- Fingertip vertices 744, 320, 443, 554, 671 sit at the template's tips.
- Pose blend shapes (small, seeded) touch the vertices of each joint's bone, tips included.
- `hands_components` is orthonormal; its first 15 rows span per-finger base and distal flexion,
  thumb flexion and abduction, and finger spread; `hands_mean` is a relaxed curl.
- The left file mirrors the right (x -> -x; faces re-wound; pose and PCA axes mirrored) and, like
  the official left file, keeps `shapedirs[:, 0, :]` unmirrored (smplx issue #48), which
  `empire.hands.mano.load_mano` corrects.
"""

from __future__ import annotations

import argparse
import pickle
from pathlib import Path

import numpy as np

from empire.hands import template
from empire.hands.mano import FINGERTIP_VERTICES, MANO_SHAPES, SIDE_FILES

NUM_VERTICES = 778
RING = 16
# ARKit right wrist frame -> this asset's canonical frame: a half turn about y, then an offset,
# so the wrist is not at the origin and the fingers point along +x (as fitting must discover).
CANONICAL_ROTATION = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
CANONICAL_OFFSET = np.array([0.0957, 0.0064, 0.0062])
# MANO joint index of each finger's three joints (base, middle, distal).
MANO_FINGER_JOINTS = {"Index": (1, 2, 3), "Middle": (4, 5, 6), "Little": (7, 8, 9), "Ring": (10, 11, 12),
                      "Thumb": (13, 14, 15)}
TIP_VERTEX = dict(zip(("Thumb", "Index", "Middle", "Ring", "Little"), FINGERTIP_VERTICES))
PARENTS = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14])


def _canonical(p: np.ndarray) -> np.ndarray:
    return p @ CANONICAL_ROTATION.T + CANONICAL_OFFSET


def _ring(centre: np.ndarray, direction: np.ndarray, radius: float) -> np.ndarray:
    """RING points on a circle around `centre`, perpendicular to `direction`; centroid = centre."""
    d = direction / np.linalg.norm(direction)
    helper = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    angles = np.arange(RING) * 2 * np.pi / RING
    return centre + radius * (np.cos(angles)[:, None] * u + np.sin(angles)[:, None] * v)


def canonical_joints() -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(16, 3) rest joints in MANO order and the 5 tips, in the canonical frame."""
    hand = {k: _canonical(v) for k, v in template.straight_hand().items()}
    joints = np.zeros((16, 3))
    joints[0] = hand["Hand"]
    tips = {}
    for finger, (a, b, c) in MANO_FINGER_JOINTS.items():
        prefix = finger if finger == "Thumb" else f"{finger}Finger"
        joints[a], joints[b], joints[c] = (hand[prefix + p] for p in ("Knuckle", "IntermediateBase", "IntermediateTip"))
        tips[finger] = hand[prefix + "Tip"]
    return joints, tips


def _build_right(rng: np.random.Generator) -> dict:
    joints, tips = canonical_joints()
    vertices: list[np.ndarray] = []
    weights: list[np.ndarray] = []
    regressor: dict[int, list[int]] = {}
    chains: list[list[int]] = []  # ring start indices along each tube, for faces

    def add_ring(points: np.ndarray, w: dict[int, float], joint: int | None = None) -> int:
        start = len(vertices)
        for p in points:
            vertices.append(p)
            row = np.zeros(16)
            for k, value in w.items():
                row[k] = value
            weights.append(row)
        if joint is not None:
            regressor[joint] = list(range(start, start + RING))
        return start

    wrist_dir = joints[4] - joints[0]
    wrist_ring = add_ring(_ring(joints[0], wrist_dir, 0.025), {0: 1.0}, joint=0)
    tip_indices = {}
    for finger, (a, b, c) in MANO_FINGER_JOINTS.items():
        chain = [wrist_ring]
        radius = 0.011 if finger == "Thumb" else 0.009
        for t in (0.35, 0.7):  # palm (or thumb web) between the wrist and the base joint
            centre = joints[0] + t * (joints[a] - joints[0])
            chain.append(add_ring(_ring(centre, joints[a] - joints[0], 0.018), {0: 1.0 - 0.4 * t, a: 0.4 * t}))
        points = [joints[a], joints[b], joints[c], tips[finger]]
        for (joint, parent), p0, p1 in zip(((a, 0), (b, a), (c, b)), points[:-1], points[1:]):
            chain.append(add_ring(_ring(p0, p1 - p0, radius), {joint: 0.5, parent: 0.5}, joint=joint))
            chain.append(add_ring(_ring(p0 + 0.5 * (p1 - p0), p1 - p0, radius), {joint: 1.0}))
            radius *= 0.9
        chain.append(add_ring(_ring(tips[finger] - 0.004 * (tips[finger] - joints[c]) / np.linalg.norm(
            tips[finger] - joints[c]), tips[finger] - joints[c], radius * 0.6), {c: 1.0}))
        chains.append(chain)
        tip_indices[finger] = len(vertices)
        vertices.append(tips[finger])
        row = np.zeros(16)
        row[c] = 1.0
        weights.append(row)
    # Back-of-hand filler points up to 778 vertices (rigid with the wrist).
    while len(vertices) < NUM_VERTICES:
        u, w = rng.uniform(0.1, 0.9), rng.uniform(0, 1)
        a, b = rng.choice([1, 4, 7, 10], size=2, replace=False)
        p = joints[0] + u * ((1 - w) * (joints[a] - joints[0]) + w * (joints[b] - joints[0])) + np.array([0, 0.008, 0])
        vertices.append(p)
        row = np.zeros(16)
        row[0] = 1.0
        weights.append(row)
    v = np.array(vertices)
    wts = np.array(weights)

    # Move each tip vertex to its official index (a swap keeps every array consistent).
    order = np.arange(NUM_VERTICES)
    for finger, target in TIP_VERTEX.items():
        current = int(np.flatnonzero(order == tip_indices[finger])[0])
        order[[current, target]] = order[[target, current]]
    v, wts = v[order], wts[order]
    position_of = np.argsort(order)  # old index -> new index

    j_regressor = np.zeros((16, NUM_VERTICES))
    for joint, ring in regressor.items():
        j_regressor[joint, position_of[ring]] = 1.0 / RING

    faces = []
    for chain in chains:
        for r0, r1 in zip(chain[:-1], chain[1:]):
            for i in range(RING):
                a, b = r0 + i, r0 + (i + 1) % RING
                c, d = r1 + i, r1 + (i + 1) % RING
                faces += [(a, c, b), (b, c, d)]
    faces = position_of[np.array(faces)]
    faces = np.resize(faces, (1538, 3))  # the official count; extra strips are dropped

    # Pose blend shapes: each vertex responds (mm scale) to the rotations of the joints it follows.
    posedirs = np.zeros((NUM_VERTICES, 3, 135))
    noise = rng.normal(0.0, 1.5e-3, size=(NUM_VERTICES, 3, 135))
    for k in range(1, 16):
        influence = wts[:, k] + wts[:, PARENTS[k]] * (wts[:, k] > 0)
        posedirs[:, :, (k - 1) * 9:k * 9] = noise[:, :, (k - 1) * 9:k * 9] * influence[:, None, None]
    shapedirs = rng.normal(0.0, 2e-3, size=(NUM_VERTICES, 3, 10))

    components, mean = _pose_space(rng)
    assert np.allclose(j_regressor @ v, joints)
    assert np.allclose(v[list(FINGERTIP_VERTICES)], [tips[f] for f in TIP_VERTEX])
    kintree = np.stack([np.where(PARENTS < 0, 4294967295, PARENTS), np.arange(16)]).astype(np.int64)
    return {"v_template": v, "shapedirs": shapedirs, "posedirs": posedirs, "J_regressor": j_regressor,
            "weights": wts, "kintree_table": kintree, "f": faces.astype(np.uint32),
            "hands_components": components, "hands_mean": mean}


def _pose_space(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal (45, 45) components, the first 15 designed, and a relaxed mean pose."""
    flex = {f: CANONICAL_ROTATION @ template.flexion_axis(f) for f in MANO_FINGER_JOINTS}
    back = CANONICAL_ROTATION @ -np.array(template.PALM)

    def vec(entries: dict[int, np.ndarray]) -> np.ndarray:
        out = np.zeros(45)
        for joint, axis in entries.items():
            out[(joint - 1) * 3:joint * 3] = axis
        return out / np.linalg.norm(out)

    designed = []
    for finger in ("Index", "Middle", "Ring", "Little"):
        a, b, c = MANO_FINGER_JOINTS[finger]
        designed.append(vec({a: flex[finger]}))
        designed.append(vec({b: flex[finger], c: 0.8 * flex[finger]}))
    a, b, c = MANO_FINGER_JOINTS["Thumb"]
    thumb_dir = CANONICAL_ROTATION @ template.finger_direction("Thumb")
    abduction = np.cross(thumb_dir, flex["Thumb"])
    designed += [vec({a: flex["Thumb"]}), vec({a: abduction / np.linalg.norm(abduction)}),
                 vec({b: flex["Thumb"], c: flex["Thumb"]})]
    for finger in ("Index", "Middle", "Ring", "Little"):
        designed.append(vec({MANO_FINGER_JOINTS[finger][0]: back}))
    designed = np.array(designed)  # (15, 45), mutually orthogonal: 8 finger flexions, 3 thumb, 4 spreads
    basis, _ = np.linalg.qr(np.concatenate([designed.T, rng.normal(size=(45, 45))], axis=1))
    components = basis.T.copy()
    # QR keeps the designed rows first, up to sign; make the signs match.
    signs = np.sign(np.einsum("ij,ij->i", components[:len(designed)], designed))
    components[:len(designed)] *= signs[:, None]
    mean = np.zeros(45)
    for finger in ("Index", "Middle", "Ring", "Little"):
        for joint in MANO_FINGER_JOINTS[finger]:
            mean[(joint - 1) * 3:joint * 3] = 0.15 * flex[finger]
    for joint in MANO_FINGER_JOINTS["Thumb"]:
        mean[(joint - 1) * 3:joint * 3] = 0.1 * flex["Thumb"]
    return components, mean


def mirror_to_left(right: dict) -> dict:
    """The left model as the x-mirror of the right, with the official file's shapedirs quirk."""
    m = np.array([-1.0, 1.0, 1.0])
    sign = (m[:, None] * m[None, :]).reshape(9)  # how (R - I) entries change under the mirror
    posedirs = right["posedirs"].reshape(NUM_VERTICES, 3, 15, 9) * m[None, :, None, None] * sign
    axis_sign = np.tile(np.array([1.0, -1.0, -1.0]), 15)  # axis-angle of a mirrored rotation
    shapedirs = right["shapedirs"] * m[None, :, None]
    shapedirs[:, 0, :] = right["shapedirs"][:, 0, :]  # as in the official MANO_LEFT.pkl
    return {**right, "v_template": right["v_template"] * m, "shapedirs": shapedirs,
            "posedirs": posedirs.reshape(NUM_VERTICES, 3, 135), "f": right["f"][:, [0, 2, 1]],
            "hands_components": right["hands_components"] * axis_sign, "hands_mean": right["hands_mean"] * axis_sign}


def write_synthetic_mano(out: Path | str, seed: int = 0) -> dict[str, Path]:
    import scipy.sparse

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    right = _build_right(np.random.default_rng(seed))
    paths = {}
    for side, data in (("right", right), ("left", mirror_to_left(right))):
        for key, shape in MANO_SHAPES.items():
            assert data[key].shape == shape, (key, data[key].shape)
        record = {**data, "J_regressor": scipy.sparse.csc_matrix(data["J_regressor"])}
        paths[side] = out / SIDE_FILES[side]
        with open(paths[side], "wb") as f:
            pickle.dump(record, f, protocol=2)
    return paths


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for side, path in write_synthetic_mano(args.out, args.seed).items():
        print(f"{side}: {path}")


if __name__ == "__main__":
    main()
