"""Ray Serve: the planner and the actor as composed deployments behind an HTTP API.

    serve run serve/config.yaml            # the tiny models of `make demo`, on the CPU
    EMPIRE_API_KEY=... serve deploy serve/config.paper.yaml --address http://HEAD:8265   # GPU nodes

Three deployments (docs/SERVING.md):
- `Planner`: depth features (when the observation has none) and the plan with H_plan, or the
  caption-only baseline's prefix states: `empire.inference.Planning`, batched with `@serve.batch`;
- `Actor`: K samples per request from H and the current hands (MANO states, or 21 joints per
  hand that it fits), MANO joints, the medoid: `empire.inference.Acting`, batched;
- `Forecaster`: the FastAPI ingress. It validates a request before any model runs
  (`serve.api`), asks the Planner, then the Actor, through deployment handles, and answers
  JSON; `GET /healthz` (liveness) and `GET /healthz/ready` (readiness), `GET /v1/info`,
  `GET /v1/stats`, `GET /`, a page that draws the forecast over an uploaded image, and
  `GET /docs` and `GET /redoc`, the API's OpenAPI pages (the request and the answer as typed
  models), whose Swagger UI and ReDoc assets are served by the app itself (`fastapi-offline`),
  so they work without a network; and openpi's websocket policy protocol at `/` and `/v1/openpi`
  (`serve.openpi`: msgpack-numpy frames, the metadata on connect, one answer per observation),
  through the same checks, admission and deployments as `POST /v1/forecast`.

Admission control (docs/SERVING.md): each deployment's queue is bounded (Serve's
`max_ongoing_requests` and `max_queued_requests`, from the config), the ingress admits at most
`admission.max_forecasts` forecasts at a time, and what does not fit is refused at once with
503 and `Retry-After`. Each request carries a deadline (`admission.deadline_s`, or the
client's shorter `deadline_s`) through the handles; the Planner and the Actor drop a request
whose deadline passed, and Serve cancels one whose client went away, before computing it (the
replicas count both: `GET /v1/stats`). The health routes answer from state the ingress holds
(a background task polls the models), never behind the request queue. An API key (the
environment's EMPIRE_API_KEY, or a file) guards every route but the health routes.

The models load in a background thread of each replica, so the service answers `/healthz`
from the start; bundles load weights from safetensors and JSON (no pickle), and no pickle
crosses the wire. The same `Planning` / `Acting` code scores a test split (jobs/evaluate.py).
"""


import asyncio
import contextlib
import hashlib
import hmac
import ipaddress
import json
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from fastapi import Request, WebSocket, WebSocketDisconnect
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi_offline import FastAPIOffline
from ray import serve
from ray.exceptions import ActorUnavailableError, RayActorError
from ray.serve.exceptions import BackPressureError, DeploymentUnavailableError

from empire.models.bundle import planner_fingerprint
from empire.storage import is_uri, local_copy
from serve import openpi
from serve.api import (Admission, ApiError, ErrorBody, ForecastAnswer, Health, Info, Limits, Stats, answer_json,
                       observation_width, parse_forecast, recording_bytes, request_schema)

PAGE = Path(__file__).with_name("page.html")
KEY_ENV, KEY_FILE_ENV = "EMPIRE_API_KEY", "EMPIRE_API_KEY_FILE"
OPEN_PATHS = frozenset({"/healthz", "/healthz/ready"})  # the only routes answered without the key
TITLE, DESCRIPTION = "EMPIRE", "Egocentric two-hand motion forecasting: plan, then act (docs/SERVING.md)."


def bundle_name(path: str | None) -> str | None:
    """What /v1/info calls a bundle: its folder's name (a hub id as it is), never the path to it."""
    if not path:
        return None
    if is_uri(path):
        return path.split("?", 1)[0].rstrip("/").rsplit("/", 1)[-1]
    local = Path(path)
    return local.name if local.is_absolute() or local.exists() else path


def fingerprint(path: str | None) -> str | None:
    """A bundle's identity without its path: the names, sizes and first MiB of its files."""
    try:
        folder = local_copy(path) if path else None
    except (OSError, ValueError):
        return None
    if folder is None or not folder.exists():
        return None
    files = [folder] if folder.is_file() else sorted(f for f in folder.rglob("*") if f.is_file())
    digest = hashlib.sha256()
    for file in files[:512]:
        digest.update(f"{file.relative_to(folder) if file != folder else file.name}:{file.stat().st_size}".encode())
        with open(file, "rb") as f:
            digest.update(f.read(1 << 20))
    return digest.hexdigest()[:16]


