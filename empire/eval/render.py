"""Hands drawn onto images: predicted and ground-truth 21-joint skeletons projected with the
camera intrinsics (left hand blue, right hand red; the ground truth in a lighter shade, thinner).

Joints are in the camera frame of the observation (OpenCV axes: x right, y down, z forward). On
a later video frame they are first moved into that frame's camera: world = T_cam(obs) p,
p' = T_cam(t)^-1 world, with the recording's camera-to-world transforms.

The evaluation's renders (docs/EVALUATION.md): panels at least PANEL_HEIGHT px high (a smaller
image is upscaled, its intrinsics with it; line widths follow the panel height), each with its
time label, over a legend band and a text band (the caption and the plan): `render_window` on
the observation image, `render_video` on the recording's later video frames, `write_window_video`
an MP4 of the 61 steps (`write_mp4`, which `empire predict`'s forecast.mp4 also uses).
"""

from __future__ import annotations

import functools

import numpy as np

from empire.layout import FPS, HORIZON

# OpenPose order (docs/EGODEX.md): 0 wrist; thumb 1-4, index 5-8, middle 9-12, ring 13-16, little 17-20.
BONES = [(0, 1), (1, 2), (2, 3), (3, 4)] + [(0, s) for s in (5, 9, 13, 17)] + \
    [(s + i, s + i + 1) for s in (5, 9, 13, 17) for i in range(3)]
COLOURS = {"pred": ((40, 60, 255), (255, 60, 40)), "truth": ((170, 190, 255), (255, 190, 170))}  # RGB: left blue, right red
PANEL_HEIGHT = 360  # px: the least height of a render's panel, where a hand's fingers can be told apart
BAND = (30, 30, 30)  # RGB background of the legend and text bands
TEXT, TITLE = (235, 235, 235), (255, 220, 90)
CAPTION_LINES, PLAN_LINES = 3, 6  # the most lines of each in the text band (then "...")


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
               kind: str = "pred", scale: float = 1.0) -> np.ndarray:
    """Draw (2, 21, 3) joints of both hands onto an RGB image (a copy); `valid` (2,) skips hands;
    `scale` multiplies the line width and joint radius (2 and 3 px for "pred", 1 and 2 for "truth")."""
    import cv2

    out = np.ascontiguousarray(image.copy())
    pixels, in_front = project(np.asarray(joints, np.float64), intrinsics)
    drawable = (in_front & np.isfinite(pixels).all(-1)).tolist()  # (2, 21): in front, and a finite pixel
    points = np.where(np.isfinite(pixels), pixels, 0).astype(np.int64).tolist()  # (one conversion, not per joint)
    thickness, radius = _style(kind, scale)
    for hand in range(2):
        if valid is not None and not valid[hand]:
            continue
        colour, p, ok = COLOURS[kind][hand], points[hand], drawable[hand]
        for a, b in BONES:
            if ok[a] and ok[b]:
                cv2.line(out, p[a], p[b], colour, thickness, cv2.LINE_AA)
        for j in range(21):
            if ok[j]:
                cv2.circle(out, p[j], radius, colour, -1, cv2.LINE_AA)
    return out


def _style(kind: str, scale: float) -> tuple[int, int]:
    """(line width, joint radius) in px of a skeleton of `kind`."""
    thickness, radius = (2, 3) if kind == "pred" else (1, 2)
    return max(1, int(round(thickness * scale))), max(1, int(round(radius * scale)))


# --------------------------------------------------------------------------- panels
def resized(image: np.ndarray, intrinsics: np.ndarray, height: int) -> tuple[np.ndarray, np.ndarray]:
    """The image at `height` px (aspect kept) and its intrinsics: focal lengths and principal
    point scaled by the same factors (pixel edges on integers, as cv2.resize maps them)."""
    import cv2

    h, w = image.shape[:2]
    k = np.asarray(intrinsics, np.float64).reshape(3, 3).copy()
    if h == height:
        return np.ascontiguousarray(image), k
    width = max(1, int(round(w * height / h)))
    out = cv2.resize(image, (width, height), interpolation=cv2.INTER_CUBIC if height > h else cv2.INTER_AREA)
    k[0] *= width / w
    k[1] *= height / h
    return out, k


