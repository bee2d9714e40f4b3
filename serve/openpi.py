"""openpi's websocket policy protocol, without Ray or a model (docs/SERVING.md, "openpi protocol").

What `openpi_client.websocket_client_policy.WebsocketClientPolicy` (openpi-client 0.1.2) does,
and so what the ingress's websocket route answers:
- on connect the server sends one binary frame, its metadata packed with openpi's msgpack-numpy
  (`metadata(...)`); the client keeps it as `get_server_metadata()`;
- each `infer(obs)` sends one binary frame, the observation packed the same way, and waits for
  one frame: binary, the answer packed (`answer(...)`), or text, which the client raises as
  `RuntimeError("Error in inference server:\\n" + text)`.

openpi's own server sends a traceback as that text and then closes the connection. Here the
text is a JSON error, `{"error", "field", "status"}` (the HTTP route's body and status), and the
connection stays open: a robot loop that sent one bad frame goes on with the next.

The encoding is openpi's (`openpi_client/msgpack_numpy.py`): an array is the map
{b"__ndarray__": True, b"data": raw bytes, b"dtype": numpy's dtype string, b"shape"}, a numpy
scalar {b"__npgeneric__": True, b"data", b"dtype"}. It is written here rather than imported so
that the server does not depend on openpi-client (whose metadata pins numpy<2), and its reader
is stricter: only bool, integer and float dtypes, and the bytes must fill the shape exactly.
Nothing is unpickled.
"""

from __future__ import annotations

import json
import math

import msgpack
import numpy as np

from serve.api import FIELDS, Admission, ApiError, Limits, check_request, forecast_answer, pixels

# The keys of an observation: the HTTP request's fields, with the image as an array and the
# answer always arrays (no `arrays`), and openpi's `prompt` as another name for the caption.
OBSERVATION_KEYS = tuple(f for f in FIELDS if f not in ("arrays", "recording")) + ("prompt",)  # answers are msgpack: no .rrd
NUMERIC_KINDS = "biuf"  # what an observation's arrays may hold: no objects, structs, strings or complex
PROTOCOL = "openpi websocket policy (openpi-client 0.1.2: WebsocketClientPolicy); msgpack-numpy frames"
OBSERVATION_DOC = {
    "image": "uint8 array (H, W, 3), RGB, at most limits.max_image_side on a side",
    "caption": "str, what the hands are to do (or `prompt`, openpi's name for it; give one)",
    "intrinsics": "float array (3, 3), the camera matrix of this image; or",
    "fov_deg": "float array (2,), [horizontal, vertical] degrees in (0, 180); exactly one of the two",
    "hand_state": "optional {'left': {'mano': (51,)} | {'joints': (21, 3)}, 'right': ...}, metres, camera frame",
    "num_samples": "int, K (default 8)",
    "seed": "int, the sampler's noise (default 0)",
    "deadline_s": "float, seconds from arrival by which the models must have started it",
}
ANSWER_DOC = {
    "plan": "str", "plan_closed": "bool", "condition": "'plan' or 'prefix'", "num_samples": "K",
    "deployable": "int, index of the medoid sample (the one to deploy)",
    "trajectories": "{'states': float32 (K, 60, 2, 51), 'joints': float32 (K, 60, 2, 21, 3)}",
    "actions": "{'states': float32 (60, 2, 51), 'joints': float32 (60, 2, 21, 3)}: the deployable trajectory",
    "deployable_pixels": "float32 (60, 2, 21, 2), [u, v] in the resized image (NaN behind the camera)",
    "hands_given": "{'left': bool, 'right': bool}", "image_size": "[width, height] of the resized image",
    "current_joints": "float32 (2, 21, 3), the given hands (zeros for a hand not given)",
    "intrinsics": "(3, 3) the camera matrix of the resized image",
    "seconds": "per stage", "server_timing": "{'infer_ms': float} (openpi's server reports it too)",
}
UNITS = ("metres, camera frame of the observation; hand 0 = left; 12 fps over 5 s (60 steps); MANO states in "
         "docs/DATA_SCHEMA.md's layout, joints in OpenPose order; deployable_pixels in the resized image")