COMPUTE_NICENESS = 4  # the models' threads yield the CPU to the ingress and the proxy (health under load)


def _yield_cpu() -> None:
    """Lowers this thread's priority (Linux: per thread; threads it starts, torch's included,
    inherit it). Raising niceness needs no privilege."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + COMPUTE_NICENESS))
    except (AttributeError, OSError):  # not Linux: the threads keep the replica's priority
        pass


class _Loading:
    """Loads the models in a thread; `status()` says loading, ready, or the error. Counts what
    reached the model and what was dropped before it (`stats()`). The models compute in one
    thread of lower priority than the replica's (COMPUTE_NICENESS)."""

    def _start(self, load, name: str) -> None:
        self._name, self._ready, self._error = name, threading.Event(), None
        self._lock = threading.Lock()
        self._compute = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"{name}-compute", initializer=_yield_cpu)
        self.counts = {"computed": 0, "expired": 0, "cancelled_waiting": 0, "cancelled_computed": 0, "batches": 0,
                       "compute_s": 0.0}

        def run():
            _yield_cpu()
            try:
                load()
            except Exception as e:  # noqa: BLE001 - reported by /healthz, the replica stays up to say so
                self._error = f"{name} failed to load: {type(e).__name__}: {e}"
            finally:
                self._ready.set()

        threading.Thread(target=run, daemon=True, name=f"load-{name}").start()

    def status(self) -> dict:
        if not self._ready.is_set():
            return {"name": self._name, "state": "loading"}
        return {"name": self._name, "state": "failed", "reason": self._error} if self._error else \
            {"name": self._name, "state": "ready", **getattr(self, "info", {})}

    def stats(self) -> dict:
        try:
            replica = serve.get_replica_context().replica_id.unique_id
        except Exception:  # noqa: BLE001 - outside a replica
            replica = None
        with self._lock:
            return {"replica": replica, **self.counts}

    def _count(self, **add) -> None:
        with self._lock:
            for name, value in add.items():
                self.counts[name] += value

    async def _wait(self) -> None:
        await asyncio.to_thread(self._ready.wait)
        if self._error:
            raise RuntimeError(self._error)

    async def _run(self, fn, requests: list[dict]) -> list[dict]:
        return await asyncio.get_running_loop().run_in_executor(self._compute, fn, requests)

    async def _admit(self, batched, request: dict) -> dict:
        """One request through the batch; a cancellation (its client went away) is counted as
        dropped while waiting or, when its batch had already started, as wasted compute."""
        try:
            return await batched(request)
        except asyncio.CancelledError:
            self._count(**{"cancelled_computed" if request.get("_started") else "cancelled_waiting": 1})
            raise

    def _live(self, requests: list[dict]) -> list[int]:
        """The requests whose deadline has not passed (the others are dropped, counted, and
        answered {"expired": stage}); marks the live ones started."""
        now = time.time()
        live = [i for i, r in enumerate(requests) if r.get("deadline") is None or now < r["deadline"]]
        for i in live:
            requests[i]["_started"] = True
        self._count(expired=len(requests) - len(live), computed=len(live), batches=1 if live else 0)
        return live


@serve.deployment
class Planner(_Loading):
    def __init__(self, planner_bundle: str, actor_bundle: str, depth_model: str | None = None, bf16: bool = True,
                 max_batch_size: int = 8, batch_wait_timeout_s: float = 0.01, threads: int = 0):
        self._plan_batch.set_max_batch_size(max_batch_size)
        self._plan_batch.set_batch_wait_timeout_s(batch_wait_timeout_s)

        def load():
            import torch

            from empire.inference import load_planning

            if threads:
                torch.set_num_threads(threads)
            self.planning, meta = load_planning(planner_bundle, actor_bundle, depth_model, bf16=bf16)
            self.info = {"planner": bundle_name(planner_bundle), "planner_fingerprint": meta["fingerprint"],
                         "condition": self.planning.condition, "depth_model": bundle_name(depth_model),
                         "depth_fingerprint": fingerprint(depth_model), "device": str(self.planning.decoder.device)}

        self._start(load, "planner")

    async def plan(self, request: dict) -> dict:
        """{"row": the observation, "deadline": epoch seconds or None} -> the plan, or {"expired": "planner"}."""
        return await self._admit(self._plan_batch, request)

    @serve.batch
    async def _plan_batch(self, requests: list[dict]) -> list[dict]:
        await self._wait()
        return await self._run(self._plan, requests)

    def _plan(self, requests: list[dict]) -> list[dict]:
        out: list[dict] = [{"expired": "planner"} for _ in requests]
        live = self._live(requests)
        if not live:
            return out
        started = time.perf_counter()
        rows = self.planning.depth([requests[i]["row"] for i in live])
        depth = time.perf_counter()
        planned = self.planning(rows)
        done = time.perf_counter()
        n = len(rows)
        self._count(compute_s=done - started)
        for j, i in enumerate(live):
            out[i] = {"plan": planned.text[j], "closed": planned.closed[j],
                      "hidden": planned.hidden[j].float().cpu().numpy(), "depth_features": rows[j]["depth_features"],
                      "condition": self.planning.condition, "batch": n,
                      "seconds": {"depth": (depth - started) / n, "plan": (done - depth) / n}}
        return out


