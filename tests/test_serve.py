"""Ray Serve for real: `serve run` on a generated config (a local Ray in its own process), called
over HTTP with good and malformed requests; the answer equals PlanThenAct's for the same input
and seed; the page is driven in headless Chromium and screenshotted; schemathesis fuzzes the
served OpenAPI schema; the real openpi-client drives the openpi websocket (its answer equals
PlanThenAct's too); a flood of clients is shed with 503 while the health probes answer within
a second; then the service stops. One more app, with a key and tiny queues, shows the key on
every route (the openpi websocket's too), the Serve queue bound and a deadline that passed
(class TestGuarded)."""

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
import yaml

from conftest import REPO
from serve.api import FIELDS, Admission, Limits, observation_width, parse_forecast, request_model
from serve.local import LocalService, free_port

KEY = "test-key-0123456789"

def _observation(dataset: Path) -> dict:
    from empire.data.schema import load_windows

    return next(iter(load_windows(dataset, columns=["window_id", "image_jpeg", "intrinsics",
                                                                  "caption", "states", "joints", "valid"])))


@pytest.fixture(scope="module")
def service(tmp_path_factory, ray_session, planner_bundle, actor_bundle, mano_dir, depth_model):
    """`serve run` of serve/config.yaml on the test's bundles (serve.local.LocalService), deployed
    to the session's cluster as to a user's (`guarded` starts a local one of its own: its key is
    in its environment, which a local cluster's replicas inherit)."""
    folder = tmp_path_factory.mktemp("serve")
    service = LocalService({"planner": planner_bundle, "actor": actor_bundle, "mano_dir": mano_dir,
                            "depth_model": depth_model, "limits": {"max_body_bytes": 2 * 2**20,
                                                                   "max_image_side": 2048}}, folder,
                           address=ray_session[2]["RAY_ADDRESS"])
    try:
        with service as client:
            yield client
    finally:
        print(service.log.read_text()[-3000:])


def _body(window: dict, **extra) -> dict:
    return {"image": base64.b64encode(window["image_jpeg"]).decode(), "caption": window["caption"],
            "intrinsics": np.asarray(window["intrinsics"]).tolist(), "num_samples": 4, "seed": 7, **extra}


def _bundles(planner_bundle, actor_bundle, mano_dir, depth_model) -> dict:
    return {"planner": planner_bundle, "actor": actor_bundle, "mano_dir": mano_dir, "depth_model": depth_model}


@pytest.fixture(scope="class")
def guarded(tmp_path_factory, planner_bundle, actor_bundle, mano_dir, depth_model, annotated_dataset):
    """TestGuarded's app: a key (EMPIRE_API_KEY in its environment) and tiny bounds: one planner
    request at a time, one queued, a 2 s batch wait. Class scope: it stops after the class's
    tests, before the module's `service` starts, so the two never share the machine's 2 cores."""
    folder = tmp_path_factory.mktemp("guarded")
    service = LocalService({**_bundles(planner_bundle, actor_bundle, mano_dir, depth_model),
                            "planner_deployment": {"batch_wait_s": 2.0, "max_ongoing_requests": 1,
                                                   "max_queued_requests": 1},
                            "admission": {"max_forecasts": 16, "max_connections": 2},
                            "ingress": {"max_ongoing_requests": 24}},
                           folder, name="guarded", env={"EMPIRE_API_KEY": KEY})
    try:
        with service as client:
            yield client, _body(_observation(annotated_dataset), num_samples=2, arrays="base64")
    finally:
        print(service.log.read_text()[-3000:])


