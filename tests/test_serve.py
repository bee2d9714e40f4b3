"""Ray Serve for real: `serve run` on a generated config (a local Ray in its own process), called
over HTTP with good and malformed requests; the answer equals PlanThenAct's for the same input
and seed; the page is driven in headless Chromium and screenshotted; then the service stops."""

import base64
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import REPO

sys.path.insert(0, str(REPO))
from serve.api import Limits, observation_width, parse_forecast  # noqa: E402
from serve.local import LocalService, free_port  # noqa: E402

def _observation(dataset: Path) -> dict:
    from empire.data.schema import load_windows

    return next(iter(load_windows(dataset, columns=["window_id", "image_jpeg", "intrinsics",
                                                                  "caption", "states", "joints", "valid"])))


@pytest.fixture(scope="module")
def service(tmp_path_factory, planner_bundle, actor_bundle, mano_dir, depth_model):
    """`serve run` of serve/config.yaml on the test's bundles (serve.local.LocalService)."""
    folder = tmp_path_factory.mktemp("serve")
    service = LocalService({"planner": planner_bundle, "actor": actor_bundle, "mano_dir": mano_dir,
                            "depth_model": depth_model, "limits": {"max_body_bytes": 2 * 2**20,
                                                                   "max_image_side": 2048}}, folder)
    try:
        with service as client:
            yield client
    finally:
        print(service.log.read_text()[-3000:])


def _body(window: dict, **extra) -> dict:
    return {"image": base64.b64encode(window["image_jpeg"]).decode(), "caption": window["caption"],
            "intrinsics": np.asarray(window["intrinsics"]).tolist(), "num_samples": 4, "seed": 7, **extra}


def test_health_and_info_name_the_models(service, planner_bundle):
    from empire.models.bundle import planner_fingerprint

    status, body = service.health()
    assert status == 200 and body == {"status": "ok"}
    info = service.info()
    planner = next(m for m in info["models"] if m["name"] == "planner")
    assert planner["planner_fingerprint"] == planner_fingerprint(planner_bundle) and planner["condition"] == "plan"
    assert info["limits"]["max_body_bytes"] == 2 * 2**20
    _docs_work_offline(service.url)


def _docs_work_offline(url: str) -> None:
    """/docs and /redoc name no URL outside the server (FastAPI's own load from a CDN) and
    every script, style and icon they name, and the OpenAPI schema, load from it."""
    import re
    import urllib.request

    def get(path: str) -> tuple[int, bytes]:
        with urllib.request.urlopen(url + path, timeout=60) as r:
            return r.status, r.read()

    for page in ("/docs", "/redoc"):
        status, html = get(page)
        assert status == 200, page
        html = html.decode()
        assert not [u for u in re.findall(r"https?://[^\s'\"<>]+", html) if not u.startswith(url)], html
        assets = [a or b for a, b in re.findall(r"""(?:src|href|spec-url)="(/[^"]+)"|url: '(/[^']+)'""", html)]
        assert len(assets) >= 2 and "/openapi.json" in assets, (page, assets)
        for asset in assets:
            status, body = get(asset)
            assert status == 200 and body, asset
    assert "/v1/forecast" in json.loads(get("/openapi.json")[1])["paths"]


def test_a_forecast_equals_the_inference_objects_for_the_same_input_and_seed(service, annotated_dataset, planner_bundle,
                                                                            actor_bundle, mano_dir, depth_model):
    from empire.inference import PlanThenAct

    window = _observation(annotated_dataset)
    hands = {"left": {"mano": np.asarray(window["states"][0][0]).tolist()},
             "right": {"mano": np.asarray(window["states"][0][1]).tolist()}}
    body = _body(window, hand_state=hands)
    status, answer = service.forecast_raw(body)
    assert status == 200, answer
    joints = np.asarray(answer["trajectories"]["joints"])
    assert joints.shape == (4, 60, 2, 21, 3) and np.asarray(answer["trajectories"]["states"]).shape == (4, 60, 2, 51)
    assert 0 <= answer["deployable"] < 4 and set(answer["seconds"]) >= {"depth", "plan", "actor", "total"}
    assert np.asarray(answer["deployable_pixels"], dtype=float).shape == (60, 2, 21, 2)
    # The same request through the inference object, in this process.
    limits = Limits(max_body_bytes=2 * 2**20, observation_width=observation_width(planner_bundle))
    row, options = parse_forecast(json.dumps(body).encode(), limits)
    model = PlanThenAct.load(planner_bundle, actor_bundle, mano_dir, depth_model=str(depth_model))
    forecast = model([row], k=options["num_samples"], seeds=[options["seed"]])
    assert answer["plan"] == forecast.plans[0]
    np.testing.assert_allclose(joints, forecast.joints[0], atol=1e-4)
    assert answer["deployable"] == int(forecast.deployable[0])
    # Another seed, another answer; the same seed again, the same answer.
    assert not np.allclose(np.asarray(service.forecast_raw({**body, "seed": 8})[1]["trajectories"]["joints"]), joints)
    np.testing.assert_allclose(np.asarray(service.forecast_raw(body)[1]["trajectories"]["joints"]), joints, atol=1e-6)