@serve.deployment
class Actor(_Loading):
    def __init__(self, actor_bundle: str, mano_dir: str, euler_steps: int | None = None, cfg_scale: float | None = None,
                 max_batch_size: int = 8, batch_wait_timeout_s: float = 0.01, threads: int = 0):
        self._act_batch.set_max_batch_size(max_batch_size)
        self._act_batch.set_batch_wait_timeout_s(batch_wait_timeout_s)
        self.steps, self.cfg_scale = euler_steps, cfg_scale

        def load():
            import torch

            from empire.inference import load_acting

            if threads:
                torch.set_num_threads(threads)
            self.acting = load_acting(actor_bundle, mano_dir)
            self.info = {"actor": bundle_name(actor_bundle), "actor_fingerprint": fingerprint(actor_bundle),
                         "mano": bundle_name(mano_dir), "mano_fingerprint": fingerprint(mano_dir),
                         "representation": self.acting.actor.cfg.representation,
                         "euler_steps": euler_steps or self.acting.actor.cfg.euler_steps,
                         "cfg_scale": self.acting.actor.cfg.cfg_scale if cfg_scale is None else cfg_scale}

        self._start(load, "actor")

    async def act(self, request: dict) -> dict:
        """{"row", "hidden", "k", "seed", "deadline"} -> K trajectories and the medoid, or {"expired": "actor"}."""
        return await self._admit(self._act_batch, request)

    @serve.batch
    async def _act_batch(self, requests: list[dict]) -> list[dict]:
        await self._wait()
        return await self._run(self._act, requests)

    def _act(self, requests: list[dict]) -> list[dict]:
        import torch

        out: list[dict] = [{"expired": "actor"} for _ in requests]
        by_k: dict[int, list[int]] = {}
        for i in self._live(requests):  # one sampler call per K in the batch
            by_k.setdefault(requests[i]["k"], []).append(i)
        for k, index in by_k.items():
            started = time.perf_counter()
            rows = [requests[i]["row"] for i in index]
            hidden = [torch.from_numpy(requests[i]["hidden"]) for i in index]
            state = self.acting.current_state(rows)  # once: given joints are fitted to MANO here
            states, joints, deployable = self.acting(rows, hidden, k, self.steps, self.cfg_scale,
                                                     [requests[i]["seed"] for i in index], state=state)
            current = self.acting.current_joints(state)
            seconds = time.perf_counter() - started
            self._count(compute_s=seconds)
            for j, i in enumerate(index):
                out[i] = {"states": states[j], "joints": joints[j], "deployable": int(deployable[j]),
                          "current_joints": current[j], "seconds": {"actor": seconds / len(index)},
                          "batch": len(index)}
        return out


def read_key(key_file: str | None = None) -> str | None:
    """The API key: the environment's EMPIRE_API_KEY, else the file named by `key_file` or by
    EMPIRE_API_KEY_FILE (surrounding whitespace dropped); None when none is set."""
    key = os.environ.get(KEY_ENV, "").strip()
    if key:
        return key
    path = key_file or os.environ.get(KEY_FILE_ENV)
    if not path:
        return None
    try:
        key = Path(path).expanduser().read_text().strip()
    except OSError as e:
        raise ValueError(f"serve: the API key file {path} cannot be read ({e.strerror or e})") from None
    if not key:
        raise ValueError(f"serve: the API key file {path} is empty")
    return key