class TestGuarded:
    """One more served app (the `guarded` fixture), for what needs another config: the key on
    every route, Serve's queue bound, a deadline that passes in a queue."""

    def test_a_key_guards_every_route_but_health_in_both_header_forms(self, guarded):
        from serve.client import Client

        client, body = guarded
        anonymous, wrong = Client(client.url, api_key=""), Client(client.url, api_key="not-the-key")
        for path in ("/v1/info", "/v1/stats", "/", "/docs", "/openapi.json", "/static-offline-docs/swagger-ui.css"):
            for who in (anonymous, wrong):
                status, answer, headers = who.exchange("GET", path)
                assert status == 401 and answer["field"] == "authorization", (path, status, answer)
                assert headers.get("WWW-Authenticate", "").startswith("Bearer")
        assert anonymous.exchange("POST", "/v1/forecast", json.dumps(body).encode())[0] == 401
        assert anonymous.exchange("GET", "/v1/info", headers={"Authorization": f"Basic {KEY}"})[0] == 401
        assert anonymous.health() == (200, {"status": "ok"}) and anonymous.ready() == (200, {"status": "ok"})
        for form in (f"Bearer {KEY}", f"Api-Key {KEY}", f"api-key {KEY}"):  # openpi's client sends Api-Key
            status, info = anonymous.request("GET", "/v1/info", headers={"Authorization": form})
            assert status == 200 and info["key_required"] is True, (form, status, info)
        status, schema = client.request("GET", "/openapi.json")
        assert status == 200 and set(schema["components"]["securitySchemes"]) == {"bearer", "api_key"}
        assert schema["paths"]["/healthz"]["get"]["security"] == []
        assert "401" in schema["paths"]["/v1/forecast"]["post"]["responses"]
        status, answer = client.forecast_raw(body)
        assert status == 200, answer
        from serve.api import decode_array  # the body asked for arrays=base64: what a client decodes

        joints = decode_array(answer["trajectories"]["joints"])
        assert joints.dtype == np.float32 and joints.shape == (2, 60, 2, 21, 3) and np.isfinite(joints).all()
        assert decode_array(answer["trajectories"]["states"]).shape == (2, 60, 2, 51)

    def test_the_openpi_route_needs_the_key_that_openpi_client_sends(self, guarded):
        """openpi's WebsocketClientPolicy sends `Authorization: Api-Key <key>` when given `api_key=`:
        without it, or with another, the handshake is refused (403); with it, metadata and answers."""
        import websockets.exceptions

        WebsocketClientPolicy = _openpi_client()

        client, body = guarded
        port = int(client.url.rsplit(":", 1)[1])
        for key in (None, "not-the-key"):
            with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
                WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=key)
            assert refused.value.response.status_code == 403, refused.value
        policy = WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=KEY)
        try:
            assert policy.get_server_metadata()["key_required"] is True
            window_image = cv2.cvtColor(cv2.imdecode(np.frombuffer(base64.b64decode(body["image"]), np.uint8),
                                                     cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            answer = policy.infer({"image": window_image, "caption": body["caption"],
                                   "intrinsics": np.asarray(body["intrinsics"]), "num_samples": 2})
            assert answer["trajectories"]["joints"].shape == (2, 60, 2, 21, 3)
            # admission.max_connections is 2 here: a second connection is served, a third closed at once.
            second = WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=KEY)
            try:
                assert client.stats()["ingress"]["connections"] == 2
                with pytest.raises(websockets.exceptions.ConnectionClosedError) as closed:
                    WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=KEY)
                assert closed.value.rcvd.code == 1013 and "2 connections" in closed.value.rcvd.reason, closed.value
            finally:
                second._ws.close()  # openpi-client 0.1.2's policy has no close() of its own
        finally:
            policy._ws.close()

    def test_past_the_planner_queue_bound_requests_get_503_with_retry_after_at_once(self, guarded):
        """10 at once: one computes, one waits in the planner's handle queue (max_queued_requests:
        1); Serve refuses the others with BackPressureError, answered 503 + Retry-After at once."""
        import threading

        client, body = guarded
        data, results = json.dumps(body).encode(), []

        def send():
            started = time.perf_counter()
            status, answer, headers = client.exchange("POST", "/v1/forecast", data)
            results.append((status, time.perf_counter() - started, headers.get("Retry-After"), answer))

        before = client.stats()["ingress"]
        threads = [threading.Thread(target=send) for _ in range(10)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        refused = [r for r in results if r[0] == 503]
        assert len(results) == 10 and {r[0] for r in results} <= {200, 503}, results
        assert len(refused) >= 5 and any(r[0] == 200 for r in results), [r[:3] for r in results]
        assert all(r[2] == "1" and r[1] < 1.5 and "queue is full" in r[3]["error"] for r in refused), \
            [r[:3] for r in refused]
        after = client.stats()["ingress"]
        assert after["refused_planner_queue"] - before["refused_planner_queue"] == len(refused)
        assert after["refused_full"] == before["refused_full"]  # 10 < max_forecasts: Serve's bound refused them

    def test_a_request_past_its_deadline_does_no_model_work(self, guarded):
        """deadline_s 1: the planner's 2 s batch wait outlasts it; the planner drops it before
        computing (its counters say so) and the actor never sees it."""
        client, body = guarded
        before = client.stats()
        status, answer, headers = client.exchange("POST", "/v1/forecast", json.dumps({**body, "deadline_s": 1}).encode())
        assert status == 503 and headers.get("Retry-After") == "1" and "deadline" in answer["error"], answer
        after = client.stats()
        assert after["planner"]["replica"] == before["planner"]["replica"]
        delta = {d: {k: after[d][k] - before[d][k] for k in ("computed", "expired")} for d in ("planner", "actor")}
        assert delta == {"planner": {"computed": 0, "expired": 1}, "actor": {"computed": 0, "expired": 0}}, delta
        assert after["ingress"]["expired_planner"] == before["ingress"]["expired_planner"] + 1


def test_a_host_that_is_not_loopback_needs_a_key_or_an_explicit_opt_out(monkeypatch, tmp_path, planner_bundle,
                                                                        actor_bundle, mano_dir, depth_model):
    """build_app (what `serve run` / `serve deploy` calls) refuses in one line; a key in the
    environment or a file, or allow_unauthenticated, lets it build; the key is never config."""
    import serve.app as app

    args = {k: str(v) for k, v in _bundles(planner_bundle, actor_bundle, mano_dir, depth_model).items()}
    for name in ("EMPIRE_API_KEY", "EMPIRE_API_KEY_FILE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(app, "_http_host", lambda: "0.0.0.0")
    with pytest.raises(ValueError) as refused:
        app.build_app(args)
    message = str(refused.value)
    assert "\n" not in message and "0.0.0.0" in message and "EMPIRE_API_KEY" in message, message
    assert app.build_app({**args, "auth": {"allow_unauthenticated": True}})
    key_file = tmp_path / "key"
    key_file.write_text(KEY + "\n")
    assert app.build_app({**args, "auth": {"api_key_file": str(key_file)}})
    with pytest.raises(ValueError, match="may not hold the key"):
        app.build_app({**args, "auth": {"api_key": KEY}})
    monkeypatch.setenv("EMPIRE_API_KEY", KEY)
    assert app.build_app(args)
    monkeypatch.delenv("EMPIRE_API_KEY")
    monkeypatch.setattr(app, "_http_host", lambda: "127.0.0.1")
    assert app.build_app(args)  # loopback: no key needed
    monkeypatch.setattr(app, "_http_host", lambda: None)  # not told: treated as not loopback
    with pytest.raises(ValueError, match="refusing to serve"):
        app.build_app(args)
    # The key's check: constant time over equal-length digests, both header forms.
    guard = app.KeyGuard(None, KEY)
    assert guard.allowed([(b"authorization", f"Bearer {KEY}".encode())])
    assert guard.allowed([(b"Authorization", f"Api-Key {KEY}".encode())])
    assert not guard.allowed([(b"authorization", f"Bearer {KEY}x".encode())]) and not guard.allowed([])


def test_each_deployment_stops_at_the_configs_shutdown_wait(monkeypatch, planner_bundle, actor_bundle, mano_dir,
                                                             depth_model):
    """serve/config.yaml's `shutdown_wait_s` is each deployment's graceful_shutdown_wait_loop_s
    (how often a stopping replica looks whether its requests are done); unset, Serve's own 2 s."""
    import serve.app as app

    monkeypatch.setattr(app, "_http_host", lambda: "127.0.0.1")
    args = {**yaml.safe_load((REPO / "serve" / "config.yaml").read_text())["applications"][0]["args"],
            **{k: str(v) for k, v in _bundles(planner_bundle, actor_bundle, mano_dir, depth_model).items()}}

    def waits(args: dict) -> dict:
        ingress = app.build_app(args)._bound_deployment
        deployments = [ingress, *(bound._bound_deployment for bound in ingress.init_args[:2])]
        return {d.name: d._deployment_config.graceful_shutdown_wait_loop_s for d in deployments}

    parts = ("ingress", "planner_deployment", "actor_deployment")
    assert {args[part]["shutdown_wait_s"] for part in parts} == {0.25}
    assert waits(args) == {"Forecaster": 0.25, "Planner": 0.25, "Actor": 0.25}
    unset = {**args, **{part: {k: v for k, v in args[part].items() if k != "shutdown_wait_s"} for part in parts}}
    assert waits(unset) == {"Forecaster": 2.0, "Planner": 2.0, "Actor": 2.0}


def _strings(value):
    if isinstance(value, dict):
        for k, v in value.items():
            yield k
            yield from _strings(v)
    elif isinstance(value, list):
        for v in value:
            yield from _strings(v)
    elif isinstance(value, str):
        yield value


def test_health_and_info_name_the_models(service, planner_bundle, actor_bundle, mano_dir, depth_model):
    from empire.models.bundle import planner_fingerprint

    status, body = service.health()
    assert status == 200 and body == {"status": "ok"}
    assert service.ready() == (200, {"status": "ok"})
    info = service.info()
    planner = next(m for m in info["models"] if m["name"] == "planner")
    assert planner["planner_fingerprint"] == planner_fingerprint(planner_bundle) and planner["condition"] == "plan"
    assert info["limits"]["max_body_bytes"] == 2 * 2**20
    # Bundles by name and fingerprint; no path of this machine, absolute or not.
    assert info["bundles"]["planner"] == {"name": "planner", "fingerprint": planner_fingerprint(planner_bundle)}
    assert info["bundles"]["actor"]["name"] == "actor" and len(info["bundles"]["actor"]["fingerprint"]) == 16
    paths = [str(p) for p in (planner_bundle, actor_bundle, mano_dir, depth_model)]
    leaked = [t for t in _strings(info) if t.startswith(("/", "~")) or any(p in t or Path(p).parent.name in t
                                                                            for p in paths)]
    assert not leaked, leaked
    assert info["admission"]["max_forecasts"] == 16 and info["key_required"] is False
    _docs_work_offline(service.url)
    _the_schema_describes_the_api(service.url)


def _the_schema_describes_the_api(url: str) -> None:
    """The request and the answer are typed models in /openapi.json, with the service's ranges."""
    import urllib.request

    with urllib.request.urlopen(url + "/openapi.json", timeout=60) as r:
        schema = json.loads(r.read())
    operation = schema["paths"]["/v1/forecast"]["post"]
    body = operation["requestBody"]["content"]["application/json"]
    assert body["schema"] == {"$ref": "#/components/schemas/ForecastRequest"} and body["example"]["image"]
    request = schema["components"]["schemas"]["ForecastRequest"]
    assert set(request["properties"]) == set(FIELDS) and request["additionalProperties"] is False
    assert request["required"] == ["image", "caption"]
    assert request["properties"]["num_samples"]["maximum"] == 32 and request["properties"]["caption"]["maxLength"] == 2000
    assert request["properties"]["deadline_s"]["maximum"] == 20 and request["properties"]["deadline_s"]["minimum"] == 1
    assert {"HandState", "HandMano", "HandJoints", "ForecastAnswer", "ErrorBody"} <= set(schema["components"]["schemas"])
    assert set(operation["responses"]) == {"200", "400", "413", "422", "503"}
    assert operation["responses"]["200"]["content"]["application/json"]["schema"]["$ref"].endswith("/ForecastAnswer")
    assert "Retry-After" in operation["responses"]["503"]["headers"]
    assert "security" not in schema  # no key set: none asked for


def test_the_request_model_names_the_fields_parse_forecast_reads():
    model = request_model(Limits(), Admission())
    assert tuple(model.model_fields) == FIELDS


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


def _openpi_client():
    """openpi-client's WebsocketClientPolicy (PyPI); its numpy<2 pin means it is installed without its deps."""
    try:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy
    except ImportError as e:
        raise AssertionError(f"openpi-client is not installed ({e}): pip install --no-deps openpi-client==0.1.2 "
                             "(pyproject.toml, the test extra's comment)") from None
    return WebsocketClientPolicy


def test_openpi_frames_are_openpi_clients_encoding_and_what_it_never_sends_is_refused():
    """serve.openpi writes what openpi_client.msgpack_numpy reads and reads what it writes; an
    object array, a short buffer or a bad shape (which openpi's own reader would pass to numpy)
    is a 400 naming the message."""
    _openpi_client()
    from openpi_client import msgpack_numpy

    from serve.api import ApiError
    from serve.openpi import pack, unpack

    value = {"a": np.arange(6, dtype=np.float32).reshape(2, 3).T, "b": np.int64(3), "c": "text", "d": None}
    for got in (msgpack_numpy.unpackb(pack(value)), unpack(msgpack_numpy.packb(value))):
        np.testing.assert_array_equal(got["a"], value["a"])
        assert got["a"].dtype == np.float32 and got["b"] == 3 and got["c"] == "text" and got["d"] is None
    for array in ({b"__ndarray__": True, b"data": b"12345678", b"dtype": "|O", b"shape": [1]},
                  {b"__ndarray__": True, b"data": b"123", b"dtype": "<f4", b"shape": [1]},
                  {b"__ndarray__": True, b"data": b"1234", b"dtype": "<f4", b"shape": "x"}):
        with pytest.raises(ApiError) as refused:
            unpack(msgpack_numpy.packb({"image": array}))
        assert (refused.value.status, refused.value.field) == (400, "message")


def _rgb(window: dict) -> np.ndarray:
    """The window's observation as openpi clients send images: uint8 (H, W, 3) RGB."""
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(window["image_jpeg"], np.uint8), cv2.IMREAD_COLOR),
                        cv2.COLOR_BGR2RGB)