def test_hands_given_as_joints_are_fitted_and_a_hand_may_be_missing(service, annotated_dataset):
    window = _observation(annotated_dataset)
    body = _body(window, hand_state={"right": {"joints": np.asarray(window["joints"][0][1]).tolist()}})
    status, answer = service.forecast_raw(body)
    assert status == 200, answer
    assert answer["hands_given"] == {"left": False, "right": True}
    assert np.isfinite(np.asarray(answer["trajectories"]["joints"])).all()
    # No hands at all (a person with an image and a caption), the camera as a field of view.
    no_hands = {k: v for k, v in _body(window, fov_deg=[80.0, 50.0]).items() if k != "intrinsics"}
    status, answer = service.forecast_raw(no_hands)
    assert status == 200, answer
    assert answer["hands_given"] == {"left": False, "right": False}


def _png(width: int, height: int) -> str:
    ok, data = cv2.imencode(".png", np.zeros((height, width, 3), np.uint8))
    return base64.b64encode(data.tobytes()).decode()


def test_malformed_requests_get_a_4xx_naming_the_field_and_the_service_keeps_answering(service, annotated_dataset):
    window = _observation(annotated_dataset)
    good = _body(window)
    nan_hand = json.dumps({**good, "hand_state": {"left": {"mano": [0.0] * 50 + [float("nan")]}}}).encode()
    cases = [
        (b"{not json", 400, "body"),
        (json.dumps([1, 2]).encode(), 422, "body"),
        (json.dumps({k: v for k, v in good.items() if k != "caption"}).encode(), 422, "caption"),
        (json.dumps({**good, "colour": "red"}).encode(), 422, "colour"),
        (json.dumps({**good, "image": "%%% not base64 %%%"}).encode(), 422, "image"),
        (json.dumps({**good, "image": base64.b64encode(b"GIF89a....").decode()}).encode(), 422, "image"),
        (json.dumps({**good, "image": _png(4000, 8)}).encode(), 413, "image"),
        (json.dumps({**good, "intrinsics": [[1, 0], [0, 1]]}).encode(), 422, "intrinsics"),
        (json.dumps({k: v for k, v in good.items() if k != "intrinsics"}).encode(), 422, "intrinsics"),
        (json.dumps({k: v for k, v in good.items() if k != "intrinsics"} | {"fov_deg": [200, 50]}).encode(), 422,
         "fov_deg"),
        (nan_hand, 422, "hand_state.left.mano"),
        (json.dumps({**good, "hand_state": {"left": {"joints": [[0, 0, 1e999]] * 21}}}).encode(), 422,
         "hand_state.left.joints"),
        (json.dumps({**good, "hand_state": {"middle": {"mano": [0] * 51}}}).encode(), 422, "hand_state.middle"),
        (json.dumps({**good, "num_samples": 0}).encode(), 422, "num_samples"),
        (json.dumps({**good, "num_samples": 1000}).encode(), 422, "num_samples"),
        (json.dumps({**good, "caption": "x" * 3000}).encode(), 422, "caption"),
        (json.dumps({**good, "image": "A" * (3 * 2**20)}).encode(), 413, "body"),
    ]
    for body, status, field in cases:
        got, answer = service.forecast_raw(body)
        assert (got, answer.get("field")) == (status, field), (field, got, answer)
        assert answer["error"]
    assert service.health()[0] == 200
    assert service.forecast_raw(good)[0] == 200


