"""The HTTP API's requests and answers, without Ray or a model (docs/SERVING.md).

`parse_forecast(body, limits, admission)` checks a `POST /v1/forecast` body before any model
runs and turns it into an observation row of `empire.inference` (the same row format the
evaluation scores); every problem is an `ApiError` with an HTTP status, the field it names and
the reason; its field checks are `check_request`, which the openpi websocket's observations
(`serve.openpi`) go through too. `forecast_answer(...)` shapes the models' output as the JSON
answer. Nothing here unpickles: the body is JSON, the image base64 JPEG or PNG decoded by OpenCV.

The same request and answer as typed models for the OpenAPI schema (`request_model(limits,
admission)`, `ForecastAnswer`, `ErrorBody`, ...): they describe, `parse_forecast` checks (the
body is read only up to the byte limit and its errors keep their codes), and a test runs
schemathesis against the served schema to keep the two in step.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from dataclasses import dataclass

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

HANDS = ("left", "right")  # hand 0 = left, as everywhere in EMPIRE
FIELDS = ("image", "caption", "intrinsics", "fov_deg", "hand_state", "num_samples", "seed", "arrays", "deadline_s",
          "recording")
ARRAYS = ("lists", "base64")  # how the answer's trajectories are written
RECORDING_FILE = "forecast.rrd"  # the name `recording: true`'s .rrd is offered under (empire predict's too)
MIN_DEADLINE_S = 1.0  # the shortest deadline a client may ask for (the config's may be shorter)
# A 32 x 24 PNG, the image of the schema's example request.
EXAMPLE_IMAGE = ("iVBORw0KGgoAAAANSUhEUgAAACAAAAAYCAIAAAAUMWhjAAAAN0lEQVRIx2OMiopioCVgYqAxGLVg1ALKAQt+6Ty5cwSNmPTIa"
                 "DQORi0Y1vkAfxofjYNRC4aJBQDsFAXouwI58AAAAABJRU5ErkJggg==")


@dataclass(frozen=True)
class Limits:
    max_body_bytes: int = 16 * 2**20
    max_image_side: int = 4096
    max_caption_chars: int = 2000
    max_samples: int = 32
    observation_width: int = 640  # the dataset's observation width: images are resized to it


@dataclass(frozen=True)
class Admission:
    """What the ingress admits (docs/SERVING.md, "Admission control")."""
    deadline_s: float = 20.0  # a request whose planner or actor has not started by then is dropped (503)
    retry_after_s: float = 1.0  # the Retry-After of every 503
    max_forecasts: int = 16  # forecasts in flight per ingress replica; one more gets 503 before its body is read
    # openpi websocket connections open per ingress replica (serve.openpi): each holds one of the
    # replica's max_ongoing_requests for as long as it is open, so they are bounded too.
    max_connections: int = 8

    def __post_init__(self):
        for name in ("deadline_s", "retry_after_s", "max_forecasts", "max_connections"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or \
                    value < (0 if name == "retry_after_s" else 1e-9):
                raise ValueError(f"serve config: args.admission.{name} must be a positive number, got {value!r}")
        for name in ("max_forecasts", "max_connections"):
            if not isinstance(getattr(self, name), int):
                raise ValueError(f"serve config: args.admission.{name} must be an integer, got {getattr(self, name)!r}")

    @property
    def min_deadline_s(self) -> float:
        return min(MIN_DEADLINE_S, self.deadline_s)

    @property
    def retry_after(self) -> str:
        """The Retry-After header's value: whole seconds, rounded up."""
        return str(max(0, math.ceil(self.retry_after_s)))


def observation_width(planner_bundle) -> int:
    """The observation width the planner was trained on (its run's data.observation_width)."""
    from empire.storage import local_copy

    meta = json.loads((local_copy(planner_bundle) / "planner.json").read_text())
    return int(meta.get("config", {}).get("data", {}).get("observation_width", Limits.observation_width))