class KeyGuard:
    """ASGI middleware: every HTTP and websocket route but OPEN_PATHS needs `Authorization: Bearer <key>` or
    `Authorization: Api-Key <key>` (openpi's client form); compared in constant time."""

    def __init__(self, app, key: str, open_paths: frozenset[str] = OPEN_PATHS):
        self.app, self.open = app, open_paths
        self.digest = hashlib.sha256(key.encode()).digest()  # equal lengths: compare_digest leaks nothing

    def allowed(self, headers) -> bool:
        for name, value in headers:
            if name.lower() == b"authorization":
                scheme, _, token = value.strip().partition(b" ")
                if scheme.lower() in (b"bearer", b"api-key") and \
                        hmac.compare_digest(hashlib.sha256(token.strip()).digest(), self.digest):
                    return True
        return False

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        path, root = scope.get("path", ""), scope.get("root_path") or ""
        if root and path.startswith(root):
            path = path[len(root):] or "/"
        if path in self.open or self.allowed(scope.get("headers", [])):
            return await self.app(scope, receive, send)
        given = any(name.lower() == b"authorization" for name, _ in scope.get("headers", []))
        body = json.dumps({"error": "the API key is not valid" if given else
                           "an API key is required: Authorization: Bearer <key> (or Api-Key <key>)",
                           "field": "authorization"}).encode()
        if scope["type"] == "websocket":  # the handshake refused before it is accepted: HTTP 403 to the client
            await receive()  # websocket.connect
            await send({"type": "websocket.close", "code": 1008, "reason": "a missing or wrong API key"})
            return
        await send({"type": "http.response.start", "status": 401,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"www-authenticate", b'Bearer realm="empire"')]})
        await send({"type": "http.response.body", "body": body})


