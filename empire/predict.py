"""`empire predict`: plan then act on a user's own image or video (docs/PREDICT.md).

    empire predict --video clip.mp4 --at 2.0 --caption "Open the box." --planner P --actor A \
        --mano-dir MANO --depth-model D [--fov H V | --intrinsics K.json] [--hands hands.json] --out DIR

One observation (the image, or the video's frame at `--at` seconds) goes the served path: it is
written as the body of `POST /v1/forecast` and checked and resized by `serve.api.parse_forecast`,
so the command sees exactly what the service would; `PlanThenAct` plans and samples K
trajectories with the service's seeding; `serve.api.forecast_answer` shapes the answer. OUT gets:

- `forecast.json`: that answer (plan, K trajectories, the deployable one) with the frame, units,
  rate, camera and source named in the file;
- `forecast.mp4`: the deployable forecast drawn over the next 5 s of the video where the video
  continues (over the still observation otherwise), 12 fps;
- `forecast.rrd`: the Rerun recording (empire.viz.rerun, docs/RERUN.md).

Without `--fov` or `--intrinsics` the field of view is the depth model's own camera estimate
(Depth Anything 3 networks with a camera decoder predict it); a depth model without one stops
the command in one line naming `--fov`. Every user mistake is a `UserError`, raised before
anything is written.
"""

from __future__ import annotations

import argparse
import base64
import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from empire.errors import UserError, user_errors
from empire.layout import FPS, HORIZON  # the forecast's rate and steps: 5 s
from empire.predict_inputs import hand_state, read_hands, read_image, read_intrinsics, read_video_frame
from empire.predict_outputs import write_recording, write_video

logger = logging.getLogger("empire.predict")

FORMAT, VERSION = "empire.forecast", 1  # forecast.json (docs/PREDICT.md)
FILES = {"forecast": "forecast.json", "video": "forecast.mp4", "recording": "forecast.rrd"}
# An estimated angle outside [1, 179] degrees is no camera's (the decoder's ReLU gives 0 when it
# has nothing to say, as a random-initialised one does): refused rather than planned with.
MIN_FOV_DEG = 1.0
DA3_CAMERA_SIDE = 504  # Depth Anything 3's own processing resolution (its API's process_res), long side
# What each field of the served request is called on this command line (serve.api.ApiError.field).
FLAGS = {"caption": "--caption", "intrinsics": "--intrinsics", "fov_deg": "--fov", "hand_state": "--hands",
         "num_samples": "--num-samples", "seed": "--seed"}


@dataclass
class Prediction:
    """What `predict` made: the forecast as PlanThenAct returned it, the observation row the
    models read, the camera, and the files written (empty without `out`)."""
    forecast: object  # empire.inference.Forecast (batch of one)
    row: dict
    camera: dict
    answer: dict  # forecast.json's content
    files: dict[str, Path] = field(default_factory=dict)


# --------------------------------------------------------------------------- the camera
def camera_decoder(depth_model: str | None):
    """Whether the depth model predicts the camera: (True, "") or (False, why not), from its
    config alone, before any model is loaded. Depth Anything 3's any-view networks (da3-small,
    -base, -large, -giant) have a camera decoder; DA3METRIC and DA3MONO and transformers'
    Depth Anything V1/V2 do not."""
    if not depth_model:
        return False, "no --depth-model is given"
    from empire.depth.encoder import _local

    meta = json.loads((_local(str(depth_model)) / "config.json").read_text())
    name = str(meta.get("model_name", ""))
    if not name.startswith("da3"):
        return False, f"--depth-model {depth_model} ({meta.get('model_type') or 'not Depth Anything 3'}) does not " \
                      f"estimate the camera"
    from depth_anything_3.cfg import load_config
    from depth_anything_3.registry import MODEL_REGISTRY

    if name not in MODEL_REGISTRY or "cam_dec" not in load_config(MODEL_REGISTRY[name]):
        return False, f"--depth-model {depth_model} ({name}) has no camera decoder"
    return True, ""