def test_openpi_client_gets_the_metadata_and_plan_then_acts_answer(service, annotated_dataset, planner_bundle,
                                                                   actor_bundle, mano_dir, depth_model):
    """The real openpi-client (PyPI) against the served app: the metadata on connect; an infer
    whose plan, K trajectories and deployable one equal PlanThenAct's for the same input and seed;
    bad observations answered with an error while the same connection then answers a good one."""
    WebsocketClientPolicy = _openpi_client()
    from openpi_client import msgpack_numpy

    from empire.inference import PlanThenAct
    from serve.openpi import OBSERVATION_KEYS, parse_observation

    window = _observation(annotated_dataset)
    port = int(service.url.rsplit(":", 1)[1])
    obs = {"image": _rgb(window), "caption": window["caption"], "intrinsics": np.asarray(window["intrinsics"]),
           "hand_state": {"left": {"mano": np.asarray(window["states"][0][0], np.float32)},
                          "right": {"mano": np.asarray(window["states"][0][1], np.float32)}},
           "num_samples": 4, "seed": 7}
    policy = WebsocketClientPolicy(host="127.0.0.1", port=port)  # openpi's usual call: ws://host:port
    try:
        metadata = policy.get_server_metadata()
        assert metadata["server"] == "empire" and metadata["key_required"] is False
        assert {m["name"]: m["state"] for m in metadata["models"]} == {"planner": "ready", "actor": "ready"}
        assert set(metadata["observation"]) <= set(OBSERVATION_KEYS) and "image" in metadata["observation"]
        started = time.perf_counter()
        answer = policy.infer(obs)
        print(f"openpi infer, K = 4: {time.perf_counter() - started:.2f} s; metadata {sorted(metadata)}; answer "
              f"{ {k: getattr(v, 'shape', v) for k, v in answer.items() if k not in ('trajectories', 'actions')} }; "
              f"trajectories {[(k, v.shape) for k, v in answer['trajectories'].items()]}, "
              f"actions {[(k, v.shape) for k, v in answer['actions'].items()]}")
        joints, states = answer["trajectories"]["joints"], answer["trajectories"]["states"]
        assert joints.dtype == np.float32 and joints.shape == (4, 60, 2, 21, 3) and states.shape == (4, 60, 2, 51)
        best = answer["deployable"]
        np.testing.assert_array_equal(answer["actions"]["joints"], joints[best])
        np.testing.assert_array_equal(answer["actions"]["states"], states[best])
        assert answer["deployable_pixels"].shape == (60, 2, 21, 2) and answer["hands_given"] == {"left": True,
                                                                                                 "right": True}
        # Bad observations: an error each (the client raises the server's text frame), same connection.
        no_image = {k: v for k, v in obs.items() if k != "image"}
        for bad, field in ((no_image, "image"), ({**obs, "image": obs["image"].astype(np.float32)}, "image"),
                           ({**obs, "num_samples": 0}, "num_samples"), ({**obs, "colour": "red"}, "colour")):
            with pytest.raises(RuntimeError) as refused:
                policy.infer(bad)
            error = json.loads(str(refused.value).split("\n", 1)[1])
            assert (error["status"], error["field"]) == (422, field), error
        policy._ws.send(b"\xc1 not msgpack")  # a frame no packer writes
        error = json.loads(policy._ws.recv(timeout=60))
        assert (error["status"], error["field"]) == (400, "message"), error
        again = policy.infer(obs)  # the connection still answers, and the same seed gives the same answer
        np.testing.assert_array_equal(again["trajectories"]["joints"], joints)
    finally:
        policy._ws.close()
    # The same observation through the inference object, in this process.
    limits = Limits(max_body_bytes=2 * 2**20, max_image_side=2048, observation_width=observation_width(planner_bundle))
    row, options = parse_observation(msgpack_numpy.packb(obs), limits, Admission())
    model = PlanThenAct.load(planner_bundle, actor_bundle, mano_dir, depth_model=str(depth_model))
    forecast = model([row], k=options["num_samples"], seeds=[options["seed"]])
    assert answer["plan"] == forecast.plans[0] and answer["plan_closed"] == bool(forecast.closed[0])
    np.testing.assert_allclose(joints, forecast.joints[0], atol=1e-5)
    np.testing.assert_allclose(states, forecast.states[0], atol=1e-5)
    assert best == int(forecast.deployable[0])
    # The named path, for a gateway that routes by path; openpi's `prompt` for the caption.
    policy = WebsocketClientPolicy(host=f"ws://127.0.0.1:{port}/v1/openpi")
    try:
        named = policy.infer({**{k: v for k, v in obs.items() if k != "caption"}, "prompt": window["caption"]})
        np.testing.assert_array_equal(named["trajectories"]["joints"], joints)
    finally:
        policy._ws.close()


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
        # What the schema says is not a number is refused too (numpy would read "80" and true).
        (json.dumps({k: v for k, v in good.items() if k != "intrinsics"} | {"fov_deg": ["80", 50]}).encode(), 422,
         "fov_deg"),
        (json.dumps({**good, "hand_state": {"left": {"mano": [True] * 51}}}).encode(), 422, "hand_state.left.mano"),
        (json.dumps({**good, "deadline_s": 0.5}).encode(), 422, "deadline_s"),
        (json.dumps({**good, "deadline_s": 1000}).encode(), 422, "deadline_s"),
        (json.dumps({**good, "deadline_s": "soon"}).encode(), 422, "deadline_s"),
        (json.dumps({**good, "recording": "yes"}).encode(), 422, "recording"),
    ]
    for body, status, field in cases:
        got, answer = service.forecast_raw(body)
        assert (got, answer.get("field")) == (status, field), (field, got, answer)
        assert answer["error"]
    assert service.health()[0] == 200
    assert service.forecast_raw(good)[0] == 200