def upscaled(image: np.ndarray, intrinsics: np.ndarray, height: int = PANEL_HEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """`resized` to at least `height` px; a taller image is left as it is (never downscaled)."""
    return resized(image, intrinsics, max(height, image.shape[0]))


def step_label(step: int, digits: int = 1) -> str:
    """A panel's time: "now" for the observation (step -1), "+2.5 s" for forecast frame 29."""
    return "now (the observation)" if step < 0 else f"+{(step + 1) / FPS:.{digits}f} s"


def hands_panel(image: np.ndarray, intrinsics: np.ndarray, pred: np.ndarray | None, truth: np.ndarray | None,
                valid: np.ndarray | None, label: str) -> np.ndarray:
    """One panel: the true hands (`valid` ones) under the forecast's (either None: not drawn), line
    widths from the panel's height, and its time label in the top-left corner."""
    import cv2

    scale = image.shape[0] / PANEL_HEIGHT
    out = np.ascontiguousarray(image.copy())
    if truth is not None:
        out = draw_hands(out, truth, intrinsics, valid, "truth", scale)
    if pred is not None:
        out = draw_hands(out, pred, intrinsics, None, "pred", scale)
    size, width = 0.8 * scale, max(1, int(round(2 * scale)))
    origin = (int(round(10 * scale)), int(round(32 * scale)))
    cv2.putText(out, _ascii(label), origin, cv2.FONT_HERSHEY_SIMPLEX, size, (0, 0, 0), width + 2 * max(1, int(scale)),
                cv2.LINE_AA)
    cv2.putText(out, _ascii(label), origin, cv2.FONT_HERSHEY_SIMPLEX, size, (255, 255, 255), width, cv2.LINE_AA)
    return out


def moved(joints: np.ndarray, pose: np.ndarray | None) -> np.ndarray:
    """Joints of the observation's camera frame in a video frame's camera, given that camera's pose
    in the observation's frame (empire.viz.rerun.VideoFrames.camera_poses; None: not moved)."""
    return joints if pose is None else move_to_frame(joints, np.eye(4), pose)


# --------------------------------------------------------------------------- bands
def _ascii(text) -> str:
    """What OpenCV's Hershey fonts can draw: accents dropped, other characters left out."""
    import unicodedata

    return unicodedata.normalize("NFKD", str(text or "")).encode("ascii", "ignore").decode()


def _text_width(text: str, size: float, width: int) -> int:
    import cv2

    return cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, size, width)[0][0]


def wrap(text: str, width: int, size: float, thickness: int = 1) -> list[str]:
    """`text` over lines no wider than `width` px in FONT_HERSHEY_SIMPLEX at `size` (words kept
    whole unless one alone is wider than a line; line breaks kept)."""
    lines = []
    for paragraph in _ascii(text).splitlines() or [""]:
        line = ""
        for word in paragraph.split():
            while len(word) > 1 and _text_width(word, size, thickness) > width:  # too long for any line: cut
                cut = len(word) - 1
                while cut > 1 and _text_width(word[:cut], size, thickness) > width:
                    cut -= 1
                if line:
                    lines.append(line)
                    line = ""
                lines.append(word[:cut])
                word = word[cut:]
            candidate = f"{line} {word}" if line else word
            if line and _text_width(candidate, size, thickness) > width:
                lines.append(line)
                line = word
            else:
                line = candidate
        lines.append(line)
    return lines


def _band_style(scale: float) -> tuple[float, int, int, int]:
    """(font size, stroke, line height, margin) of the bands under panels `scale` x PANEL_HEIGHT high."""
    return 0.6 * scale, max(1, int(round(scale))), int(round(26 * scale)), int(round(10 * scale))