def estimate_fov(encoder, image: np.ndarray) -> tuple[float, float]:
    """(horizontal, vertical) field of view in radians from a Depth Anything 3 network's camera
    decoder, on the image at DA3's processing size (aspect kept, sides multiples of 14). The
    decoder's pose encoding holds the two angles directly (its [..., 7] vertical, [..., 8]
    horizontal: depth_anything_3.model.utils.transform.pose_encoding_to_extri_intri)."""
    import cv2
    import torch

    from empire.depth.encoder import IMAGENET_MEAN, IMAGENET_STD, PATCH_SIZE

    network = encoder.model
    height, width = image.shape[:2]
    scale = DA3_CAMERA_SIDE / max(height, width)
    size = tuple(max(PATCH_SIZE, int(round(s * scale / PATCH_SIZE)) * PATCH_SIZE) for s in (width, height))
    resized = cv2.resize(image, size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    x = torch.from_numpy((resized - IMAGENET_MEAN) / IMAGENET_STD).permute(2, 0, 1)[None, None].to(encoder.device)
    with torch.no_grad():
        feats, _ = network.backbone(x, cam_token=None, export_feat_layers=[])
        encoding = network.cam_dec(feats[-1][1]).float().cpu().numpy().reshape(-1)
    return float(encoding[8]), float(encoding[7])


# --------------------------------------------------------------------------- models
def trained_planner(actor: str | Path) -> str:
    """The planner bundle the actor bundle names (actor.json's `planner`), as empire/jobs/evaluate.py
    resolves it."""
    meta = Path(actor) / "actor.json"
    named = json.loads(meta.read_text()).get("planner") if meta.is_file() else None
    if not named:
        raise UserError(f"--actor {actor} names no planner bundle{'' if meta.is_file() else ' (no actor.json)'}; "
                        f"pass --planner")
    return named


def configured_depth_model(planner: str | Path) -> str | None:
    """The depth encoder the planner was trained with (its run's planner.depth_encoder)."""
    meta = json.loads((Path(planner) / "planner.json").read_text())
    return meta.get("config", {}).get("planner", {}).get("depth_encoder") or None


def check_models(planner: str, actor: str, mano_dir: str, depth_model: str | None) -> None:
    from empire.hands.mano import check_mano_dir
    from empire.models.bundle import planner_fingerprint

    if not (Path(planner) / "planner.json").is_file():
        raise UserError(f"--planner {planner} is not a planner bundle (no planner.json); jobs/stage1.py writes "
                        f"OUT/planner")
    if not (Path(actor) / "actor.json").is_file():
        raise UserError(f"--actor {actor} is not an actor bundle (no actor.json); jobs/stage2.py writes OUT/actor")
    trained = json.loads((Path(actor) / "actor.json").read_text()).get("planner_fingerprint")
    if trained and trained != planner_fingerprint(planner):
        raise UserError(f"--actor {actor} was trained against planner {trained}, not --planner {planner}; pass the "
                        f"planner it was trained with")
    check_mano_dir(str(mano_dir), "--mano-dir")
    if not depth_model:
        raise UserError(f"--depth-model is required: the planner {planner} reads depth features of the image and "
                        f"names no depth encoder of its own (planner.depth_encoder)")
    from empire.depth.encoder import check_depth_model

    check_depth_model(str(depth_model), "--depth-model")


# --------------------------------------------------------------------------- the served path
def request_body(image: np.ndarray, caption: str, fov: tuple[float, float] | None, intrinsics, hands: dict | None,
                 num_samples: int, seed: int) -> bytes:
    """The observation as the body of POST /v1/forecast (docs/SERVING.md), the image as PNG
    (lossless: the models see the user's pixels, resized only by the service's own rule)."""
    import cv2

    ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("OpenCV could not encode the observation as PNG")
    body = {"image": base64.b64encode(png.tobytes()).decode(), "caption": caption, "num_samples": num_samples,
            "seed": seed}
    if intrinsics is not None:
        body["intrinsics"] = intrinsics
    elif fov is not None:
        body["fov_deg"] = list(fov)
    if hands:
        body["hand_state"] = hands
    return json.dumps(body).encode()


def observation_row(body: bytes, planner: str | Path, source_flag: str) -> dict:
    """serve.api.parse_forecast's row; its errors become one line naming this command's argument."""
    from serve.api import ApiError, Limits, observation_width, parse_forecast

    # The service's checks and resizing; its size limits guard a network service, not a local file.
    limits = Limits(max_body_bytes=2**62, max_image_side=2**31, max_samples=Limits.max_samples,
                    observation_width=observation_width(planner))
    try:
        row, _ = parse_forecast(body, limits)
    except ApiError as e:
        top = e.field.split(".")[0]
        where = FLAGS.get(top, source_flag)
        detail = e.field[len(top) + 1:]
        raise UserError(f"{where}{f' ({detail})' if detail else ''} {e.reason}") from None
    return row


def load_model(planner: str, actor: str, mano_dir: str, depth_model: str, device: str | None = None):
    from empire.inference import PlanThenAct

    return PlanThenAct.load(planner, actor, mano_dir, depth_model=depth_model, device=device)


def _refuse_existing(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; pass a folder")
    clash = [n for n in FILES.values() if (out / n).exists()]
    if clash:
        logger.info("%s: replacing %s", out, ", ".join(clash))


# --------------------------------------------------------------------------- the command
def predict(caption: str, *, planner: str | Path | None = None, actor: str | Path, mano_dir: str | Path,
            video: str | Path | None = None, at: float | None = None, image: str | Path | None = None,
            fov: tuple[float, float] | None = None, intrinsics=None, hands: dict | str | Path | None = None,
            depth_model: str | None = None, num_samples: int = 8, seed: int = 0, out: str | Path | None = None,
            model=None, device: str | None = None) -> Prediction:
    """Plan then act on one image (`image`) or one video frame (`video` at `at` seconds).

    fov: (horizontal, vertical) degrees; intrinsics: the 3 x 3 matrix of the full-size image (or
    a K.json path); neither: the depth model's camera estimate. hands: the current hands (a
    hands.json path or its content). With `out`, writes forecast.json, forecast.mp4 and
    forecast.rrd there. `model`: a loaded PlanThenAct to reuse (it must be of these bundles)."""
    if (video is None) == (image is None):
        raise UserError("give exactly one of --video (with --at) and --image")
    if fov is not None and intrinsics is not None:
        raise UserError("give one of --fov H V and --intrinsics K.json, not both (--intrinsics holds the FoV too)")
    if image is not None and at is not None:
        raise UserError("--at is a time in --video; an --image has none: leave --at out")
    if not caption or not str(caption).strip():
        raise UserError("--caption is required: what the hands are to do, e.g. --caption \"Open the box.\"")
    if out is not None:
        _refuse_existing(Path(out).expanduser())
    actor = str(actor)
    planner = str(planner) if planner else trained_planner(actor)
    depth_model = str(depth_model) if depth_model else (configured_depth_model(planner)
                                                        if (Path(planner) / "planner.json").is_file() else None)
    if model is None:
        check_models(planner, actor, str(mano_dir), depth_model)
    if isinstance(intrinsics, (str, Path)):
        intrinsics = read_intrinsics(intrinsics)
    elif intrinsics is not None:
        intrinsics = np.asarray(intrinsics, np.float64).tolist()
    if isinstance(hands, (str, Path)):
        hands = read_hands(hands)
    elif hands is not None:
        hands = hand_state(hands)
    estimate = fov is None and intrinsics is None
    if estimate:
        can, why = camera_decoder(depth_model)
        if not can:
            raise UserError(f"--fov H V is needed (the camera's horizontal and vertical field of view in degrees, "
                            f"or --intrinsics K.json): {why}, so the FoV cannot be estimated")
    observation = read_video_frame(video, 0.0 if at is None else float(at)) if video is not None else read_image(image)
    source_flag = "--video" if video is not None else "--image"
    if not estimate:  # every check of the served path runs before any model loads
        row = observation_row(request_body(observation.image, caption, fov, intrinsics, hands, num_samples, seed),
                              planner, source_flag)
    model = model or load_model(planner, actor, str(mano_dir), depth_model, device)
    camera = {"source": "intrinsics" if intrinsics is not None else "fov"}
    if estimate:
        encoder = model.planning.depth_encoder
        horizontal, vertical = (math.degrees(a) for a in estimate_fov(encoder, observation.image))
        if not (MIN_FOV_DEG <= horizontal <= 180 - MIN_FOV_DEG and MIN_FOV_DEG <= vertical <= 180 - MIN_FOV_DEG):
            raise UserError(f"--fov H V is needed: the camera estimate of --depth-model {depth_model} "
                            f"({horizontal:.2f} x {vertical:.2f} degrees) is not a field of view")
        fov = (horizontal, vertical)
        camera = {"source": "estimated", "estimated_by": str(depth_model)}
        logger.info("no --fov given: the FoV estimated by %s is %.1f x %.1f degrees", depth_model, *fov)
        row = observation_row(request_body(observation.image, caption, fov, None, hands, num_samples, seed),
                              planner, source_flag)
    height, width = observation.image.shape[:2]
    fov_rad = [float(a) for a in row["fov"]]
    seen = row["image_jpeg"].shape[1::-1]
    full = np.asarray(row["intrinsics"], np.float64).copy()
    full[:2] *= np.array([[width / seen[0]], [height / seen[1]]])
    camera.update(fov_deg=[round(math.degrees(a), 4) for a in fov_rad], intrinsics=full.round(4).tolist(),
                  image_size=[width, height], observation_intrinsics=np.asarray(row["intrinsics"]).round(4).tolist(),
                  observation_size=list(seen))

    forecast = model([row], k=num_samples, seed=seed)  # seed + 0: the service's seeding of one request
    from serve.api import forecast_answer

    valid = forecast.state[1]  # what the actor started from (given joints fitted to MANO once)
    current = model.acting.current_joints(forecast.state)[0]
    plan = {"plan": forecast.plans[0], "closed": forecast.closed[0], "condition": model.condition}
    acted = {"states": forecast.states[0], "joints": forecast.joints[0], "deployable": int(forecast.deployable[0]),
             "current_joints": current}
    answer = {"format": FORMAT, "version": VERSION,
              "frame": "the camera frame of the observation: OpenCV axes, x right, y down, z forward, origin at the "
                       "camera centre",
              "length_unit": "metres", "fps": FPS, "horizon_steps": HORIZON,
              "step_times_s": [round((f + 1) / FPS, 6) for f in range(HORIZON)],
              "hands": ["left", "right"], "joint_order": "OpenPose 21: 0 wrist, 1-4 thumb, 5-8 index, 9-12 middle, "
                                                         "13-16 ring, 17-20 little",
              "caption": row["caption"], "seed": seed, "source": observation.source(), "camera": camera,
              **forecast_answer(row, plan, acted, forecast.seconds),
              "deployable_joints": np.round(acted["joints"][acted["deployable"]], 5).tolist(),
              "models": {"planner": planner, "actor": actor, "mano_dir": str(mano_dir), "depth_model": depth_model,
                         "planner_fingerprint": model.info.get("planner_fingerprint")}}
    files: dict[str, Path] = {}
    if out is not None:
        out = Path(out).expanduser()
        out.mkdir(parents=True, exist_ok=True)
        files = {name: out / file for name, file in FILES.items()}
        answer["video"] = write_video(files["video"], observation, row, acted["joints"][acted["deployable"]], current,
                                      valid[0], plan["plan"])
        write_recording(files["recording"], observation, row, answer, acted["joints"], current, valid[0])
        answer["recording"] = {"file": FILES["recording"], "viewer": f"rerun {files['recording']}"}
        files["forecast"].write_text(json.dumps(answer, indent=1))
    return Prediction(forecast, row, camera, answer, files)


def parser(prog: str = "empire predict") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Plan then act on your own image or video: forecast.json, "
                                "forecast.mp4 and forecast.rrd in --out (docs/PREDICT.md).")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--video", help="a video (MP4); the observation is its frame at --at seconds")
    source.add_argument("--image", help="one image (JPEG or PNG)")
    p.add_argument("--at", type=float, help="seconds into --video of the observation (default 0)")
    p.add_argument("--caption", required=True, help='what the hands are to do, e.g. "Open the box."')
    p.add_argument("--fov", type=float, nargs=2, metavar=("H", "V"),
                   help="the camera's horizontal and vertical field of view, degrees (default: the depth model's "
                        "estimate)")
    p.add_argument("--intrinsics", metavar="K.json", help="the 3 x 3 camera matrix of the full-size image, JSON")
    p.add_argument("--hands", metavar="hands.json", help="the current hands: {\"left\": [[x, y, z] x 21], \"right\": "
                                                         "...} metres, camera frame (either may be absent)")
    p.add_argument("--planner", help="planner bundle (default: the one the actor bundle names)")
    p.add_argument("--actor", required=True, help="Stage II actor bundle")
    p.add_argument("--mano-dir", required=True, help="the MANO folder (MANO_LEFT.pkl, MANO_RIGHT.pkl)")
    p.add_argument("--depth-model", help="depth encoder (default: the planner's planner.depth_encoder)")
    p.add_argument("--num-samples", type=int, default=8, help="K, the trajectories sampled (default 8)")
    p.add_argument("--seed", type=int, default=0, help="the sampler's seed: the same seed, the same forecast")
    p.add_argument("--out", required=True, help="the folder to write forecast.json, .mp4 and .rrd into")
    return p


def summary(prediction: Prediction) -> str:
    """What the command prints."""
    a, camera = prediction.answer, prediction.camera
    fov = f"{camera['fov_deg'][0]:.1f} x {camera['fov_deg'][1]:.1f} degrees"
    how = {"estimated": f"FoV estimated by the depth model {camera.get('estimated_by')}: {fov}",
           "fov": f"FoV given: {fov}", "intrinsics": f"FoV from --intrinsics: {fov}"}[camera["source"]]
    lines = [f"plan: {a['plan'] or '(none: ' + a['condition'] + ' condition)'}",
             f"{a['num_samples']} trajectories of both hands, 5 s at {FPS} fps, metres in the camera frame of the "
             f"observation; deployable: sample {a['deployable']}", how]
    if prediction.files:
        v = a["video"]
        lines += [f"forecast: {prediction.files['forecast']}",
                  f"video: {prediction.files['video']} ({v['frames']} frames, {v['size'][0]} x {v['size'][1]}, "
                  f"{v['steps_over_video']} of {HORIZON} steps over the video"
                  f"{', the rest over the still image' if v['steps_over_still_image'] else ''})",
                  f"rerun: open with: rerun {prediction.files['recording']}"]
    return "\n".join(lines)


@user_errors("empire predict")
def main(argv: list[str] | None = None) -> Prediction:
    args = parser().parse_args(argv)
    # FFmpeg's own complaints about an unreadable file ("moov atom not found") would come before
    # the one line that names the argument; quiet unless the user asked for its log level.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    prediction = predict(args.caption, planner=args.planner, actor=args.actor, mano_dir=args.mano_dir,
                         video=args.video, at=args.at, image=args.image,
                         fov=tuple(args.fov) if args.fov else None, intrinsics=args.intrinsics, hands=args.hands,
                         depth_model=args.depth_model, num_samples=args.num_samples, seed=args.seed, out=args.out)
    print(summary(prediction))
    return prediction