def test_the_served_schema_holds_under_schemathesis(service, tmp_path):
    """schemathesis (examples, coverage, fuzzing) against /openapi.json: no 5xx, every status
    and body as the schema says, and what the schema forbids is refused."""
    checks = ["not_a_server_error", "status_code_conformance", "content_type_conformance",
              "response_schema_conformance", "negative_data_rejection"]
    cli = Path(sys.executable).with_name("schemathesis")
    done = subprocess.run([str(cli), "run", f"{service.url}/openapi.json", "--checks", ",".join(checks),
                           "--max-examples", "25", "--seed", "7", "--workers", "1", "--request-timeout", "60",
                           "--no-color"],
                          capture_output=True, text=True, timeout=400, cwd=tmp_path)
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]
    import re

    generated = re.search(r"(\d+) generated, (\d+) passed", done.stdout)  # the image is rarely valid: a warning
    assert generated and generated[1] == generated[2] and "6 selected" in done.stdout, done.stdout[-3000:]


PROBE = """
import json, sys, time, urllib.request
url, seconds, out = sys.argv[1], float(sys.argv[2]), []
end = time.monotonic() + seconds
while time.monotonic() < end:
    started = time.perf_counter()
    try:
        with urllib.request.urlopen(url + "/healthz", timeout=10) as r:
            status = r.status
            r.read()
    except Exception as e:
        status = repr(e)
    out.append([status, time.perf_counter() - started])
    time.sleep(0.1)
print(json.dumps(out))
"""