@serve.deployment
@serve.ingress()
class Forecaster:
    """The ingress. Its FastAPI app is built per replica (`__serve_build_asgi_app__`), with this
    replica's limits in the OpenAPI schema and its key in front of every route."""

    async def __init__(self, planner, actor, limits: dict | None = None, info: dict | None = None,
                       admission: dict | None = None, auth: dict | None = None, poll_s: float = 5.0):
        self.planner, self.actor = planner, actor
        self.limits = Limits(**(limits or {}))
        self.admission = Admission(**(admission or {}))
        self.bundles = info or {}
        auth = auth or {}
        self.key = read_key(auth.get("key_file"))
        if auth.get("required") and not self.key:
            raise RuntimeError(f"serve: this replica finds no API key ({KEY_ENV} or a key file), "
                               "but the application was built with one; set it on every node")
        self.statuses = [{"name": "planner", "state": "loading"}, {"name": "actor", "state": "loading"}]
        self.ready = False  # once both models are up they stay up
        self.poll_s, self.polled, self.poll_error = poll_s, None, None
        self.in_flight, self.connections = 0, 0  # forecasts in flight; openpi connections open
        self.counts = {"admitted": 0, "answered": 0, "refused_full": 0, "refused_planner_queue": 0,
                       "refused_actor_queue": 0, "refused_loading": 0, "expired_planner": 0, "expired_actor": 0,
                       "invalid": 0, "client_gone": 0, "refused_connections": 0}
        self._watcher = asyncio.get_running_loop().create_task(self._watch())

    # --- state the health routes answer from ---

    async def _watch(self) -> None:
        """Polls the models' status: every 0.25 s while they load, then every `poll_s`. A poll
        that does not come back in time (a busy replica) leaves the state as it was."""
        while True:
            try:
                got = await asyncio.wait_for(asyncio.gather(self.planner.status.remote(), self.actor.status.remote()),
                                             timeout=max(2.0, self.poll_s))
                self.statuses, self.polled, self.poll_error = list(got), time.time(), None
                self.ready = all(s["state"] == "ready" for s in self.statuses)
            except asyncio.CancelledError:
                raise
            except Exception as e:  # noqa: BLE001 - a busy or restarting replica; the next poll tells
                self.poll_error = f"{type(e).__name__}: {e}"[:300]
            await asyncio.sleep(self.poll_s if self.ready else 0.25)

    def _health(self, ready_only: bool) -> JSONResponse:
        """Liveness (`/healthz`): 200 while the models load or serve, 503 once one failed to load.
        Readiness (`/healthz/ready`): 200 only when both are ready."""
        waiting = [s for s in self.statuses if s["state"] != "ready"]
        if not waiting:
            return JSONResponse({"status": "ok"})
        failed = [s for s in waiting if s["state"] == "failed"]
        reason = "; ".join(s.get("reason") or f"{s['name']} is loading" for s in (failed or waiting))
        status = 503 if failed or ready_only else 200
        return JSONResponse({"status": "failed" if failed else "loading", "reason": reason}, status_code=status,
                            headers={"Retry-After": self.admission.retry_after} if status == 503 else None)

    # --- the routes ---

    async def _info(self) -> JSONResponse:
        return JSONResponse({"models": self.statuses, "limits": self.limits.__dict__,
                             "admission": {**self.admission.__dict__, "min_deadline_s": self.admission.min_deadline_s},
                             "bundles": self.bundles, "key_required": self.key is not None})

    async def _stats(self) -> JSONResponse:
        async def one(handle, name):
            for _ in range(20):  # a full queue (or a handle's lagging count of it) empties soon
                try:
                    return await asyncio.wait_for(handle.stats.remote(), timeout=30)
                except BackPressureError as e:
                    error = e
                    await asyncio.sleep(0.25)
                except Exception as e:  # noqa: BLE001 - a restarting replica
                    error = e
                    break
            return {"error": f"{name}: {type(error).__name__}: {error}"[:300]}

        planner, actor = await asyncio.gather(one(self.planner, "planner"), one(self.actor, "actor"))
        return JSONResponse({"ingress": {**self.counts, "in_flight": self.in_flight, "connections": self.connections,
                                         "ready": self.ready,
                                         "polled": self.polled, "poll_error": self.poll_error},
                             "planner": planner, "actor": actor})

    @contextlib.contextmanager
    def _admit(self):
        """Admission (docs/SERVING.md), for both routes: refused with ApiError(503) while the models
        load or when `max_forecasts` are in flight; otherwise one of them until the block ends."""
        if not self.ready:
            self.counts["refused_loading"] += 1
            raise ApiError(503, None, "; ".join(s.get("reason") or f"{s['name']} is loading" for s in self.statuses
                                                if s["state"] != "ready") or "the models are loading")
        if self.in_flight >= self.admission.max_forecasts:
            self.counts["refused_full"] += 1
            raise ApiError(503, None, f"the service is at its limit of {self.admission.max_forecasts} forecasts in "
                                      "flight; retry later")
        self.in_flight += 1
        self.counts["admitted"] += 1
        try:
            yield
        except asyncio.CancelledError:  # the client went away: Serve cancels the handle calls too
            self.counts["client_gone"] += 1
            raise
        finally:
            self.in_flight -= 1

    async def _parse(self, parse, data) -> tuple[dict, dict]:
        """`parse(await data, limits, admission)` in a thread (decoding an image holds the
        interpreter); an invalid request (its reading included) is counted."""
        try:
            return await asyncio.to_thread(parse, await data, self.limits, self.admission)
        except ApiError:
            self.counts["invalid"] += 1
            raise

    async def _plan_and_act(self, row: dict, options: dict, arrived: float) -> tuple[dict, dict]:
        """The Planner, then the Actor, through their handles, with the request's deadline; what
        Serve refuses or drops is ApiError(503)."""
        deadline = arrived + options["deadline_s"]
        try:
            planned = await self.planner.plan.remote({"row": row, "deadline": deadline})
        except BackPressureError:
            self.counts["refused_planner_queue"] += 1
            raise ApiError(503, None, "the planner's queue is full; retry later") from None
        except (DeploymentUnavailableError, RayActorError, ActorUnavailableError):  # a replica died or restarts
            raise ApiError(503, None, "the planner is unavailable; retry later") from None
        if "expired" in planned:
            self.counts["expired_planner"] += 1
            raise ApiError(503, None, f"the request's deadline ({options['deadline_s']:g} s) passed before the "
                                      "planner started it; retry later")
        try:
            acted = await self.actor.act.remote({"row": {**row, "depth_features": planned["depth_features"]},
                                                 "hidden": planned["hidden"], "k": options["num_samples"],
                                                 "seed": options["seed"], "deadline": deadline})
        except BackPressureError:
            self.counts["refused_actor_queue"] += 1
            raise ApiError(503, None, "the actor's queue is full; retry later") from None
        except (DeploymentUnavailableError, RayActorError, ActorUnavailableError):
            raise ApiError(503, None, "the actor is unavailable; retry later") from None
        if "expired" in acted:
            self.counts["expired_actor"] += 1
            raise ApiError(503, None, f"the request's deadline ({options['deadline_s']:g} s) passed before the "
                                      "actor started it; retry later")
        return planned, acted

    async def _forecast(self, request: Request) -> Response:
        started, arrived = time.perf_counter(), time.time()
        try:
            with self._admit():  # refused before reading the body
                row, options = await self._parse(parse_forecast, self._body(request))
                parsed = time.perf_counter()
                planned, acted = await self._plan_and_act(row, options, arrived)
                seconds = {"validate": parsed - started, **planned["seconds"], **acted["seconds"]}

                def encode() -> bytes:  # orjson directly: FastAPI's encoder walks 100k floats 30x slower
                    recording, spent = None, {}
                    if options["recording"]:
                        began = time.perf_counter()
                        recording = recording_bytes(row, planned, acted)
                        spent["recording"] = time.perf_counter() - began
                    return answer_json(row, planned, acted, {**seconds, **spent, "total": time.perf_counter() - started},
                                       options["arrays"], recording)

                answer = Response(await asyncio.to_thread(encode), media_type="application/json")
                self.counts["answered"] += 1
                return answer
        except ApiError as e:
            return self._error(e)

    @staticmethod
    async def _frame(message: dict) -> bytes:
        if message.get("bytes") is None:
            raise ApiError(400, "message", "must be a binary frame (msgpack-numpy), not text")
        return message["bytes"]

    def _error(self, e: ApiError) -> JSONResponse:
        return JSONResponse(e.body(), status_code=e.status,
                            headers={"Retry-After": self.admission.retry_after} if e.status == 503 else None)

    async def _openpi(self, websocket: WebSocket) -> None:
        """openpi's protocol (serve.openpi): the metadata on connect, then one answer frame per
        observation frame, through the same admission, checks and deployments as /v1/forecast.
        An error is a text frame (openpi's client raises it) and the connection stays open."""
        if self.connections >= self.admission.max_connections:
            # Accepted, then closed with 1013 ("try again later") and the reason: the client reads
            # why (a handshake refused before accepting would be a bare HTTP 403).
            self.counts["refused_connections"] += 1
            await websocket.accept()
            await websocket.close(code=1013, reason=f"at the limit of {self.admission.max_connections} connections; "
                                                    "retry later")
            return
        self.connections += 1
        try:
            await websocket.accept()
            info = json.loads((await self._info()).body)
            await websocket.send_bytes(openpi.metadata(info))
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                started, arrived = time.perf_counter(), time.time()
                try:
                    with self._admit():
                        row, options = await self._parse(openpi.parse_observation, self._frame(message))
                        parsed = time.perf_counter()
                        planned, acted = await self._plan_and_act(row, options, arrived)
                        seconds = {"validate": parsed - started, **planned["seconds"], **acted["seconds"]}
                        frame = await asyncio.to_thread(lambda: openpi.answer(
                            row, planned, acted, {**seconds, "total": time.perf_counter() - started}))
                        self.counts["answered"] += 1
                except ApiError as e:
                    await websocket.send_text(openpi.error(e))
                    continue
                await websocket.send_bytes(frame)
        except WebSocketDisconnect:
            return
        finally:
            self.connections -= 1

    async def _body(self, request: Request) -> bytes:
        """The body, read up to the limit (a longer one is refused without reading the rest)."""
        limit = self.limits.max_body_bytes
        declared = request.headers.get("content-length")
        if declared and declared.isdigit() and int(declared) > limit:
            raise ApiError(413, "body", f"is {declared} bytes, more than {limit}")
        chunks, size = [], 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise ApiError(413, "body", f"is more than {limit} bytes")
            chunks.append(chunk)
        return b"".join(chunks)

    # --- the FastAPI app of this replica ---

    def __serve_build_asgi_app__(self):
        # FastAPI's own /docs and /redoc load their scripts and styles from a CDN (blank offline); these
        # serve them from the package, under /static-offline-docs/. No online validator either.
        app = FastAPIOffline(title=TITLE, version="1", swagger_ui_parameters={"validatorUrl": None},
                             description=DESCRIPTION)
        retry = {"Retry-After": {"description": "seconds to wait before retrying", "schema": {"type": "integer"}}}
        keyed = {401: {"model": ErrorBody, "description": "a missing or wrong API key"}} if self.key else {}

        @app.get("/healthz", response_model=Health, tags=["health"], summary="Liveness, answered without the key",
                 responses={503: {"model": Health, "description": "a model failed to load", "headers": retry}})
        async def healthz():
            return self._health(ready_only=False)

        @app.get("/healthz/ready", response_model=Health, tags=["health"],
                 summary="Readiness: both models loaded, answered without the key",
                 responses={503: {"model": Health, "description": "the models are loading, or one failed",
                                  "headers": retry}})
        async def ready():
            return self._health(ready_only=True)

        @app.get("/v1/info", response_model=Info, responses=keyed, summary="The models, limits and admission")
        async def info():
            return await self._info()

        @app.get("/v1/stats", response_model=Stats, responses=keyed,
                 summary="Counters: admitted, refused, expired; per replica what reached the models and what not")
        async def stats():
            return await self._stats()

        @app.get("/", response_class=HTMLResponse, responses=keyed, summary="The viewer page")
        async def page():
            return HTMLResponse(PAGE.read_text())

        request_body, _ = request_schema(self.limits, self.admission)

        @app.post("/v1/forecast", summary="Plan, then act: K trajectories of both hands for the next 5 s",
                  responses={200: {"model": ForecastAnswer, "description": "the forecast"},
                             400: {"model": ErrorBody, "description": "the body is not JSON"},
                             **keyed,
                             413: {"model": ErrorBody, "description": "the body or the image is over its limit"},
                             422: {"model": ErrorBody, "description": "a field is missing, unknown or invalid"},
                             503: {"model": ErrorBody, "headers": retry,
                                   "description": "refused at once (the models load, the queue is full) or dropped "
                                                  "(the deadline passed before the planner or the actor started)"}},
                  openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
                      "schema": {"$ref": "#/components/schemas/ForecastRequest"},
                      "example": request_body["examples"][0]}}}})
        async def forecast(request: Request):
            return await self._forecast(request)

        # openpi's protocol: its client dials ws://host:port, the root, when given a host and a port (as
        # lerobot's and openpi's examples do); /v1/openpi names it for a gateway that routes by path.
        @app.websocket("/")
        @app.websocket("/v1/openpi")
        async def openpi_policy(websocket: WebSocket):
            await self._openpi(websocket)

        def openapi() -> dict:
            if app.openapi_schema is None:
                schema = get_openapi(title=TITLE, version="1", description=DESCRIPTION, routes=app.routes)
                body, defs = request_schema(self.limits, self.admission)
                components = schema.setdefault("components", {}).setdefault("schemas", {})
                components.update({**defs, "ForecastRequest": body})
                if self.key:
                    schema["components"]["securitySchemes"] = {
                        "bearer": {"type": "http", "scheme": "bearer", "description": "Authorization: Bearer <key>"},
                        "api_key": {"type": "apiKey", "in": "header", "name": "Authorization",
                                    "description": "Authorization: Api-Key <key> (openpi's client form)"}}
                    schema["security"] = [{"bearer": []}, {"api_key": []}]
                    for path in OPEN_PATHS:
                        for operation in schema["paths"].get(path, {}).values():
                            operation["security"] = []
                app.openapi_schema = schema
            return app.openapi_schema

        app.openapi = openapi
        if self.key:
            app.add_middleware(KeyGuard, key=self.key)
        return app


