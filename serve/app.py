"""Ray Serve: the planner and the actor as composed deployments behind an HTTP API.

    serve run serve/config.yaml            # the tiny models of `make demo`, on the CPU
    serve run serve/config.paper.yaml      # the paper's models on GPU nodes

Three deployments (docs/SERVING.md):
- `Planner`: depth features (when the observation has none) and the plan with H_plan, or the
  caption-only baseline's prefix states: `empire.inference.Planning`, batched with `@serve.batch`;
- `Actor`: K samples per request from H and the current hands (MANO states, or 21 joints per
  hand that it fits), MANO joints, the medoid: `empire.inference.Acting`, batched;
- `Forecaster`: the FastAPI ingress. It validates a request before any model runs
  (`serve.api`), asks the Planner, then the Actor, through deployment handles, and answers
  JSON; `GET /healthz` (503 with the reason while the models load), `GET /v1/info`, `GET /`,
  a page that draws the forecast over an uploaded image, and `GET /docs` and `GET /redoc`, the
  API's OpenAPI pages, whose Swagger UI and ReDoc assets are served by the app itself
  (`fastapi-offline`), so they work without a network.

The models load in a background thread of each replica, so the service answers `/healthz`
from the start; bundles load weights from safetensors and JSON (no pickle), and no pickle
crosses the wire. The same `Planning` / `Acting` code scores a test split (jobs/evaluate.py).
"""


import asyncio
import json
import threading
import time
from pathlib import Path

from fastapi import Request
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi_offline import FastAPIOffline
from ray import serve

from empire.storage import is_uri, local_copy
from serve.api import ApiError, Limits, forecast_answer, observation_width, parse_forecast

PAGE = Path(__file__).with_name("page.html")


class _Loading:
    """Loads the models in a thread; `status()` says loading, ready, or the error."""

    def _start(self, load, name: str) -> None:
        self._name, self._ready, self._error = name, threading.Event(), None

        def run():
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

    async def _wait(self) -> None:
        await asyncio.to_thread(self._ready.wait)
        if self._error:
            raise RuntimeError(self._error)


@serve.deployment
class Planner(_Loading):
    def __init__(self, planner_bundle: str, actor_bundle: str, depth_model: str | None = None, bf16: bool = True,
                 max_batch_size: int = 8, batch_wait_timeout_s: float = 0.01, threads: int = 0):
        self.plan.set_max_batch_size(max_batch_size)
        self.plan.set_batch_wait_timeout_s(batch_wait_timeout_s)

        def load():
            import torch

            from empire.inference import load_planning

            if threads:
                torch.set_num_threads(threads)
            self.planning, meta = load_planning(planner_bundle, actor_bundle, depth_model, bf16=bf16)
            self.info = {"planner": planner_bundle, "planner_fingerprint": meta["fingerprint"],
                         "condition": self.planning.condition, "depth_model": depth_model,
                         "device": str(self.planning.decoder.device)}

        self._start(load, "planner")

    @serve.batch
    async def plan(self, rows: list[dict]) -> list[dict]:
        await self._wait()
        return await asyncio.to_thread(self._plan, rows)

    def _plan(self, rows: list[dict]) -> list[dict]:
        started = time.perf_counter()
        rows = self.planning.depth(rows)
        depth = time.perf_counter()
        out = self.planning(rows)
        done = time.perf_counter()
        n = len(rows)
        return [{"plan": out.text[i], "closed": out.closed[i], "hidden": out.hidden[i].float().cpu().numpy(),
                 "depth_features": rows[i]["depth_features"], "condition": self.planning.condition, "batch": n,
                 "seconds": {"depth": (depth - started) / n, "plan": (done - depth) / n}} for i in range(n)]


@serve.deployment
class Actor(_Loading):
    def __init__(self, actor_bundle: str, mano_dir: str, euler_steps: int | None = None, cfg_scale: float | None = None,
                 max_batch_size: int = 8, batch_wait_timeout_s: float = 0.01, threads: int = 0):
        self.act.set_max_batch_size(max_batch_size)
        self.act.set_batch_wait_timeout_s(batch_wait_timeout_s)
        self.steps, self.cfg_scale = euler_steps, cfg_scale

        def load():
            import torch

            from empire.inference import load_acting

            if threads:
                torch.set_num_threads(threads)
            self.acting = load_acting(actor_bundle, mano_dir)
            self.info = {"actor": actor_bundle, "representation": self.acting.actor.cfg.representation,
                         "euler_steps": euler_steps or self.acting.actor.cfg.euler_steps,
                         "cfg_scale": self.acting.actor.cfg.cfg_scale if cfg_scale is None else cfg_scale}

        self._start(load, "actor")

    @serve.batch
    async def act(self, requests: list[dict]) -> list[dict]:
        await self._wait()
        return await asyncio.to_thread(self._act, requests)

    def _act(self, requests: list[dict]) -> list[dict]:
        import torch

        out: list[dict | None] = [None] * len(requests)
        by_k: dict[int, list[int]] = {}
        for i, r in enumerate(requests):  # one sampler call per K in the batch
            by_k.setdefault(r["k"], []).append(i)
        for k, index in by_k.items():
            started = time.perf_counter()
            rows = [requests[i]["row"] for i in index]
            hidden = [torch.from_numpy(requests[i]["hidden"]) for i in index]
            states, joints, deployable = self.acting(rows, hidden, k, self.steps, self.cfg_scale,
                                                     [requests[i]["seed"] for i in index])
            seconds = (time.perf_counter() - started) / len(index)
            for j, i in enumerate(index):
                out[i] = {"states": states[j], "joints": joints[j], "deployable": int(deployable[j]),
                          "seconds": {"actor": seconds}, "batch": len(index)}
        return out