def _chromium() -> str:
    for name in ("chromium-headless-shell", "chromium", "chromium-browser"):
        if shutil.which(name):
            return shutil.which(name)
    raise AssertionError("no headless Chromium: `make test` installs Debian's chromium-headless-shell "
                         "(apt-get install chromium-headless-shell)")


def _devtools(port: int, timeout: float = 30.0) -> str:
    import urllib.request

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                pages = [p for p in json.loads(r.read()) if p.get("type") == "page"]
            if pages:
                return pages[0]["webSocketDebuggerUrl"]
        except OSError:
            pass
        time.sleep(0.3)
    raise TimeoutError("Chromium's DevTools endpoint did not come up")


def test_the_page_draws_a_forecast_in_a_real_browser(service, annotated_dataset, tmp_path):
    """Headless Chromium opens GET /, a script puts an image in the form and submits it as a
    person would; the plan appears and the hands are drawn (blue left, red right)."""
    from websockets.sync.client import connect

    window = _observation(annotated_dataset)
    port = free_port()
    browser = subprocess.Popen([_chromium(), "--headless", "--no-sandbox", "--disable-gpu",
                                f"--remote-debugging-port={port}", f"--user-data-dir={tmp_path / 'profile'}",
                                "--window-size=1000,1400", "about:blank"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        with connect(_devtools(port), max_size=2**26) as ws:
            counter = iter(range(1, 10**6))

            def call(method, **params):
                n = next(counter)
                ws.send(json.dumps({"id": n, "method": method, "params": params}))
                while True:
                    message = json.loads(ws.recv(timeout=120))
                    if message.get("id") == n:
                        assert "error" not in message, message
                        return message.get("result", {})

            def evaluate(expression):
                return call("Runtime.evaluate", expression=expression, awaitPromise=True,
                            returnByValue=True)["result"].get("value")

            call("Page.enable")
            call("Page.navigate", url=f"{service.url}/")
            deadline = time.monotonic() + 60
            while evaluate("document.readyState") != "complete" and time.monotonic() < deadline:
                time.sleep(0.2)
            assert evaluate("document.title") == "EMPIRE: plan, then act"
            data_url = "data:image/jpeg;base64," + base64.b64encode(window["image_jpeg"]).decode()
            # What the file input does for a person: a File in the input, its change event.
            evaluate(f"""(async () => {{
                const blob = await (await fetch({json.dumps(data_url)})).blob();
                const input = document.getElementById('image');
                const transfer = new DataTransfer();
                transfer.items.add(new File([blob], 'frame.jpg', {{type: 'image/jpeg'}}));
                input.files = transfer.files;
                input.dispatchEvent(new Event('change'));
                await new Promise(r => setTimeout(r, 500));
                document.getElementById('caption').value = {json.dumps(window['caption'])};
                document.getElementById('go').click();
                return true; }})()""")
            deadline = time.monotonic() + 120
            while evaluate("document.body.dataset.done || ''") != "1" and time.monotonic() < deadline:
                time.sleep(0.3)
            assert evaluate("document.getElementById('error').textContent") == ""
            plan = evaluate("document.getElementById('plan').textContent")
            shot = call("Page.captureScreenshot", format="png", captureBeyondViewport=True)
            canvas = evaluate("document.getElementById('canvas').toDataURL('image/png')")
    finally:  # the wrapper script and the browser it starts: the whole group
        os.killpg(browser.pid, signal.SIGTERM)
        browser.wait(timeout=30)
    screenshot = tmp_path / "page.png"
    screenshot.write_bytes(base64.b64decode(shot["data"]))
    saved = os.environ.get("EMPIRE_SCREENSHOT_DIR")
    if saved:
        shutil.copy(screenshot, Path(saved) / "serve_page.png")
    assert cv2.imread(str(screenshot)) is not None
    drawn = cv2.imdecode(np.frombuffer(base64.b64decode(canvas.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    blue = (drawn[..., 0] > 200) & (drawn[..., 2] < 80) & (drawn[..., 1] < 140)
    red = (drawn[..., 2] > 200) & (drawn[..., 0] < 80) & (drawn[..., 1] < 80)
    assert blue.sum() > 20 and red.sum() > 20, (blue.sum(), red.sum())
    assert plan and plan != "forecasting ..."