class ApiError(ValueError):
    def __init__(self, status: int, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.status, self.field, self.reason = status, field, reason

    def body(self) -> dict:
        return {"error": self.reason, "field": self.field}


def _only_numbers(value) -> bool:
    """Nested JSON lists whose leaves are numbers (not booleans, strings or null), as the schema says."""
    if isinstance(value, list):
        return all(_only_numbers(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _numbers(value, shape: tuple[int, ...], field: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ApiError(422, field, f"must be numbers of shape {list(shape)}") from None
    if array.shape != shape:
        raise ApiError(422, field, f"must have shape {list(shape)}, got {list(array.shape)}")
    if not np.isfinite(array).all():
        raise ApiError(422, field, "must be finite numbers (no NaN or infinity)")
    if not _only_numbers(value):
        raise ApiError(422, field, f"must be numbers of shape {list(shape)} (no strings, booleans or null)")
    return array


def header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's frame header; None when it is neither."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # a start-of-frame header
            return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
        i += 2 + length
    return None


def decode_image(text, limits: Limits) -> np.ndarray:
    """base64 JPEG or PNG (a `data:` URL prefix allowed) -> RGB uint8 (H, W, 3)."""
    import cv2

    if not isinstance(text, str) or not text:
        raise ApiError(422, "image", "must be a base64 JPEG or PNG string")
    if text.startswith("data:"):
        text = text.split(",", 1)[-1]
    try:
        data = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise ApiError(422, "image", "is not valid base64") from None
    size = header_size(data)
    if size is None:
        raise ApiError(422, "image", "is not a JPEG or PNG")
    if max(size) > limits.max_image_side:  # refused from the header, before decoding a pixel
        raise ApiError(413, "image", f"is {size[0]} x {size[1]} px, more than {limits.max_image_side} on a side")
    encoded = np.frombuffer(data, np.uint8)
    bgr = cv2.imdecode(encoded, cv2.IMREAD_COLOR)
    if bgr is None or bgr.shape[1::-1] != size:
        raise ApiError(422, "image", "is not a decodable JPEG or PNG")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def parse_hand_state(value) -> tuple[dict, np.ndarray]:
    """{"left": {"mano": [51]} | {"joints": [[x, y, z] x 21]}, "right": ...}, either hand may be
    absent -> ({"state": (2, 51)} or {"state_joints": (2, 21, 3)}, valid (2,))."""
    value = {} if value is None else value
    if not isinstance(value, dict):
        raise ApiError(422, "hand_state", "must be an object with optional `left` and `right`")
    unknown = sorted(set(value) - set(HANDS))
    if unknown:
        raise ApiError(422, f"hand_state.{unknown[0]}", "is not a hand (use `left` and `right`)")
    valid = np.zeros(2, bool)
    state, joints = np.zeros((2, 51)), np.zeros((2, 21, 3))
    kinds = set()
    for h, side in enumerate(HANDS):
        hand = value.get(side)
        if hand is None:
            continue
        where = f"hand_state.{side}"
        if not isinstance(hand, dict) or len(hand) != 1 or next(iter(hand)) not in ("mano", "joints"):
            raise ApiError(422, where, "must be {\"mano\": [51 numbers]} or {\"joints\": [21 x [x, y, z]]}")
        kind = next(iter(hand))
        kinds.add(kind)
        if kind == "mano":
            state[h] = _numbers(hand["mano"], (51,), f"{where}.mano")
        else:
            joints[h] = _numbers(hand["joints"], (21, 3), f"{where}.joints")
        valid[h] = True
    if len(kinds) > 1:
        raise ApiError(422, "hand_state", "give both hands the same way (both `mano` or both `joints`)")
    return ({"state_joints": joints} if kinds == {"joints"} else {"state": state}), valid


def parse_forecast(body: bytes, limits: Limits, admission: Admission | None = None) -> tuple[dict, dict]:
    """A request body -> (the observation row, the options {num_samples, seed, arrays, deadline_s})."""
    admission = admission or Admission()
    if len(body) > limits.max_body_bytes:
        raise ApiError(413, "body", f"is {len(body)} bytes, more than {limits.max_body_bytes}")
    try:
        request = json.loads(body)  # NaN / Infinity parse, and each field's check names them
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as e:
        raise ApiError(400, "body", f"is not JSON ({e})") from None
    if not isinstance(request, dict):
        raise ApiError(422, "body", "must be a JSON object")
    unknown = sorted(set(request) - set(FIELDS))
    if unknown:
        raise ApiError(422, unknown[0], f"is not a field of /v1/forecast (fields: {', '.join(FIELDS)})")
    return check_request(request, limits, admission, decode_image)


def check_request(request: dict, limits: Limits, admission: Admission, image) -> tuple[dict, dict]:
    """A request's fields -> (the observation row, the options): the checks both routes share
    (the HTTP body and the openpi observation, `serve.openpi`); `image(value, limits)` turns the
    `image` field into RGB uint8 (H, W, 3) (base64 JPEG/PNG here, an array over openpi)."""
    for required in ("image", "caption"):
        if required not in request:
            raise ApiError(422, required, "is required")
    caption = request["caption"]
    if not isinstance(caption, str) or not caption.strip():
        raise ApiError(422, "caption", "must be a non-empty string")
    if len(caption) > limits.max_caption_chars:
        raise ApiError(422, "caption", f"is longer than {limits.max_caption_chars} characters")
    k = request.get("num_samples", 8)
    if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= limits.max_samples:
        raise ApiError(422, "num_samples", f"must be an integer from 1 to {limits.max_samples}")
    seed = request.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**31:
        raise ApiError(422, "seed", "must be an integer from 0 to 2^31 - 1")
    arrays = request.get("arrays", "lists")
    if arrays not in ARRAYS:
        raise ApiError(422, "arrays", f"must be one of {list(ARRAYS)}")
    recording = request.get("recording", False)
    if not isinstance(recording, bool):
        raise ApiError(422, "recording", "must be true or false")
    deadline = request.get("deadline_s", admission.deadline_s)
    low, high = admission.min_deadline_s, admission.deadline_s
    if isinstance(deadline, bool) or not isinstance(deadline, (int, float)) or not low <= deadline <= high:
        raise ApiError(422, "deadline_s", f"must be a number of seconds from {low:g} to {high:g}")
    if ("intrinsics" in request) == ("fov_deg" in request):
        raise ApiError(422, "intrinsics", "give exactly one of `intrinsics` (3 x 3) and `fov_deg` ([horizontal, vertical])")
    import cv2

    hands, valid = parse_hand_state(request.get("hand_state"))
    rgb = image(request["image"], limits)
    height, width = rgb.shape[:2]
    if "intrinsics" in request:
        k3 = _numbers(request["intrinsics"], (3, 3), "intrinsics")
        if k3[0, 0] <= 0 or k3[1, 1] <= 0:
            raise ApiError(422, "intrinsics", "needs positive focal lengths fx = [0][0] and fy = [1][1]")
        fov = (2 * math.atan(width / (2 * k3[0, 0])), 2 * math.atan(height / (2 * k3[1, 1])))
    else:
        fov_deg = _numbers(request["fov_deg"], (2,), "fov_deg")
        if not ((0 < fov_deg) & (fov_deg < 180)).all():
            raise ApiError(422, "fov_deg", "must be two angles between 0 and 180 degrees")
        fov = tuple(math.radians(float(a)) for a in fov_deg)
        k3 = np.array([[width / (2 * math.tan(fov[0] / 2)), 0, width / 2],
                       [0, height / (2 * math.tan(fov[1] / 2)), height / 2], [0, 0, 1]])
    # The dataset's observation: resized to observation_width, aspect kept, intrinsics scaled.
    scale = limits.observation_width / width
    size = (limits.observation_width, max(1, int(round(height * scale))))
    if size[0] != width:
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        k3 = k3.copy()
        k3[:2] *= np.array([[size[0] / width], [size[1] / height]])
    row = {"window_id": "request", "image_jpeg": np.ascontiguousarray(rgb), "fov": np.array(fov, np.float32),
           "caption": caption, "intrinsics": k3, "state_valid": valid, **hands}
    return row, {"num_samples": k, "seed": seed, "arrays": arrays, "deadline_s": float(deadline), "recording": recording}


def pixels(joints: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame points -> (..., 2) pixel [u, v] (0.1 px), NaN for points not in front of the camera."""
    z = joints[..., 2]
    uv = np.einsum("ij,...j->...i", np.asarray(intrinsics)[:2, :3], joints) / np.where(z > 1e-6, z, 1.0)[..., None]
    return np.where((z > 1e-6)[..., None], np.round(uv, 1), np.nan)


def project(joints: np.ndarray, intrinsics: np.ndarray) -> list:
    """(..., 3) camera-frame points -> pixel [u, v] lists, None for points not in front of the camera."""
    return json.loads(json.dumps(pixels(joints, intrinsics).tolist()).replace("NaN", "null"))


def encode_array(array: np.ndarray, arrays: str = "lists"):
    """`lists`: nested JSON lists (5 decimals); `base64`: {"dtype": "float32", "shape", "base64"}
    of the little-endian bytes (a fifth of the encoding time and half the size)."""
    if arrays == "base64":
        data = np.ascontiguousarray(array, dtype="<f4")
        return {"dtype": "float32", "shape": list(data.shape), "base64": base64.b64encode(data.tobytes()).decode()}
    return np.round(array, 5).tolist()


def answer_json(row: dict, plan: dict, acted: dict, seconds: dict, arrays: str = "lists",
                recording: bytes | None = None) -> bytes:
    """The JSON answer of /v1/forecast as bytes, by orjson, which writes the trajectories' numpy
    arrays directly: K = 32 as lists in some 25 ms where `json.dumps` of the nested lists takes
    most of a second, holding the ingress's interpreter (and its health probes) all along."""
    import orjson

    def direct(array: np.ndarray, how: str):
        return encode_array(array, how) if how == "base64" else np.ascontiguousarray(np.round(array, 5))

    answer = forecast_answer(row, plan, acted, seconds, arrays, encode=direct)
    if recording is not None:
        answer["recording"] = {"file_name": RECORDING_FILE, "media_type": "application/octet-stream",
                               "base64": base64.b64encode(recording).decode()}
    return orjson.dumps(answer, option=orjson.OPT_SERIALIZE_NUMPY)


def recording_bytes(row: dict, plan: dict, acted: dict) -> bytes:
    """`recording: true`'s `.rrd` (docs/RERUN.md): the answer's K samples, the deployable one and
    the given hands over the resized observation, as `empire predict` writes forecast.rrd."""
    import tempfile
    from pathlib import Path

    from empire.predict_outputs import forecast_recording

    with tempfile.TemporaryDirectory(prefix="empire-rrd-") as folder:
        path = forecast_recording(Path(folder) / RECORDING_FILE, "request", row, plan["plan"],
                                  int(acted["deployable"]), acted["joints"], acted["current_joints"],
                                  np.asarray(row["state_valid"], bool))
        return path.read_bytes()


def decode_array(value) -> np.ndarray:
    """The inverse of `encode_array` (either form)."""
    if isinstance(value, dict):
        return np.frombuffer(base64.b64decode(value["base64"]), "<f4").reshape(value["shape"])
    return np.asarray(value, np.float64)


def forecast_answer(row: dict, plan: dict, acted: dict, seconds: dict, arrays: str = "lists",
                    encode=encode_array) -> dict:
    """The JSON answer of /v1/forecast (`encode(array, arrays)` writes each trajectory array)."""
    k = acted["joints"].shape[0]
    best = int(acted["deployable"])
    return {
        "plan": plan["plan"], "plan_closed": bool(plan["closed"]), "condition": plan["condition"],
        "num_samples": k, "deployable": best,
        "hands_given": {side: bool(v) for side, v in zip(HANDS, row["state_valid"])},
        "trajectories": {"states": encode(acted["states"], arrays), "joints": encode(acted["joints"], arrays)},
        "deployable_pixels": project(acted["joints"][best], row["intrinsics"]),
        "current_joints": encode(acted["current_joints"], arrays),
        "image_size": [int(row["image_jpeg"].shape[1]), int(row["image_jpeg"].shape[0])],
        "intrinsics": np.round(np.asarray(row["intrinsics"], np.float64), 6).tolist(),
        "seconds": {name: round(float(v), 6) for name, v in seconds.items()},
        "units": "metres, camera frame of the observation; hand 0 = left; trajectories (K, 60, 2, 51) MANO "
                 "states and (K, 60, 2, 21, 3) joints at 12 fps; current_joints (2, 21, 3) the given hands (zeros for a "
                 "hand not given: hands_given); deployable_pixels (60, 2, 21, [u, v]) of the deployable sample in "
                 "the resized image (image_size, whose 3 x 3 camera matrix is intrinsics); with arrays=base64 each "
                 "trajectory array is {dtype, shape, base64} of little-endian float32",
    }


# --- The API as typed models, for the OpenAPI schema (served at /openapi.json, drawn by /docs) ---

Floats3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class _Closed(BaseModel):
    model_config = ConfigDict(extra="forbid")


class HandMano(_Closed):
    """A hand as a MANO state (docs/DATA_SCHEMA.md's layout)."""
    mano: list[float] = Field(min_length=51, max_length=51, description="51 numbers: the MANO state of the hand")


class HandJoints(_Closed):
    """A hand as 21 joints, fitted to MANO by the actor's `hands` settings."""
    joints: list[Floats3] = Field(min_length=21, max_length=21,
                                  description="21 x [x, y, z]: joints in metres in the camera frame, OpenPose order")


class HandState(_Closed):
    """The current hands; either may be absent (or null). Give both the same way (both `mano` or both `joints`)."""
    left: HandMano | HandJoints | None = None
    right: HandMano | HandJoints | None = None


def request_model(limits: Limits, admission: Admission) -> type[BaseModel]:
    """The body of POST /v1/forecast with this service's limits as its ranges."""

    class ForecastRequest(_Closed):
        """One observation and what to sample for it. Give exactly one of `intrinsics` and `fov_deg`."""
        model_config = ConfigDict(extra="forbid", json_schema_extra={
            "oneOf": [{"required": ["intrinsics"]}, {"required": ["fov_deg"]}],
            "examples": [{"image": EXAMPLE_IMAGE, "caption": "Open the box.", "fov_deg": [80.0, 50.0],
                          "num_samples": 2, "seed": 0, "arrays": "base64"}]})

        image: str = Field(min_length=1, examples=[EXAMPLE_IMAGE], description=(
            f"base64 JPEG or PNG (a `data:` URL prefix is allowed), at most {limits.max_image_side} px on a side "
            f"(judged from its header before decoding); the whole body is at most {limits.max_body_bytes} bytes"))
        caption: str = Field(min_length=1, max_length=limits.max_caption_chars, pattern=r"\S",
                             examples=["Open the box."], description="what the hands are to do (not only whitespace)")
        intrinsics: list[Floats3] = Field(None, min_length=3, max_length=3,
                                          examples=[[[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]],
                                          description="the 3 x 3 camera matrix of this image (positive fx, fy)")
        fov_deg: list[Annotated[float, Field(gt=0, lt=180)]] = Field(
            None, min_length=2, max_length=2, examples=[[80.0, 50.0]],
            description="the camera's field of view, [horizontal, vertical] degrees, each in (0, 180)")
        hand_state: HandState | None = Field(None, description="the current hands (absent: none given)")
        num_samples: int = Field(8, ge=1, le=limits.max_samples, description="K, the trajectories sampled")
        seed: int = Field(0, ge=0, le=2**31 - 1, description="the sampler's noise: the same seed, the same answer")
        arrays: Literal["lists", "base64"] = Field(
            "lists", description="how the trajectories are written: nested lists, or {dtype, shape, base64}")
        deadline_s: float = Field(admission.deadline_s, ge=admission.min_deadline_s, le=admission.deadline_s,
                                  description="seconds from arrival by which the planner and the actor must have "
                                              "started the request, or it is dropped with 503 (at most the "
                                              "service's admission.deadline_s)")
        recording: bool = Field(False, description="also answer the forecast as a Rerun recording (`recording`: "
                                                   "the .rrd's bytes in base64; docs/RERUN.md)")

    return ForecastRequest


def request_schema(limits: Limits, admission: Admission) -> tuple[dict, dict]:
    """(ForecastRequest's JSON schema, the schemas it refers to), refs under #/components/schemas/."""
    schema = request_model(limits, admission).model_json_schema(ref_template="#/components/schemas/{model}")
    defs = schema.pop("$defs", {})
    for part in (schema, *defs.values()):  # an optional field that may not be null has no default to show
        for prop in part.get("properties", {}).values():
            if prop.get("default", 0) is None and "anyOf" not in prop:
                del prop["default"]
    return schema, defs


class Base64Array(BaseModel):
    """A float32 array: little-endian bytes in base64 (`serve.api.decode_array` reads it)."""
    dtype: Literal["float32"]
    shape: list[int]
    base64: str


class Trajectories(BaseModel):
    states: list[list[list[list[float]]]] | Base64Array = Field(
        description="(K, 60, 2, 51) MANO states, metres, camera frame, 12 fps; hand 0 = left")
    joints: list[list[list[list[list[float]]]]] | Base64Array = Field(
        description="(K, 60, 2, 21, 3) MANO joints in metres in the observation's camera frame")


class HandsGiven(BaseModel):
    left: bool
    right: bool


class Recording(BaseModel):
    """The forecast as a Rerun recording (open the file with `rerun forecast.rrd`)."""
    file_name: Literal["forecast.rrd"]
    media_type: Literal["application/octet-stream"]
    base64: str


class ForecastAnswer(BaseModel):
    """The plan and K trajectories of both hands for the next 5 s."""
    plan: str | None = Field(description="the plan the planner decoded (empty for the caption-only baseline)")
    plan_closed: bool = Field(description="whether the plan ended with its closing token")
    condition: Literal["plan", "prefix"] = Field(description="what the actor was conditioned on")
    num_samples: int = Field(ge=1, description="K")
    deployable: int = Field(ge=0, description="the index of the medoid sample, the one to deploy")
    hands_given: HandsGiven
    trajectories: Trajectories
    deployable_pixels: list[list[list[list[float | None]]]] = Field(
        description="(60, 2, 21, [u, v]) the deployable sample's joints in pixels of the resized image "
                    "(null behind the camera)")
    current_joints: list[list[list[float]]] | Base64Array = Field(
        description="(2, 21, 3) the current hands as given (fitted to MANO), zeros for a hand not given")
    image_size: list[int] = Field(min_length=2, max_length=2, description="[width, height] of the resized image")
    intrinsics: list[list[float]] = Field(min_length=3, max_length=3,
                                          description="the 3 x 3 camera matrix of the resized image (deployable_pixels')")
    recording: Recording | None = Field(None, description="with `recording: true`: the forecast's .rrd")
    seconds: dict[str, float] = Field(description="validate, depth, plan, actor, total (batched stages: the "
                                                  "batch's time divided among its requests)")
    units: str


class ErrorBody(BaseModel):
    """An error: the reason and the field it names (null when it is no field's)."""
    error: str
    field: str | None


class Health(BaseModel):
    status: Literal["ok", "loading", "failed"]
    reason: str | None = Field(None, description="why not ok")


class ModelState(BaseModel):
    """One deployment's model: its state and, once loaded, names and fingerprints (never paths)."""
    model_config = ConfigDict(extra="allow")
    name: str
    state: Literal["loading", "ready", "failed"]


class Info(BaseModel):
    model_config = ConfigDict(extra="allow")
    models: list[ModelState]
    limits: dict[str, Any]
    admission: dict[str, Any]
    bundles: dict[str, dict[str, Any]] = Field(description="each bundle by name and fingerprint")
    key_required: bool


class Stats(BaseModel):
    """Counters of the ingress and of one replica of each deployment (docs/SERVING.md)."""
    model_config = ConfigDict(extra="allow")
    ingress: dict[str, Any]
    planner: dict[str, Any]
    actor: dict[str, Any]
