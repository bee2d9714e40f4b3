"""A small client of the EMPIRE HTTP API (docs/SERVING.md), standard library only.

    python serve/client.py --url http://127.0.0.1:8000 --image frame.jpg --caption "Open the box." \
        --fov 80 50 [--num-samples 8] [--hands state.json]      # EMPIRE_API_KEY: the key, when one is set

    from serve.client import Client
    answer = Client("http://127.0.0.1:8000").forecast("frame.jpg", "Open the box.", fov_deg=(80, 50))
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import sys
import time
import urllib.error
import urllib.request
from email.message import Message
from pathlib import Path


class ServiceError(RuntimeError):
    def __init__(self, status: int, body: dict, retry_after: str | None = None):
        super().__init__(f"HTTP {status}: {body.get('field') or ''} {body.get('error') or body.get('reason') or body}"
                         + (f" (retry after {retry_after} s)" if retry_after else ""))
        self.status, self.body, self.retry_after = status, body, retry_after


def encode_image(image) -> str:
    """A path, JPEG/PNG bytes or an RGB uint8 array -> base64 text."""
    if isinstance(image, (str, Path)):
        data = Path(image).read_bytes()
    elif isinstance(image, (bytes, bytearray)):
        data = bytes(image)
    else:
        import cv2
        import numpy as np

        ok, buffer = cv2.imencode(".png", cv2.cvtColor(np.asarray(image, np.uint8), cv2.COLOR_RGB2BGR))
        if not ok:
            raise ValueError("the image array could not be encoded as PNG")
        data = buffer.tobytes()
    return base64.b64encode(data).decode()


class Client:
    def __init__(self, url: str = "http://127.0.0.1:8000", timeout: float = 300.0, api_key: str | None = None):
        """`api_key`: sent as `Authorization: Bearer <key>` (default: the environment's EMPIRE_API_KEY)."""
        self.url, self.timeout = url.rstrip("/"), timeout
        self.api_key = api_key if api_key is not None else os.environ.get("EMPIRE_API_KEY") or None
        self.last_headers: Message = Message()  # the headers of the last answer (Retry-After of a 503)

    def request(self, method: str, path: str, body: bytes | None = None,
                headers: dict | None = None) -> tuple[int, dict | str]:
        """(status, the JSON answer or its text); the answer's headers in `last_headers` (one thread)."""
        status, answer, self.last_headers = self.exchange(method, path, body, headers)
        return status, answer

    def exchange(self, method: str, path: str, body: bytes | None = None,
                 headers: dict | None = None) -> tuple[int, dict | str, Message]:
        """(status, the JSON answer or its text, the answer's headers (`.get` ignores case)); safe
        from many threads."""
        sent = {"Content-Type": "application/json"} if body is not None else {}
        if self.api_key:
            sent["Authorization"] = f"Bearer {self.api_key}"
        request = urllib.request.Request(self.url + path, data=body, method=method, headers={**sent, **(headers or {})})
        try:
            with urllib.request.urlopen(request, timeout=self.timeout) as response:
                status, raw, got = response.status, response.read(), response.headers
        except urllib.error.HTTPError as e:
            status, raw, got = e.code, e.read(), e.headers
        return status, (json.loads(raw) if got.get_content_type() == "application/json" else raw.decode()), got

    def health(self) -> tuple[int, dict]:
        """Liveness: 200 while the models load or serve, 503 when one failed to load."""
        return self.request("GET", "/healthz")

    def ready(self) -> tuple[int, dict]:
        """Readiness: 200 once both models are loaded."""
        return self.request("GET", "/healthz/ready")

    def info(self) -> dict:
        return self.request("GET", "/v1/info")[1]

    def stats(self) -> dict:
        return self.request("GET", "/v1/stats")[1]

    def wait_ready(self, timeout: float = 600.0, interval: float = 1.0) -> dict:
        """Poll /healthz/ready until 200; the last answer is in the error when it never comes."""
        deadline, last = time.monotonic() + timeout, None
        while time.monotonic() < deadline:
            try:
                status, body = self.ready()
                if status == 200:
                    return body
                last = body
            except (urllib.error.URLError, ConnectionError, TimeoutError) as e:
                last = str(e)
            time.sleep(interval)
        raise TimeoutError(f"{self.url} not ready after {timeout:.0f} s (last answer: {last})")

    def forecast_raw(self, body: dict | bytes) -> tuple[int, dict]:
        data = body if isinstance(body, bytes) else json.dumps(body).encode()
        return self.request("POST", "/v1/forecast", data)

    def forecast(self, image, caption: str, fov_deg=None, intrinsics=None, hand_state: dict | None = None,
                 num_samples: int = 8, seed: int = 0) -> dict:
        body = {"image": encode_image(image), "caption": caption, "num_samples": num_samples, "seed": seed}
        if fov_deg is not None:
            body["fov_deg"] = list(fov_deg)
        if intrinsics is not None:
            body["intrinsics"] = [list(map(float, r)) for r in intrinsics]
        if hand_state:
            body["hand_state"] = hand_state
        status, answer = self.forecast_raw(body)
        if status != 200:
            raise ServiceError(status, answer if isinstance(answer, dict) else {"error": answer},
                               self.last_headers.get("Retry-After"))
        return answer


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--image", type=Path, required=True)
    parser.add_argument("--caption", required=True)
    parser.add_argument("--fov", type=float, nargs=2, metavar=("H", "V"), help="field of view in degrees")
    parser.add_argument("--intrinsics", type=Path, help="a JSON file with the 3 x 3 camera matrix")
    parser.add_argument("--hands", type=Path, help='a JSON file: {"left": {"mano": [...]}, "right": {"joints": ...}}')
    parser.add_argument("--num-samples", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if (args.fov is None) == (args.intrinsics is None):
        parser.error("give exactly one of --fov and --intrinsics")
    try:
        answer = Client(args.url).forecast(
            args.image, args.caption, args.fov, json.loads(args.intrinsics.read_text()) if args.intrinsics else None,
            json.loads(args.hands.read_text()) if args.hands else None, args.num_samples, args.seed)
    except (ServiceError, OSError) as e:
        print(f"serve/client.py: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"plan: {answer['plan'] or '(none: caption-only model)'}")
    print(f"{answer['num_samples']} trajectories, deployable sample {answer['deployable']}; seconds: "
          + ", ".join(f"{k} {v:.3f}" for k, v in answer["seconds"].items()))
    return answer


if __name__ == "__main__":
    main()