def test_a_flood_is_shed_with_503_while_health_answers_within_a_second(service, annotated_dataset):
    """64 clients at once, K = 32 (as the issue's flood): past admission.max_forecasts (16) the
    ingress answers 503 + Retry-After before reading the body, the admitted ones are answered,
    `GET /healthz` (polled by another process, as a kubelet would) answers every probe within
    1 s, and no model work goes on an answer nobody receives."""
    import threading
    import urllib.error
    import urllib.request

    window = _observation(annotated_dataset)
    data = json.dumps(_body(window, num_samples=32)).encode()
    before = service.stats()
    probe = subprocess.Popen([sys.executable, "-c", PROBE, service.url, "14"], stdout=subprocess.PIPE, text=True)
    results, lock, started = [], threading.Lock(), time.monotonic()

    def client():
        for _ in range(3):  # bounded: 3 each, none started after 10 s
            if time.monotonic() - started > 10:
                return
            request = urllib.request.Request(service.url + "/v1/forecast", data=data, method="POST",
                                             headers={"Content-Type": "application/json"})
            t = time.perf_counter()
            try:
                with urllib.request.urlopen(request, timeout=60) as r:
                    status, retry = r.status, None
                    r.read()
            except urllib.error.HTTPError as e:
                status, retry = e.code, e.headers.get("Retry-After")
                e.read()
            with lock:
                results.append((status, time.perf_counter() - t, retry))

    threads = [threading.Thread(target=client) for _ in range(64)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=180)
    probes = json.loads(probe.communicate(timeout=60)[0])
    after = service.stats()
    answered = [r for r in results if r[0] == 200]
    refused = [r for r in results if r[0] == 503]
    assert len(answered) + len(refused) == len(results), sorted({r[0] for r in results})
    assert answered and len(refused) >= 16, (len(answered), len(refused))
    assert all(r[2] == "1" for r in refused)
    assert max(r[1] for r in refused) < 5 and np.median([r[1] for r in refused]) < 1, sorted(r[1] for r in refused)
    assert len(probes) >= 20 and all(p[0] == 200 for p in probes), probes
    assert max(p[1] for p in probes) < 1.0, sorted(p[1] for p in probes)[-5:]
    # The replicas' counters: the actor computed exactly the answers the clients received; the
    # planner those, and any the actor dropped at their deadline.
    count = {d: {k: after[d][k] - before[d][k] for k in ("computed", "expired", "cancelled_computed")}
             for d in ("planner", "actor")}
    ingress = {k: after["ingress"][k] - before["ingress"][k] for k in ("answered", "refused_full", "expired_actor",
                                                                        "refused_actor_queue", "client_gone")}
    assert ingress["answered"] == len(answered) and ingress["refused_full"] >= 1 and ingress["client_gone"] == 0
    assert count["actor"]["computed"] == len(answered) and count["actor"]["cancelled_computed"] == 0, count
    assert count["planner"]["computed"] == len(answered) + ingress["expired_actor"] + ingress["refused_actor_queue"]
    assert service.forecast_raw(_body(window))[0] == 200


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