def legend_band(width: int, scale: float = 1.0) -> np.ndarray:
    """A band `width` px wide: a swatch of both hands' colours and the words for each shade (ground
    truth lighter, deployable forecast darker), then which hand is which colour; items flow onto
    further lines where the band is narrow."""
    import cv2

    size, stroke, line_height, margin = _band_style(scale)
    swatch, gap = int(round(22 * scale)), int(round(8 * scale))
    items = [("truth", "ground truth (lighter)", TEXT, 4), ("pred", "deployable forecast (darker)", TEXT, 4),
             (None, "left hand = blue,", COLOURS["pred"][0], 1), (None, "right hand = red", COLOURS["pred"][1], 0)]
    placed, x, row = [], margin, 0
    for kind, text, colour, gaps in items:
        w = (2 * swatch + 2 * gap if kind else 0) + _text_width(text, size, stroke)
        if x > margin and x + w > width - margin:
            x, row = margin, row + 1
        placed.append((x, row, kind, text, colour))
        x += w + gaps * gap
    band = np.empty((2 * margin + (row + 1) * line_height, width, 3), np.uint8)
    band[:] = BAND
    for x, row, kind, text, colour in placed:
        y = margin + row * line_height + line_height // 2  # the line's middle
        if kind:
            thickness, radius = _style(kind, scale)
            for hand in range(2):
                a, b = (x + hand * (swatch + gap), y), (x + hand * (swatch + gap) + swatch, y)
                cv2.line(band, a, b, COLOURS[kind][hand], thickness, cv2.LINE_AA)
                for point in (a, b):
                    cv2.circle(band, point, radius, COLOURS[kind][hand], -1, cv2.LINE_AA)
            x += 2 * swatch + 2 * gap
        cv2.putText(band, text, (x, y + int(round(7 * scale))), cv2.FONT_HERSHEY_SIMPLEX, size, colour, stroke,
                    cv2.LINE_AA)
    return band


