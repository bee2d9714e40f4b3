"""What `empire predict` writes beside forecast.json (empire/predict.py, docs/PREDICT.md):
forecast.mp4 (the deployable forecast drawn over the next 5 s of the video where it continues,
over the still image otherwise) and forecast.rrd (the Rerun recording), at an output size of
at most MAX_VIDEO_WIDTH.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from empire.layout import FPS, HORIZON
from empire.predict_inputs import Observation

MAX_VIDEO_WIDTH = 1280  # the MP4's width at most (a 4K clip drawn at full size is slow to write and to watch)


def output_size(width: int, height: int) -> tuple[int, int]:
    """The MP4's frame size: the input's, at most MAX_VIDEO_WIDTH wide, even sides (H.264/MPEG-4)."""
    scale = min(1.0, MAX_VIDEO_WIDTH / width)
    return max(2, int(width * scale) // 2 * 2), max(2, int(height * scale) // 2 * 2)


def _label(frame: np.ndarray, lines: list[str]) -> np.ndarray:
    import cv2

    scale = max(0.5, frame.shape[1] / 1280)
    for i, text in enumerate(lines):
        origin = (int(10 * scale), int((24 + 22 * i) * scale))
        cv2.putText(frame, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, (0, 0, 0), int(3 * scale), cv2.LINE_AA)
        cv2.putText(frame, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, (255, 255, 255), max(1, int(scale)),
                    cv2.LINE_AA)
    return frame


def later_frames(observation: Observation, size: tuple[int, int]):
    """Yields, for steps 1..60, the video frame 1/12 s apart from the observation at `size`, or
    None past the video's end; for an image, None throughout."""
    import cv2

    if observation.kind != "video":
        yield from (None for _ in range(HORIZON))
        return
    capture = cv2.VideoCapture(observation.path)
    try:
        wanted = [int(round((observation.at_s + f / FPS) * observation.fps)) for f in range(1, HORIZON + 1)]
        t, frame, ended = -1, None, False
        for target in wanted:
            while not ended and t < target:
                ok, frame = capture.read()
                ended, t = not ok, t + (1 if ok else 0)
            yield None if ended or t != target else cv2.resize(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB), size,
                                                              interpolation=cv2.INTER_AREA)
    finally:
        capture.release()


def write_video(path: Path, observation: Observation, row: dict, deployable: np.ndarray, current: np.ndarray,
                current_valid: np.ndarray, plan: str) -> dict:
    """forecast.mp4: frame 0 the observation (with the current hands, when given), then the 60
    steps of the deployable forecast, each over the video's frame at that time, or over the
    observation where the video has ended (or for an image). The joints are projected with the
    observation's camera: a user's video carries no camera poses, so where the camera moves
    the drawing is where the hands would be seen from the observation's viewpoint."""
    import cv2

    from empire.eval.render import draw_hands, write_mp4

    height, width = observation.image.shape[:2]
    size = output_size(width, height)
    k = np.asarray(row["intrinsics"], np.float64).copy()  # for the resized observation the models saw
    seen = row["image_jpeg"].shape[1::-1]
    k[:2] *= np.array([[size[0] / seen[0]], [size[1] / seen[1]]])
    still = cv2.resize(observation.image, size, interpolation=cv2.INTER_AREA)
    over_video = 0

    def frames():
        nonlocal over_video
        first = draw_hands(still, current, k, current_valid, "truth") if current_valid.any() else still.copy()
        yield _label(first, ["now (the observation)", row["caption"][:80]])
        for f, frame in enumerate(later_frames(observation, size)):
            over_video += frame is not None
            background = still if frame is None else frame
            drawn = draw_hands(background, deployable[f], k, None, "pred")
            lines = [f"+{(f + 1) / FPS:.2f} s (deployable forecast{'' if frame is not None else ', still image'})",
                     plan[:80] or row["caption"][:80]]
            yield _label(drawn, lines)

    written = write_mp4(path, frames())
    return {**written, "steps_over_video": over_video, "steps_over_still_image": HORIZON - over_video}


def recording_frames(observation: Observation, size: tuple[int, int]):
    """The video's frames at the 60 steps for the Rerun recording (empire.viz.rerun.VideoFrames),
    the observation where the video has ended; None for an image. No camera poses: a user's
    video has none, so the recording keeps the camera at the observation's pose."""
    from empire.viz.rerun import VideoFrames

    if observation.kind != "video":
        return None
    still = None
    images, frames = [], []
    for f, frame in enumerate(later_frames(observation, size)):
        if frame is None:
            import cv2

            still = still if still is not None else cv2.resize(observation.image, size, interpolation=cv2.INTER_AREA)
        images.append(still if frame is None else frame)
        frames.append(int(round((observation.at_s + (f + 1) / FPS) * observation.fps)) if frame is not None
                      else observation.frame_index)
    return VideoFrames(images, None, frames)


def write_recording(path: Path, observation: Observation, row: dict, answer: dict, joints: np.ndarray,
                    current: np.ndarray, current_valid: np.ndarray) -> Path:
    """forecast.rrd: the forecast over the observation and, for a video, its following frames."""
    name = Path(observation.path).stem + (f"@{observation.at_s:g}s" if observation.kind == "video" else "")
    return forecast_recording(path, name, row, answer["plan"], int(answer["deployable"]), joints, current,
                              current_valid, recording_frames(observation, row["image_jpeg"].shape[1::-1]))


def forecast_recording(path: Path, name: str, row: dict, plan: str, deployable: int, joints: np.ndarray,
                       current: np.ndarray, current_valid: np.ndarray, video=None) -> Path:
    """A forecast's `.rrd` (docs/RERUN.md): a predictions-like row without ground truth, over the
    observation row's RGB image (`image_jpeg` (H, W, 3), `intrinsics`, `caption`) and the later
    `video` frames if any. `empire predict` and the service's `recording: true` both write it."""
    import cv2

    from empire.viz.rerun import write_recording as record

    image = row["image_jpeg"]
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
    if not ok:
        raise RuntimeError("OpenCV could not encode the observation as JPEG")
    recorded = {"window_id": name, "task": "", "split": "", "plan": plan, "deployable": deployable,
                "deployable_joints": joints[deployable], "gt_joints": None, "valid": None, "current_joints": current,
                "current_valid": current_valid}
    window = {"window_id": name, "image_jpeg": jpeg.tobytes(), "intrinsics": row["intrinsics"],
              "caption": row["caption"]}
    return record(path, recorded, window, joints, video)