def _resolve(path: str | None) -> str | None:
    """A local path, made absolute (the replicas run elsewhere); a hub id or a filesystem URI (each
    replica copies it to its node once: empire.storage.local_copy) is left as it is."""
    if not path:
        return None
    if is_uri(path):
        return path
    local = Path(path).expanduser()
    return str(local.resolve()) if local.exists() or local.is_absolute() or path.startswith(".") else path


def _http_host() -> str | None:
    """The host Serve's HTTP proxies listen on (http_options.host); None when it cannot be told."""
    try:
        from ray.serve.context import _get_global_client

        return _get_global_client().http_config.host
    except Exception:  # noqa: BLE001 - not in a Serve cluster: unknown, treated as not loopback
        return None


def _is_loopback(host: str | None) -> bool:
    if not host:
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_auth(auth: dict, host: str | None) -> dict:
    """The `auth` args -> what the ingress is built with ({"key_file", "required"}: never the key).
    Without a key on a host that is not loopback it refuses, in one line, unless
    `allow_unauthenticated: true`."""
    auth = dict(auth or {})
    if "api_key" in auth or "key" in auth:
        raise ValueError(f"serve config: args.auth may not hold the key itself; set {KEY_ENV} in the environment, "
                         "or name a file in args.auth.api_key_file")
    unknown = sorted(set(auth) - {"api_key_file", "allow_unauthenticated"})
    if unknown:
        raise ValueError(f"serve config: args.auth.{unknown[0]} is not a setting (api_key_file, allow_unauthenticated)")
    key_file = _resolve(auth.get("api_key_file"))
    has_key = read_key(key_file) is not None
    if not has_key and not _is_loopback(host) and auth.get("allow_unauthenticated") is not True:
        raise ValueError(f"serve: refusing to serve {host or 'a host that is not loopback'} without an API key: set "
                         f"{KEY_ENV} (or args.auth.api_key_file), or args.auth.allow_unauthenticated: true")
    return {"key_file": key_file, "required": has_key}