def text_band(width: int, blocks: list[tuple[str, str, int]], scale: float = 1.0) -> np.ndarray:
    """A band `width` px wide of titled paragraphs (title, text, most lines), each word-wrapped,
    cut with "..." past its lines; the title in its own colour."""
    import cv2

    size, stroke, line_height, margin = _band_style(scale)
    lines = []
    for title, text, most in blocks:
        wrapped = wrap(f"{title}: {text}", width - 2 * margin, size, stroke)
        if len(wrapped) > most:
            room = width - 2 * margin - _text_width(" ...", size, stroke)
            wrapped = wrapped[:most - 1] + [wrap(wrapped[most - 1], room, size, stroke)[0] + " ..."]
        lines += [(line, title if i == 0 else None) for i, line in enumerate(wrapped)]
    band = np.empty((2 * margin + len(lines) * line_height, width, 3), np.uint8)
    band[:] = BAND
    for i, (line, title) in enumerate(lines):
        origin = (margin, margin + i * line_height + line_height // 2 + int(round(7 * scale)))
        cv2.putText(band, line, origin, cv2.FONT_HERSHEY_SIMPLEX, size, TEXT, stroke, cv2.LINE_AA)
        if title and line.startswith(f"{title}:"):  # drawn over in the title's colour
            cv2.putText(band, f"{title}:", origin, cv2.FONT_HERSHEY_SIMPLEX, size, TITLE, stroke, cv2.LINE_AA)
    return band


def plan_text(plan: str | None, closed: bool | None = True) -> str:
    """The plan as a render shows it: without its <cot> tags; said so where it is empty or the
    planner stopped before </cot>."""
    body = (plan or "").replace("<cot>", " ").replace("</cot>", " ").strip()
    if not body:
        return "(no plan text)"
    return body if closed or closed is None else f"{body} [unfinished: no </cot>]"


def compose(panels: list[np.ndarray], caption: str | None = None, plan: str | None = None) -> np.ndarray:
    """Panels of one height side by side, over the legend band and, where given, the caption and
    the plan (`plan_text`'s words); padded to even sides (an MP4's frames need them)."""
    strip = np.concatenate(panels, axis=1)
    scale = strip.shape[0] / PANEL_HEIGHT
    for x in np.cumsum([p.shape[1] for p in panels])[:-1]:  # a dividing line, over the panels' pixels
        strip[:, x - 1:x + 1] = 0
    blocks = ([("caption", caption or "(no caption)", CAPTION_LINES)] if caption is not None else []) + \
        ([("plan", plan, PLAN_LINES)] if plan is not None else [])
    out = np.concatenate([strip, _bands(strip.shape[1], scale, tuple(blocks))], axis=0)
    pad = (out.shape[0] % 2, out.shape[1] % 2)
    if any(pad):
        out = np.pad(out, ((0, pad[0]), (0, pad[1]), (0, 0)))
    return out


@functools.lru_cache(maxsize=8)
def _bands(width: int, scale: float, blocks: tuple) -> np.ndarray:
    """The legend band over the text band (if any blocks), for `compose`: the same for every frame
    of a window's MP4, so drawn once (read-only: callers concatenate, never draw into it)."""
    bands = np.concatenate([legend_band(width, scale)] + ([text_band(width, list(blocks), scale)] if blocks else []),
                           axis=0)
    bands.flags.writeable = False
    return bands


# --------------------------------------------------------------------------- renders
def render_window(image: np.ndarray, intrinsics: np.ndarray, pred: np.ndarray, truth: np.ndarray, valid: np.ndarray,
                  frames: tuple[int, ...] = (0, 29, 59), label: str = "", plan: str | None = None) -> np.ndarray:
    """The observation image (upscaled to at least PANEL_HEIGHT px) with the deployable forecast
    over the true hands at a few horizon frames side by side, each panel with its time, over the
    legend and the caption (`label`) and plan bands. pred, truth (60, 2, 21, 3); valid (60, 2)."""
    image, k = upscaled(image, intrinsics)
    panels = [hands_panel(image, k, pred[f], truth[f], valid[f], step_label(f)) for f in frames]
    return compose(panels, label, plan)


def render_video(video, intrinsics: np.ndarray, pred: np.ndarray, truth: np.ndarray, valid: np.ndarray,
                 frames: tuple[int, ...] = (29, 59), caption: str = "", plan: str | None = None) -> np.ndarray:
    """The same on the recording's video frames at those steps (empire.viz.rerun.VideoFrames, at a
    size that `intrinsics` projects onto), the joints moved into each frame's camera."""
    panels = [hands_panel(video.images[f], intrinsics, moved(pred[f], _pose(video, f)),
                          moved(truth[f], _pose(video, f)), valid[f], f"{step_label(f)} (video)") for f in frames]
    return compose(panels, caption, plan)


def _pose(video, f: int) -> np.ndarray | None:
    return None if video.camera_poses is None else video.camera_poses[f]


def write_window_video(path, image: np.ndarray, intrinsics: np.ndarray, pred: np.ndarray, truth: np.ndarray,
                       valid: np.ndarray, current: np.ndarray, current_valid: np.ndarray, caption: str = "",
                       plan: str | None = None, video=None) -> dict:
    """`path` (.mp4, FPS): frame 0 the observation with the tracked hands, then the HORIZON
    forecast frames, each with that frame's ground truth and deployable forecast on the
    observation image (upscaled as `render_window`'s) and, given the recording's video
    (empire.viz.rerun.VideoFrames at the upscaled image's size, with its `observation` frame), on
    the video frame at that time beside it, with the time, the legend and the caption and plan."""
    image, k = upscaled(image, intrinsics)

    def frames():
        for step in range(-1, HORIZON):
            if step < 0:
                panels = [hands_panel(image, k, None, current, current_valid, step_label(step))]
                if video is not None:
                    background = video.observation if video.observation is not None else image
                    panels.append(hands_panel(background, k, None, current, current_valid, "now (video)"))
            else:
                panels = [hands_panel(image, k, pred[step], truth[step], valid[step], step_label(step, 2))]
                if video is not None:
                    pose = _pose(video, step)
                    panels.append(hands_panel(video.images[step], k, moved(pred[step], pose), moved(truth[step], pose),
                                              valid[step], f"{step_label(step, 2)} (video)"))
            yield compose(panels, caption, plan)

    return write_mp4(path, frames())


def write_mp4(path, frames, fps: int = FPS) -> dict:
    """RGB frames of one size as an MPEG-4 video (OpenCV's mp4v); {"file", "frames", "fps", "size"}."""
    import cv2

    writer, size, count = None, None, 0
    try:
        for frame in frames:
            if writer is None:
                size = (frame.shape[1], frame.shape[0])
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
                if not writer.isOpened():
                    raise RuntimeError(f"OpenCV cannot write MPEG-4 video to {path}")
            if (frame.shape[1], frame.shape[0]) != size:
                raise ValueError(f"{path}: frame {count} is {frame.shape[1]}x{frame.shape[0]}, "
                                 f"the video {size[0]}x{size[1]}")
            writer.write(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))
            count += 1
    finally:
        if writer is not None:
            writer.release()
    return {"file": getattr(path, "name", str(path)), "frames": count, "fps": fps, "size": list(size or (0, 0))}