# FastAPI's own /docs and /redoc load their scripts and styles from a CDN (blank offline); these
# serve them from the package, under /static-offline-docs/. No online validator either.
app = FastAPIOffline(title="EMPIRE", version="1", swagger_ui_parameters={"validatorUrl": None},
                     description="Egocentric two-hand motion forecasting: plan, then act (docs/SERVING.md).")


@serve.deployment
@serve.ingress(app)
class Forecaster:
    def __init__(self, planner, actor, limits: dict | None = None, info: dict | None = None):
        self.planner, self.actor = planner, actor
        self.limits = Limits(**(limits or {}))
        self.info = info or {}
        self.ready = False  # once both models are up they stay up: no status calls per request after that

    async def _statuses(self) -> list[dict]:
        statuses = list(await asyncio.gather(self.planner.status.remote(), self.actor.status.remote()))
        self.ready = all(s["state"] == "ready" for s in statuses)
        return statuses

    @app.get("/healthz")
    async def healthz(self):
        statuses = await self._statuses()
        waiting = [s for s in statuses if s["state"] != "ready"]
        if waiting:
            reason = "; ".join(s.get("reason") or f"{s['name']} is loading" for s in waiting)
            return JSONResponse({"status": waiting[0]["state"], "reason": reason}, status_code=503)
        return {"status": "ok"}

    @app.get("/v1/info")
    async def info(self):
        return {"models": await self._statuses(), "limits": self.limits.__dict__, **self.info}

    @app.get("/", response_class=HTMLResponse)
    async def page(self):
        return HTMLResponse(PAGE.read_text())

    @app.post("/v1/forecast")
    async def forecast(self, request: Request):
        started = time.perf_counter()
        try:
            body = await self._body(request)
            row, options = parse_forecast(body, self.limits)
        except ApiError as e:
            return JSONResponse(e.body(), status_code=e.status)
        statuses = [] if self.ready else await self._statuses()
        if not self.ready:
            return JSONResponse({"error": "; ".join(s.get("reason") or f"{s['name']} is loading" for s in statuses
                                                     if s["state"] != "ready"), "field": None}, status_code=503)
        parsed = time.perf_counter()
        planned = await self.planner.plan.remote(row)
        acted = await self.actor.act.remote({"row": {**row, "depth_features": planned["depth_features"]},
                                             "hidden": planned["hidden"], "k": options["num_samples"],
                                             "seed": options["seed"]})
        seconds = {"validate": parsed - started, **planned["seconds"], **acted["seconds"]}

        def encode() -> bytes:  # json.dumps directly: FastAPI's encoder walks 100k floats 3x slower
            answer = forecast_answer(row, planned, acted, {**seconds, "total": time.perf_counter() - started},
                                     options["arrays"])
            return json.dumps(answer).encode()

        return Response(await asyncio.to_thread(encode), media_type="application/json")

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


def _resolve(path: str | None) -> str | None:
    """A local path, made absolute (the replicas run elsewhere); a hub id or a filesystem URI (each
    replica copies it to its node once: empire.storage.local_copy) is left as it is."""
    if not path:
        return None
    if is_uri(path):
        return path
    local = Path(path).expanduser()
    return str(local.resolve()) if local.exists() or local.is_absolute() or path.startswith(".") else path


def build_app(args: dict) -> serve.Application:
    """The application from the `args` of a Serve config (serve/config.yaml):
    planner, actor, mano_dir, depth_model; per deployment replicas, batch size, batch wait,
    CPUs and GPUs per replica; request limits; the sampler's steps and guidance."""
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
    limits = {"observation_width": observation_width(planner_bundle), **args.get("limits", {})}

    def options(name: str) -> dict:
        part = args.get(name, {})
        return {"num_replicas": part.get("replicas", 1),
                "ray_actor_options": {"num_cpus": part.get("cpus", 1), "num_gpus": part.get("gpus", 0)}}

    def batching(name: str) -> dict:
        part = args.get(name, {})
        return {"max_batch_size": part.get("max_batch_size", 8), "batch_wait_timeout_s": part.get("batch_wait_s", 0.01),
                "threads": part.get("threads", 0)}

    planner = Planner.options(**options("planner_deployment")).bind(
        planner_bundle, actor_bundle, depth_model, args.get("bf16", True), **batching("planner_deployment"))
    actor = Actor.options(**options("actor_deployment")).bind(
        actor_bundle, mano_dir, args.get("euler_steps"), args.get("cfg_scale"), **batching("actor_deployment"))
    ingress = args.get("ingress", {})
    return Forecaster.options(num_replicas=ingress.get("replicas", 1),
                              ray_actor_options={"num_cpus": ingress.get("cpus", 0.1)}).bind(
        planner, actor, limits, {"planner": planner_bundle, "actor": actor_bundle, "mano_dir": mano_dir,
                                 "depth_model": depth_model})