def build_app(args: dict) -> serve.Application:
    """The application from the `args` of a Serve config (serve/config.yaml):
    planner, actor, mano_dir, depth_model; per deployment replicas, batch size, batch wait,
    CPUs and GPUs per replica, and its queue bounds; admission (deadline, Retry-After, forecasts
    in flight); auth; request limits; the sampler's steps and guidance."""
    args = dict(args)
    for name in ("planner", "actor", "mano_dir"):
        if not args.get(name):
            raise ValueError(f"serve config: args.{name} is required (see serve/config.yaml)")
    planner_bundle, actor_bundle = _resolve(args["planner"]), _resolve(args["actor"])
    mano_dir, depth_model = _resolve(args["mano_dir"]), _resolve(args.get("depth_model"))
    for name, path in (("planner", planner_bundle), ("actor", actor_bundle), ("mano_dir", mano_dir)):
        try:
            found = local_copy(path).exists()
        except FileNotFoundError:
            found = False
        if not found:
            raise ValueError(f"serve config: args.{name} {path} does not exist")
    auth = check_auth(args.get("auth") or {}, _http_host())
    limits = {"observation_width": observation_width(planner_bundle), **args.get("limits", {})}
    admission = Admission(**(args.get("admission") or {}))
    backpressure = {"status_code": 503, "retry_after_s": admission.retry_after_s}

    def options(name: str, ongoing: int, queued: int) -> dict:
        part = args.get(name, {})
        found = {"num_replicas": part.get("replicas", 1),
                 "ray_actor_options": {"num_cpus": part.get("cpus", 1), "num_gpus": part.get("gpus", 0)},
                 "max_ongoing_requests": part.get("max_ongoing_requests", ongoing),
                 "max_queued_requests": part.get("max_queued_requests", queued),
                 "backpressure_config": backpressure}
        if "shutdown_wait_s" in part:  # else Serve's own (2 s)
            found["graceful_shutdown_wait_loop_s"] = float(part["shutdown_wait_s"])
        return found

    def batching(name: str) -> dict:
        part = args.get(name, {})
        return {"max_batch_size": part.get("max_batch_size", 8), "batch_wait_timeout_s": part.get("batch_wait_s", 0.01),
                "threads": part.get("threads", 0)}

    def model_options(name: str) -> dict:  # default: a batch computing and the next one filling
        batch = batching(name)["max_batch_size"]
        return options(name, 2 * batch, 2 * batch)

    ingress = args.get("ingress", {})
    ingress_options = options("ingress", admission.max_forecasts + 32, 64)
    # An open openpi connection holds one of the ingress's ongoing requests for as long as it is open.
    if ingress_options["max_ongoing_requests"] <= admission.max_forecasts + admission.max_connections:
        raise ValueError(f"serve config: args.ingress.max_ongoing_requests ({ingress_options['max_ongoing_requests']}) "
                         f"must be more than args.admission.max_forecasts ({admission.max_forecasts}) plus "
                         f"args.admission.max_connections ({admission.max_connections}): the rest is room for the "
                         "health probes")
    ingress_options["ray_actor_options"] = {"num_cpus": ingress.get("cpus", 0.1)}
    planner = Planner.options(**model_options("planner_deployment")).bind(
        planner_bundle, actor_bundle, depth_model, args.get("bf16", True), **batching("planner_deployment"))
    actor = Actor.options(**model_options("actor_deployment")).bind(
        actor_bundle, mano_dir, args.get("euler_steps"), args.get("cfg_scale"), **batching("actor_deployment"))
    bundles = {"planner": {"name": bundle_name(planner_bundle)}, "actor": {"name": bundle_name(actor_bundle)},
               "mano": {"name": bundle_name(mano_dir)}, "depth_model": {"name": bundle_name(depth_model)}}
    for name, path in (("actor", actor_bundle), ("mano", mano_dir), ("depth_model", depth_model)):
        bundles[name]["fingerprint"] = fingerprint(path)
    bundles["planner"]["fingerprint"] = planner_fingerprint(planner_bundle)  # what the actor bundle names
    return Forecaster.options(**ingress_options).bind(
        planner, actor, limits, bundles, admission.__dict__, auth, float(args.get("health_poll_s", 5.0)))
