"""The view augmentation: a training window seen from a virtual camera (docs/STAGE2.md, docs/PLANNER.md).

The public code renders each training observation from a new camera (`augmentation: true` in both
of its training configs; `empire/datasets/augment_utils.py`). We do the same. One `VirtualCamera`
(rotation R, flip F, intrinsics K', size) is drawn per window by `sample_camera`. Everything that
depends on the camera moves with it:

    image        p' ~ K' F R K^-1 p            (one homography: `homography`)
    intrinsics   K', and the FoV token computed from it
    states       t' = R t,  R_wrist' = R R_wrist  (`rotate_states`), then on a flip x -> -x with
                 the hands swapped (`empire.hands.representation.mirror_states`)
    words        "left" <-> "right" in the caption and the plans on a flip (`swap_sides`)

The finger angles are relative to their parents and do not depend on the camera. A flip mirrors
them too (`mirror_states`), so the joints stay exact. The public code leaves them as they are in
its 45-D angle mode. Validity masks and frame counts never change. On a flip the two hands trade
places, their masks included.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import cv2
import numpy as np

from empire.geometry import axis_angle_to_matrix_np, matrix_to_axis_angle_np
from empire.hands.representation import mirror_states
from empire.images import as_rgb

FLIP = np.diag([-1.0, 1.0, 1.0])  # x -> -x in the camera frame: the image mirrored about its centre

# ---------------------------------------------------------------------------- words
_SIDES = re.compile(r"\b(left|right|Left|Right|LEFT|RIGHT)\b")
_SWAP = {"left": "right", "right": "left", "Left": "Right", "Right": "Left", "LEFT": "RIGHT", "RIGHT": "LEFT"}
# The public code's list (`contains_color_word`).
COLOUR_WORDS = ("red", "green", "blue", "yellow", "orange", "purple", "pink", "black", "white", "gray", "grey",
                "brown", "cyan", "magenta", "gold", "silver", "beige", "maroon", "violet", "indigo", "turquoise",
                "navy", "olive", "teal", "lime", "ivory", "bluish", "reddish")
_COLOUR = re.compile(r"\b(" + "|".join(COLOUR_WORDS) + r")\b", re.IGNORECASE)


def swap_sides(text: str) -> str:
    """"left" <-> "right" as whole words, case kept ("upright", "leftover" untouched)."""
    return _SIDES.sub(lambda m: _SWAP[m.group(1)], text)


def names_colour(text: str) -> bool:
    """Whether the text names a colour: then a hue shift would make it wrong."""
    return _COLOUR.search(text or "") is not None


# ---------------------------------------------------------------------------- the camera
@dataclass(frozen=True)
class VirtualCamera:
    """The view a window is seen from. A camera-frame point X of the stored view is `view @ X`
    here; `rotation` is proper (det +1) and the flip comes after it."""

    rotation: np.ndarray  # (3, 3) R
    flip: bool
    intrinsics: np.ndarray  # (3, 3) K' in pixels of the new image
    size: tuple[int, int]  # (width, height) of the new image

    @property
    def view(self) -> np.ndarray:
        return (FLIP if self.flip else np.eye(3)) @ self.rotation

    @staticmethod
    def identity(intrinsics: np.ndarray, size: tuple[int, int]) -> "VirtualCamera":
        return VirtualCamera(np.eye(3), False, np.asarray(intrinsics, np.float64), tuple(size))


def homography(intrinsics: np.ndarray, camera: VirtualCamera) -> np.ndarray:
    """The pixel map of the stored image onto the new one, H = K' F R K^-1. This is the only
    place that states the image equation."""
    return camera.intrinsics @ camera.view @ np.linalg.inv(np.asarray(intrinsics, np.float64))


def project(points: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame points -> (..., 2) pixels (pixel edges at integers: cx = W/2 is the centre)."""
    p = np.asarray(points, np.float64) @ np.asarray(intrinsics, np.float64).T
    return p[..., :2] / p[..., 2:3]