def _pack_default(obj):
    """openpi's msgpack_numpy.pack_array: numpy arrays and scalars as tagged maps."""
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in "VOc":
        raise ValueError(f"unsupported dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        obj = np.ascontiguousarray(obj)  # tobytes() is C order whatever the layout; the shape says so
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def pack(obj) -> bytes:
    return msgpack.packb(obj, default=_pack_default)


def _array(obj: dict):
    """openpi's unpack_array, refusing what it would not send: a dtype other than bool, integer or
    float, a shape that is not a list of sizes, bytes that do not fill the shape exactly."""
    if b"__ndarray__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        shape = obj[b"shape"]
        if not isinstance(shape, (list, tuple)) or not all(isinstance(n, int) and n >= 0 for n in shape):
            raise ValueError(f"an array's shape must be a list of sizes, got {shape!r}")
        if dtype.kind not in NUMERIC_KINDS:
            raise ValueError(f"an array of dtype {dtype} (only bool, integer and float arrays)")
        data = obj[b"data"]
        if not isinstance(data, bytes) or len(data) != math.prod(shape) * dtype.itemsize:
            raise ValueError(f"an array's data is not {math.prod(shape)} x {dtype.itemsize} bytes")
        return np.frombuffer(data, dtype).reshape(shape)
    if b"__npgeneric__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        if dtype.kind not in NUMERIC_KINDS:
            raise ValueError(f"a scalar of dtype {dtype} (only bool, integer and float)")
        return dtype.type(obj[b"data"])
    return obj


def unpack(data: bytes):
    """One frame -> the object; ApiError(400, "message") when it is not msgpack-numpy."""
    try:
        return msgpack.unpackb(data, object_hook=_array, raw=False)
    except Exception as e:  # noqa: BLE001 - msgpack's, numpy's and ours: all mean a frame not in the encoding
        raise ApiError(400, "message", f"is not openpi's msgpack-numpy encoding ({type(e).__name__}: {e})") from None


def _as_request_value(value, field: str):
    """An observation's numbers as the JSON request has them (lists and Python numbers), so that
    `check_request` checks both routes' values the same way (shape, finiteness, no booleans)."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise ApiError(422, field, f"must be a number array, got dtype {value.dtype}")
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _as_request_value(v, f"{field}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_as_request_value(v, field) for v in value]
    return value


def observation_image(value, limits: Limits) -> np.ndarray:
    """The observation's image: uint8 (H, W, 3) RGB, within the side limit -> a writable copy."""
    if not isinstance(value, np.ndarray):
        raise ApiError(422, "image", f"must be a uint8 array (H, W, 3), got {type(value).__name__}")
    if value.dtype != np.uint8:
        raise ApiError(422, "image", f"must be a uint8 array (H, W, 3), got dtype {value.dtype}")
    if value.ndim != 3 or value.shape[2] != 3 or min(value.shape[:2]) < 1:
        raise ApiError(422, "image", f"must be a uint8 array (H, W, 3), got shape {list(value.shape)}")
    if max(value.shape[:2]) > limits.max_image_side:
        raise ApiError(413, "image", f"is {value.shape[1]} x {value.shape[0]} px, more than {limits.max_image_side} "
                                     "on a side")
    return np.array(value)  # frombuffer's arrays are read-only views of the frame


def parse_observation(frame: bytes, limits: Limits, admission: Admission) -> tuple[dict, dict]:
    """One `infer` frame -> (the observation row, the options), as `serve.api.parse_forecast` does
    for an HTTP body: the same checks (`check_request`), the same errors."""
    if len(frame) > limits.max_body_bytes:
        raise ApiError(413, "message", f"is {len(frame)} bytes, more than {limits.max_body_bytes}")
    obs = unpack(frame)
    if not isinstance(obs, dict) or not all(isinstance(k, str) for k in obs):
        raise ApiError(422, "message", "must be a map of observation keys (str) to values")
    unknown = sorted(set(obs) - set(OBSERVATION_KEYS))
    if unknown:
        raise ApiError(422, unknown[0], f"is not an observation key (keys: {', '.join(OBSERVATION_KEYS)})")
    if "prompt" in obs:
        if "caption" in obs:
            raise ApiError(422, "prompt", "give one of `caption` and `prompt` (openpi's name for it)")
        obs["caption"] = obs.pop("prompt")
    request = {k: v if k == "image" else _as_request_value(v, k) for k, v in obs.items()}
    return check_request(request, limits, admission, observation_image)


def answer(row: dict, planned: dict, acted: dict, seconds: dict) -> bytes:
    """The answer frame: the HTTP answer's fields (`forecast_answer`) with the trajectories as
    float32 arrays, and the deployable one again under openpi's `actions`."""
    def as_float32(array, _how):
        return np.ascontiguousarray(array, dtype=np.float32)

    out = forecast_answer(row, planned, acted, seconds, encode=as_float32)
    best = out["deployable"]
    out["actions"] = {name: out["trajectories"][name][best] for name in ("states", "joints")}
    out["deployable_pixels"] = pixels(np.asarray(acted["joints"][best]), row["intrinsics"]).astype(np.float32)
    out["units"] = UNITS
    out["server_timing"] = {"infer_ms": 1000.0 * seconds.get("total", 0.0)}
    return pack(out)


def error(e: ApiError) -> str:
    """The text frame of an error: the client raises it; the connection stays open."""
    return json.dumps({**e.body(), "status": e.status})


def metadata(info: dict) -> bytes:
    """The frame sent on connect: what /v1/info says, the protocol, the observation keys and the answer."""
    return pack({"server": "empire", "protocol": PROTOCOL, **info, "observation": OBSERVATION_DOC,
                 "answer": ANSWER_DOC, "units": UNITS})