def _canvas_pixels(data_url: str) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(base64.b64decode(data_url.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)


def test_the_page_plays_a_forecast_in_a_real_browser(service, annotated_dataset, tmp_path):
    """Headless Chromium opens GET /, a script puts an image and the current hands (a JSON file of
    joints) in the form and submits it as a person would; the plan appears, the hands are drawn
    (blue left, red right, the given hands green at 0 s), the slider and the play button move
    through the 5 s, the other samples can be hidden, and the .rrd offered for download holds
    the answer's trajectories."""
    from websockets.sync.client import connect

    from test_rerun import positions, read_rrd

    window = _observation(annotated_dataset)
    hands = {side: {"joints": np.asarray(window["joints"][0][h]).tolist()} for h, side in enumerate(("left", "right"))}
    assert all(window["valid"][0])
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
                const hands = document.getElementById('hands');
                const json = new DataTransfer();
                json.items.add(new File([{json.dumps(json.dumps(hands))}], 'hands.json', {{type: 'application/json'}}));
                hands.files = json.files;
                hands.dispatchEvent(new Event('change'));
                await new Promise(r => setTimeout(r, 500));
                document.getElementById('caption').value = {json.dumps(window['caption'])};
                document.getElementById('go').click();
                return true; }})()""")
            deadline = time.monotonic() + 120
            while evaluate("document.body.dataset.done || ''") != "1" and time.monotonic() < deadline:
                time.sleep(0.3)
            assert evaluate("document.getElementById('error').textContent") == ""
            plan = evaluate("document.getElementById('plan').textContent")
            timing = evaluate("document.getElementById('timing').textContent")
            shot = call("Page.captureScreenshot", format="png", captureBeyondViewport=True)
            canvas = evaluate("document.getElementById('canvas').toDataURL('image/png')")

            def at(step: int, others: bool = True) -> np.ndarray:  # the slider moved as a person drags it
                evaluate(f"""(() => {{ const s = document.getElementById('time'); s.value = {step};
                    s.dispatchEvent(new Event('input'));
                    const o = document.getElementById('others');
                    if (o.checked !== {json.dumps(others)}) {{ o.checked = {json.dumps(others)};
                                                             o.dispatchEvent(new Event('change')); }}
                    return true; }})()""")
                return _canvas_pixels(evaluate("document.getElementById('canvas').toDataURL('image/png')"))

            timeline = {step: (at(step), evaluate("document.getElementById('clock').textContent"))
                        for step in (0, 30, 60)}
            alone = at(60, others=False)
            evaluate("document.getElementById('others').click()")  # back on, for the play
            evaluate("document.getElementById('play').click()")
            time.sleep(2.0)
            playing = (evaluate("document.body.dataset.playing"), int(evaluate("document.getElementById('time').value")))
            deadline = time.monotonic() + 30
            while evaluate("document.body.dataset.playing") != "0" and time.monotonic() < deadline:
                time.sleep(0.3)
            played = int(evaluate("document.getElementById('time').value"))
            k, best = evaluate("[forecast.answer.num_samples, forecast.deployable]")
            rrd = evaluate("""(async () => {
                const bytes = new Uint8Array(await (await fetch(document.getElementById('download').href)).arrayBuffer());
                let text = ''; for (const b of bytes) text += String.fromCharCode(b);
                return [document.getElementById('download').download, btoa(text)]; })()""")
    finally:  # the wrapper script and the browser it starts: the whole group
        os.killpg(browser.pid, signal.SIGTERM)
        browser.wait(timeout=30)
    screenshot = tmp_path / "page.png"
    screenshot.write_bytes(base64.b64decode(shot["data"]))
    saved = os.environ.get("EMPIRE_SCREENSHOT_DIR")
    if saved:
        shutil.copy(screenshot, Path(saved) / "serve_page.png")
    assert cv2.imread(str(screenshot)) is not None
    def colours(drawn):
        blue = (drawn[..., 0] > 200) & (drawn[..., 2] < 80) & (drawn[..., 1] < 140)
        red = (drawn[..., 2] > 200) & (drawn[..., 0] < 80) & (drawn[..., 1] < 80)
        green = (drawn[..., 1] > 130) & (drawn[..., 0] < 100) & (drawn[..., 2] < 60)
        return int(blue.sum()), int(red.sum()), int(green.sum())

    blue, red, green = colours(_canvas_pixels(canvas))
    assert blue > 20 and red > 20 and green > 20, (blue, red, green)
    assert plan and plan != "forecasting ..."
    import re

    assert "K = 8" in timing and re.search(r", recording \d+\.\d{3} s", timing), timing  # the .rrd's writing time
    # The slider: at 0 s only the given hands, then the forecast as it unfolds; each step its own picture.
    assert [clock for _, clock in timeline.values()] == ["0.00 s", "2.50 s", "5.00 s"]
    start = colours(timeline[0][0])
    assert start[2] > 20 and start[0] < blue / 4 and start[1] < red / 4, (start, blue, red)
    assert np.abs(timeline[30][0].astype(int) - timeline[60][0]).sum() > 0
    np.testing.assert_array_equal(timeline[60][0], _canvas_pixels(canvas))  # the slider's 60 is what the answer first showed
    assert k == 8 and 0 <= best < k
    assert np.abs(alone.astype(int) - timeline[60][0]).sum() > 0  # the faint K-1 samples are drawn, and can be hidden
    # Play: real time (12 steps a second), from the start, to the end.
    assert playing[0] == "1" and 5 <= playing[1] <= 45, playing
    assert played == 60
    # The download: the answer's .rrd, read back with Rerun's reader.
    assert rrd[0] == "forecast.rrd"
    (tmp_path / "forecast.rrd").write_bytes(base64.b64decode(rrd[1]))
    recorded = read_rrd(tmp_path / "forecast.rrd")
    assert {e.split("/")[3] for e in recorded if e.startswith("/world/hands/sample_")} == \
        {f"sample_{s}" for s in range(k) if s != best}
    assert not [e for e in recorded if "ground_truth" in e]
    body = {"image": base64.b64encode(window["image_jpeg"]).decode(), "caption": window["caption"],
            "fov_deg": [80, 50], "num_samples": 8, "hand_state": hands}  # what the page sent, in lists
    status, answer = service.forecast_raw(body)
    assert status == 200 and answer["deployable"] == best and answer["plan"] == plan
    assert "recording" not in answer and "recording" not in answer["seconds"]  # opt-in: the page asked for it
    joints, current = np.asarray(answer["trajectories"]["joints"]), np.asarray(answer["current_joints"])
    for h, side in enumerate(("left", "right")):
        frames = recorded[f"/world/hands/deployable/{side}"]["frames"]
        assert sorted(frames) == list(range(1, 61))
        for f in (0, 59):
            np.testing.assert_allclose(positions(frames[f + 1]["Points3D:positions"]), joints[best, f, h], atol=1e-4)
        np.testing.assert_allclose(positions(recorded[f"/world/hands/current/{side}"]["static"]["Points3D:positions"]),
                                   current[h], atol=1e-4)
        # The given joints, fitted to MANO: near where they were given.
        assert np.linalg.norm(current[h] - np.asarray(hands[side]["joints"]), axis=-1).mean() < 0.02