def map_pixels(pixels: np.ndarray, h: np.ndarray) -> np.ndarray:
    """(..., 2) pixels through a homography."""
    p = np.concatenate([pixels, np.ones((*pixels.shape[:-1], 1))], axis=-1) @ h.T
    return p[..., :2] / p[..., 2:3]


def _normalised(intrinsics: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """K with the image spanning [0, 1] on both axes (the public sampler's coordinates)."""
    return np.diag([1.0 / size[0], 1.0 / size[1], 1.0]) @ np.asarray(intrinsics, np.float64)


def _turn_onto_z(direction: np.ndarray) -> np.ndarray:
    """The shortest rotation taking `direction` onto the optical axis +z."""
    d = direction / np.linalg.norm(direction)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(d, z)
    s, c = np.linalg.norm(axis), float(d @ z)
    if s < 1e-12:
        return np.eye(3)
    return axis_angle_to_matrix_np(axis / s * math.atan2(s, c))


def _inplane(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _footprint(k_src: np.ndarray, rotation: np.ndarray, half: tuple[float, float]) -> np.ndarray | None:
    """The new view's corners in the stored image's [0, 1] coordinates (None if one looks backwards).
    The new view spans +-half on its z = 1 plane."""
    x, y = half
    corners = np.array([[-x, -y, 1.0], [x, -y, 1.0], [x, y, 1.0], [-x, y, 1.0]])
    rays = corners @ rotation  # R^T c: back into the stored camera's frame
    if (rays[:, 2] <= 1e-9).any():
        return None
    return project(rays, k_src)


def _trajectory_box(uv: np.ndarray | None, margin: float) -> np.ndarray | None:
    """The trajectory's bounding box in [0, 1] coordinates, grown by `margin` of its size on each
    side and cut to the image, as the public code's `shrink_or_expand_bbox_uv` does."""
    if uv is None or len(uv) == 0:
        return None
    lo, hi = np.clip(uv.min(0), 0, 1), np.clip(uv.max(0), 0, 1)
    grow = (hi - lo) * margin
    return np.concatenate([np.clip(lo - grow, 0, 1), np.clip(hi + grow, 0, 1)])


def in_view_share(footprint: np.ndarray, box: np.ndarray) -> float:
    """The share of the trajectory box that the view's footprint covers (1 for a box the view
    contains). A box with no area counts as covered when its corners are inside the view."""
    quad = footprint.astype(np.float32)
    area = float((box[2] - box[0]) * (box[3] - box[1]))
    if area < 1e-10:
        inside = [cv2.pointPolygonTest(quad, (float(u), float(v)), False) >= 0
                  for u, v in ((box[0], box[1]), (box[2], box[3]))]
        return float(all(inside))
    rect = np.array([[box[0], box[1]], [box[2], box[1]], [box[2], box[3]], [box[0], box[3]]], np.float32)
    inter, _ = cv2.intersectConvexConvex(quad, rect)
    return float(inter) / area


def sample_camera(intrinsics: np.ndarray, size: tuple[int, int], trajectory_uv: np.ndarray | None, cfg,
                  rng: np.random.Generator, attempts: int = 8) -> VirtualCamera:
    """A virtual camera as the public code's `sample_perspective_rot_flip_with_traj_constraint`
    draws it. The new view lies inside the stored image, so no black border appears. It keeps
    `cfg.in_view` of the trajectory box. `trajectory_uv` is (N, 2) in [0, 1] image coordinates.

    Two things differ from the public code. It checks the in-view share on the view's true
    footprint, where the public code uses an axis-aligned estimate. It shrinks the view while
    keeping its aspect ratio, where the public code may shrink one axis only. A draw that breaks
    the constraint is drawn again; after `attempts` failures the stored view is kept (flip and
    colour still apply)."""
    k_src = _normalised(intrinsics, size)
    width, height = size
    box = _trajectory_box(trajectory_uv, cfg.margin) if cfg.in_view > 0 else None

    def fits(rotation: np.ndarray, half: tuple[float, float]) -> bool:
        """Inside the stored image: the new one has no border."""
        corners = _footprint(k_src, rotation, half)
        return corners is not None and corners.min() >= -1e-6 and corners.max() <= 1 + 1e-6

    def valid(rotation: np.ndarray, half: tuple[float, float]) -> bool:
        return fits(rotation, half) and (box is None or in_view_share(_footprint(k_src, rotation, half), box)
                                         >= cfg.in_view)

    for _ in range(attempts):
        aspect = width / height if cfg.aspect == (0.0, 0.0) else \
            math.exp(rng.uniform(math.log(cfg.aspect[0]), math.log(cfg.aspect[1])))
        # Half extents of the stored view on its z = 1 plane. tan(fov / 2) = half extent.
        src_x, src_y = 0.5 / k_src[0, 0], 0.5 / k_src[1, 1]
        if cfg.fov:
            tan_x = _sample_half_width(src_x, src_y, aspect, box, k_src, cfg, rng)
            centre = _sample_centre(src_x, src_y, tan_x, tan_x / aspect, box, k_src, cfg, rng)
            turn = _turn_onto_z(np.linalg.inv(k_src) @ np.array([*centre, 1.0]))
        else:
            tan_x, turn = min(src_x, aspect * src_y), np.eye(3)
        half = (tan_x, tan_x / aspect)
        scale = _largest(lambda s: fits(turn, (half[0] * s, half[1] * s)), 1.0)  # shrink to fit, aspect kept
        if scale <= 1e-3:
            continue
        half = (half[0] * scale, half[1] * scale)
        angle = 0.0
        limit = math.radians(cfg.rotation_degrees)
        if limit > 0:
            up = _largest(lambda a: valid(_inplane(a) @ turn, half), limit)
            down = _largest(lambda a: valid(_inplane(-a) @ turn, half), limit)
            angle = float(rng.uniform(-down, up))
        rotation = _inplane(angle) @ turn
        if not valid(rotation, half):
            continue
        new_h = height
        new_w = max(1, int(round(new_h * aspect)))
        k_new = np.array([[new_w / (2 * half[0]), 0.0, new_w / 2], [0.0, new_h / (2 * half[1]), new_h / 2],
                          [0.0, 0.0, 1.0]])
        flip = bool(rng.random() < cfg.flip)
        return VirtualCamera(rotation, flip, k_new, (new_w, new_h))
    return VirtualCamera(np.eye(3), bool(rng.random() < cfg.flip), np.asarray(intrinsics, np.float64), tuple(size))


def _largest(ok, upper: float, steps: int = 30) -> float:
    """The largest x in [0, upper] with ok(x), by bisection (ok is taken to hold up to a limit)."""
    if ok(upper):
        return upper
    if not ok(0.0):
        return 0.0
    lo, hi = 0.0, upper
    for _ in range(steps):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def _sample_half_width(src_x, src_y, aspect, box, k_src, cfg, rng) -> float:
    """tan(fov_x / 2) of the new view: the public code's absolute and relative FoV ranges (the
    vertical one through the aspect ratio), and at least what the trajectory box needs."""

    def fov(t):
        return 2 * math.atan(t)

    def tan_half(f):
        return math.tan(f / 2)

    src_fx, src_fy = fov(src_x), fov(src_y)
    lo = min(cfg.fov_relative[0] * src_fx, fov(aspect * tan_half(cfg.fov_relative[0] * src_fy)))
    hi = min(cfg.fov_relative[1] * src_fx, fov(aspect * tan_half(min(cfg.fov_relative[1] * src_fy, 3.1))))
    lo, hi = max(math.radians(cfg.fov_degrees[0]), lo), min(math.radians(cfg.fov_degrees[1]), hi)
    if box is not None:
        need_x = 2 * math.atan(0.5 * (box[2] - box[0]) / k_src[0, 0])
        need_y = 2 * math.atan(0.5 * (box[3] - box[1]) / k_src[1, 1])
        lo = max(lo, need_x, fov(aspect * tan_half(need_y)))
    return tan_half(rng.uniform(min(lo, hi), hi))


def _sample_centre(src_x, src_y, tan_x, tan_y, box, k_src, cfg, rng) -> tuple[float, float]:
    """The new image centre in [0, 1] coordinates. It lies within `centre` x half the FoV left
    over, and it keeps the trajectory box inside the new view where it can."""
    out = []
    for axis, (src, new) in enumerate(((src_x, tan_x), (src_y, tan_y))):
        spare = cfg.centre * 0.5 * (2 * math.atan(src) - 2 * math.atan(new))
        focal, principal = k_src[axis, axis], k_src[axis, 2]
        lo, hi = principal - focal * math.tan(spare), principal + focal * math.tan(spare)
        if lo > hi:
            lo, hi = hi, lo
        if box is not None:  # the public code's `resolve_valid_range`
            span = focal * 2 * new  # the new view's size in [0, 1] coordinates
            need_lo, need_hi = box[axis + 2] - span / 2, box[axis] + span / 2
            lo, hi = (lo, lo) if need_hi < lo else (hi, hi) if need_lo > hi else (max(need_lo, lo), min(need_hi, hi))
        out.append(float(rng.uniform(lo, hi)))
    return out[0], out[1]


# ---------------------------------------------------------------------------- what the camera moves
def rotate_states(states: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """States (..., 2, 51) seen from a camera turned by R: the wrist t -> R t, the global rotation
    R_wrist -> R R_wrist. The MANO joints are R_wrist (J - J_root) + t, so they turn as points do."""
    out = np.array(states, np.float64, copy=True)
    out[..., 0:3] = out[..., 0:3] @ rotation.T
    out[..., 3:6] = matrix_to_axis_angle_np(rotation @ axis_angle_to_matrix_np(out[..., 3:6]))
    return out


def view_states(states: np.ndarray, valid: np.ndarray, camera: VirtualCamera) -> tuple[np.ndarray, np.ndarray]:
    """States and validity in the virtual camera: turned, then mirrored with the hands swapped on a flip."""
    out = rotate_states(states, camera.rotation)
    if camera.flip:
        return mirror_states(out, valid)
    return out, np.array(valid, copy=True)


def view_points(points: np.ndarray, camera: VirtualCamera) -> np.ndarray:
    """Per-hand points (..., 2, J, 3) in the virtual camera (hands swapped on a flip)."""
    out = np.asarray(points, np.float64) @ camera.view.T
    return out[..., ::-1, :, :].copy() if camera.flip else out


def warp_image(image: np.ndarray, intrinsics: np.ndarray, camera: VirtualCamera) -> np.ndarray:
    """The stored image seen by the virtual camera. When the new view has fewer pixels per radian,
    the image is first shrunk with area averaging, as the public code resizes before its remap.
    Without that, the warp would alias."""
    k = np.asarray(intrinsics, np.float64)
    shrink = min(1.0, camera.intrinsics[0, 0] / k[0, 0], camera.intrinsics[1, 1] / k[1, 1])
    if shrink < 0.9:
        h, w = image.shape[:2]
        size = (max(1, int(round(w * shrink))), max(1, int(round(h * shrink))))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        k = np.diag([size[0] / w, size[1] / h, 1.0]) @ k  # pixel edges scale exactly
    # OpenCV puts pixel centres on integers; the intrinsics put pixel edges there.
    half = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    h_cv = np.linalg.inv(half) @ homography(k, camera) @ half
    return cv2.warpPerspective(image, h_cv, camera.size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def jitter_colour(image: np.ndarray, cfg, keep_hue: bool, rng: np.random.Generator) -> np.ndarray:
    """The public code's `apply_color_augmentation`: brightness, contrast, saturation, and a hue
    shift that stays within `cfg.hue_named` of a turn when the text names a colour."""
    if rng.random() >= cfg.colour:
        return image
    img = image.astype(np.float32) / 255.0
    img = np.clip(img + rng.uniform(-0.3, 0.3), 0.0, 1.0)
    img = np.clip((img - 0.5) * rng.uniform(0.7, 1.3) + 0.5, 0.0, 1.0)
    hsv = cv2.cvtColor((img * 255).astype(np.uint8), cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(0.6, 1.4), 0, 255)
    turn = cfg.hue_named if keep_hue else cfg.hue
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-turn, turn) * 180) % 180  # OpenCV hue: 0-180
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)


# ---------------------------------------------------------------------------- a window
def row_intrinsics(row: dict, size: tuple[int, int]) -> np.ndarray:
    """The stored image's intrinsics. Rows without the column get them from the FoV token,
    with the principal point at the centre."""
    if row.get("intrinsics") is not None:
        return np.asarray(row["intrinsics"], np.float64).reshape(3, 3)
    fov_h, fov_v = (float(v) for v in np.asarray(row["fov"]).reshape(2))
    return np.array([[size[0] / (2 * math.tan(fov_h / 2)), 0.0, size[0] / 2],
                     [0.0, size[1] / (2 * math.tan(fov_v / 2)), size[1] / 2], [0.0, 0.0, 1.0]])


def trajectory_uv(states: np.ndarray, valid: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The tracked wrists of both hands over the window, in [0, 1] image coordinates. These are
    what must stay in view. The public code takes the main hand's palm centre up to the end of
    the episode."""
    wrists = np.asarray(states, np.float64)[..., 0:3][np.asarray(valid, bool)]
    wrists = wrists[wrists[:, 2] > 0.05]  # in front of the camera
    if not len(wrists):
        return np.zeros((0, 2))
    return np.clip(project(wrists, intrinsics) / np.asarray(size, np.float64), 0.0, 1.0)


def augment_row(row: dict, cfg, rng: np.random.Generator) -> dict:
    """The window seen from a virtual camera drawn from `cfg` (a ViewAugmentation).

    The new row has the image as an RGB array, its intrinsics, size and FoV, the states (and
    joints, where the row has them), and, on a flip, the side words of the caption and plans.
    The depth features and plan token ids are set to None, because they belong to the stored
    image and the stored text: the caller encodes them again. Masks and frame counts stay as they
    are. On a flip the hands swap, their masks included."""
    image = as_rgb(row["image_jpeg"])
    size = (image.shape[1], image.shape[0])
    k = row_intrinsics(row, size)
    geometric = cfg.fov or cfg.rotation_degrees > 0 or cfg.aspect != (0.0, 0.0)
    if geometric or cfg.flip > 0:
        camera = sample_camera(k, size, trajectory_uv(row["states"], row["valid"], k, size),
                               cfg if geometric else _no_geometry(cfg), rng)
    else:
        camera = VirtualCamera.identity(k, size)
    out = dict(row)
    if not (camera.flip or geometric) and cfg.colour <= 0:
        return out
    new = warp_image(image, k, camera)
    texts = [row.get(key) or "" for key in ("caption", "plan", "predicted_plan")]
    if cfg.colour > 0:
        new = jitter_colour(new, cfg, any(names_colour(t) for t in texts), rng)
    out["image_jpeg"] = new
    out["image_width"], out["image_height"] = camera.size
    out["intrinsics"] = camera.intrinsics.astype(np.float32)
    out["fov"] = np.array(fov_of(camera.intrinsics, camera.size), np.float32)
    out["states"], out["valid"] = (a.astype(np.asarray(b).dtype) for a, b in
                                   zip(view_states(row["states"], row["valid"], camera), (row["states"], row["valid"])))
    for key in ("joints", "arkit_joints"):
        if row.get(key) is not None:
            out[key] = view_points(row[key], camera).astype(np.asarray(row[key]).dtype)
    out["depth_features"] = None  # of the stored image: encode the new one
    if camera.flip:
        for key in ("caption", "plan", "predicted_plan"):
            if row.get(key) is not None:
                out[key] = swap_sides(row[key])
        if "plan_token_ids" in row:
            out["plan_token_ids"] = None  # re-tokenised from the mirrored text
        out["flipped"] = True
    return out


def fov_of(intrinsics: np.ndarray, size: tuple[int, int]) -> tuple[float, float]:
    """Horizontal and vertical FoV (rad), as the data build computes the FoV token."""
    from empire.data.egodex import fov_from_intrinsics

    return fov_from_intrinsics(np.asarray(intrinsics), *size)


def _no_geometry(cfg):
    """The flip alone: the stored view, mirrored."""
    from dataclasses import replace

    return replace(cfg, fov=False, rotation_degrees=0.0, aspect=(0.0, 0.0))


# ---------------------------------------------------------------------------- a training batch
def reads_depth(cfg) -> bool:
    """Whether a model reads the rows' depth features: the planner's prefix, or the actor's
    depth cross-attention."""
    return "depth" in cfg.planner.prefix or bool(cfg.actor.depth_cross_attention)


def augment_rows(rows: list[dict], cfg, rng: np.random.Generator, depth_encoder=None, depth: bool = True) -> list[dict]:
    """Training rows seen from virtual cameras, each with depth features of its new view. The
    `depth_encoder` (empire.depth.DepthFeatureEncoder) encodes the new images. Where no model
    reads depth (`depth=False`), the features are zeros of the stored shape, because the batch
    still carries them."""
    out = []
    for row in rows:
        new = augment_row(row, cfg, rng)
        stored = row.get("depth_features")
        if new.get("depth_features") is None and stored is not None:
            stored = np.asarray(stored)
            if not depth:
                new["depth_features"] = np.zeros_like(stored)
            elif depth_encoder is None:
                raise ValueError(f"window {row.get('window_id')}: the view augmentation needs a depth encoder for the "
                                 f"new view's depth features (planner.depth_encoder)")
            else:
                new["depth_features"] = depth_encoder(np.asarray(new["image_jpeg"])[None])[0].astype(stored.dtype)
        out.append(new)
    return out


def check_view_depth(cfg, section: str, provenance: dict) -> None:
    """Refuse the view augmentation when a model reads depth features and no depth encoder is
    named for the new views. The cached features belong to the stored view. `provenance` is the
    dataset's (empire.provenance): the workers use the encoder it records."""
    from empire.errors import UserError

    if not getattr(cfg, section).augment.enabled or not reads_depth(cfg):
        return
    if not ((provenance.get("depth_encoder") or {}).get("path") or cfg.planner.depth_encoder):
        raise UserError(f"{section}.augment.enabled renders each window from a new camera, whose depth features the "
                        f"cached ones of the stored view are not, and no depth encoder is named to encode it; set "
                        f"planner.depth_encoder (the one jobs/build_dataset.py used) or {section}.augment.enabled=false")


# ---- the hand-swapping horizontal flip alone (stage2.flip_prob): the stored depth-token grid mirrored too
def flip_row(row: dict) -> dict:
    """The horizontally mirrored window: image, depth-token grid, left/right words in caption
    and plans, and the states mirrored with the hands swapped (empire.hands.representation).
    The public code swaps the words of the instruction only; the plan names hands too."""
    out = dict(row)
    out["image_jpeg"] = np.ascontiguousarray(as_rgb(row["image_jpeg"])[:, ::-1])
    depth = np.asarray(row["depth_features"])
    grid = int(round(np.sqrt(depth.shape[0])))
    if grid * grid != depth.shape[0]:
        raise ValueError(f"window {row['window_id']}: {depth.shape[0]} depth tokens are not a square grid to flip")
    out["depth_features"] = depth.reshape(grid, grid, -1)[:, ::-1].reshape(depth.shape).copy()
    out["caption"] = swap_sides(row["caption"])
    out["plan"] = swap_sides(row["plan"])
    if "predicted_plan" in row:
        out["predicted_plan"] = swap_sides(row["predicted_plan"])
        out["plan_token_ids"] = None  # re-tokenised from the mirrored text
    out["states"], out["valid"] = mirror_states(row["states"], row["valid"])
    out["flipped"] = True
    return out
