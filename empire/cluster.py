"""What a job will ask Ray for, checked against what the cluster has, before any work.

A Ray job whose workers or actors can never be placed waits forever ("pending: 1 CPU"); instead
`require(...)` refuses at once with the numbers and the overrides that would fit. A cluster that
autoscales can still grow: set EMPIRE_WAIT_FOR_RESOURCES=1 and the job only logs what it waits for.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass

from empire.errors import UserError

logger = logging.getLogger("empire.cluster")


class InsufficientResources(UserError):
    """The cluster cannot place what the job asks for; `overrides` would make it fit."""

    def __init__(self, message: str, overrides: dict[str, str] | None = None):
        super().__init__(message)
        self.overrides = dict(overrides or {})


@dataclass(frozen=True)
class Demand:
    what: str  # what asks, e.g. "stage1.resources"
    count: int  # workers or actors
    cpus: float  # per worker
    gpus: float = 0.0
    keys: tuple[str, str, str] = ("", "", "")  # the overrides that set count, cpus, gpus

    @classmethod
    def of(cls, resources, what: str) -> Demand:
        """From a `Resources` config section named `what` ("stage1.resources")."""
        return cls(what, resources.workers, resources.cpus, resources.gpus,
                   (f"{what}.workers", f"{what}.cpus", f"{what}.gpus"))



# What each job asks Ray for at once, from its config: the one place the jobs (and the
# cluster-config test, tests/test_cluster.py) read it from. The training stages' data stream
# tasks: Stage I reads Parquet (1 CPU), Stage II joins windows and plans (0.25 CPU); none with
# `cache_shard`, where each worker reads the train set itself.
DATA_STREAM_CPUS = {"stage1": 1.0, "stage2": 0.25}
# The batch jobs' shard-reading tasks (empire.data.parts.shard_stream).
READ_CPUS = 1.0


def actor_pool(size: int, max_size: int = 0):
    """A Ray Data actor pool of `size` actors, autoscaling up to `max_size` when that is larger
    (`*.resources.max_workers`, `data.*_workers_max`). `require` checks the `size` actors that
    must fit at once; Ray Data adds the others while the pool's input queues and the cluster
    has room."""
    import ray.data

    if max_size > size:
        return ray.data.ActorPoolStrategy(min_size=size, max_size=max_size)
    return ray.data.ActorPoolStrategy(size=size)


def job_demands(job: str, cfg) -> list[Demand]:
    """`job` is a script name under jobs/ without `.py` (build_dataset, stage1, stage2, plan_cache, evaluate)."""
    if job == "build_dataset":
        d = cfg.data
        return [Demand("the read tasks", 1, d.cpus_per_actor, 0, ("", "data.cpus_per_actor", "")),
                Demand("the MANO fit pool", d.fit_workers, d.cpus_per_actor, 0,
                       ("data.fit_workers", "data.cpus_per_actor", "")),
                Demand("the depth pool", d.depth_workers, d.cpus_per_actor, d.depth_gpus,
                       ("data.depth_workers", "data.cpus_per_actor", "data.depth_gpus"))]
    if job in DATA_STREAM_CPUS:
        stage = getattr(cfg, job)
        stream = [] if stage.cache_shard else [Demand(f"{job}'s data stream", 1, DATA_STREAM_CPUS[job])]
        return [Demand.of(stage.resources, f"{job}.resources"), *stream]
    from empire.annotate.backends import HTTP_CLIENT_CPUS, PROCESSOR_BACKENDS

    if job == "annotate" and cfg.annotate.backend in PROCESSOR_BACKENDS:
        # Three Ray Data LLM processors at once (empire.annotate.chain), one per step, and the
        # tasks that read the frames in place of the annotation pool.
        a = cfg.annotate
        if a.backend == "vllm":
            per_step = [Demand(f"the {s} step's vLLM engines", a.vllm_engines, 1.0, 1.0, ("annotate.vllm_engines", "", ""))
                        for s in ("caption", "plan", "consistency")]
        else:
            per_step = [Demand(f"the {s} step's HTTP clients", a.max_concurrency, HTTP_CLIENT_CPUS, 0,
                               ("annotate.max_concurrency", "", "")) for s in ("caption", "plan", "consistency")]
        return [Demand("the read tasks", 1, READ_CPUS),
                Demand("the frame tasks", 1, a.resources.cpus, 0, ("", "annotate.resources.cpus", "")), *per_step]
    if job in ("plan_cache", "evaluate", "annotate"):
        section = "eval" if job == "evaluate" else job
        return [Demand.of(getattr(cfg, section).resources, f"{section}.resources"),
                Demand("the read tasks", 1, READ_CPUS)]
    raise ValueError(f"no resource demands known for job {job!r}")


def _nodes() -> list[dict[str, float]]:
    """The alive nodes' resources. Connected to Ray, or with a cluster to join (RAY_ADDRESS,
    `ray job submit`, a running `ray start`), the cluster's; otherwise the one local node that
    `ray.init()` would start, without starting it: a job refused at its checks starts nothing."""
    import ray

    if not ray.is_initialized():
        try:
            from ray._private.services import find_bootstrap_address
            from ray._private.utils import get_num_cpus

            joining = bool(os.environ.get("RAY_ADDRESS")) or bool(find_bootstrap_address(None))
        except Exception:  # noqa: BLE001 - Ray's internals moved: ask the cluster itself
            joining = True
        if not joining:
            import torch

            return [{"CPU": float(get_num_cpus()), "GPU": float(torch.cuda.device_count())}]
        # Connected only to ask, quietly (a refusal stays one line): the job connects again with
        # its own options (log_to_driver).
        ray.init(log_to_driver=False, logging_level=logging.WARNING)
        try:
            return [n["Resources"] for n in ray.nodes() if n.get("Alive")]
        finally:
            ray.shutdown()
    return [n["Resources"] for n in ray.nodes() if n.get("Alive")]


def require(demands: list[Demand], job: str) -> None:
    """Refuse (InsufficientResources) when `demands`, all at once, cannot fit the alive nodes:
    one line per shortfall, then one command line with every override that makes it fit."""
    problems, overrides = shortfalls(demands, _nodes())
    if not problems:
        return
    if os.environ.get("EMPIRE_WAIT_FOR_RESOURCES") == "1":
        logger.warning("%s: %s; waiting for the cluster to grow (EMPIRE_WAIT_FOR_RESOURCES=1)", job, "; ".join(problems))
        return
    lines = list(problems)
    if len(problems) > 1 and overrides:
        lines.append(f"all of these at once: {fitting_command(overrides)}")
    lines[-1] += " (or set EMPIRE_WAIT_FOR_RESOURCES=1 where the cluster autoscales)"
    raise InsufficientResources("\n".join(lines), overrides)


def preflight(checks, job: str, cfg, needed: bool = True, script: str = "") -> None:
    """A job's last check before any work: what it will ask the cluster for (when it has work to
    do, or when other checks failed, so that every shortfall is named at once), then every
    shortfall `checks` (empire.errors.Checks) found, raised together."""
    if needed or checks.failed:
        with checks:
            require(job_demands(job, cfg), script or f"jobs/{job}.py")
    checks.raise_any()


def fitting_command(overrides: dict[str, str], argv: list[str] | None = None) -> str:
    """This job's command line (sys.argv) with `overrides` in place of what it set for those keys."""
    import shlex
    import sys

    argv = list(sys.argv if argv is None else argv)
    kept = [a for a in argv[1:] if a.split("=", 1)[0] not in overrides or a.startswith("-")]
    return " ".join(shlex.quote(a) for a in ["python", argv[0], *kept, *(f"{k}={v}" for k, v in overrides.items())])


def misfits(demands: list[Demand], nodes: list[dict[str, float]]) -> list[str]:
    """Why `demands`, all at once, cannot be placed on `nodes` (Ray resource dicts), with the
    overrides that would fit; empty when they fit. Also checks a cluster config before it exists."""
    return shortfalls(demands, nodes)[0]


def _number(value: float) -> str:
    return f"{value:.2f}".rstrip("0").rstrip(".")


def shortfalls(demands: list[Demand], nodes: list[dict[str, float]]) -> tuple[list[str], dict[str, str]]:
    """(every reason `demands` cannot be placed on `nodes`, the overrides that fix them all). A
    worker must fit on one node (GPUs first: a node without them runs it on CPU), then all of
    them at once on the cluster, with the per-worker fixes applied."""
    from dataclasses import replace

    problems: list[str] = []
    overrides: dict[str, str] = {}
    fitted = []
    for d in demands:  # one worker must fit on one node
        workers_n, cpus_n, gpus_n = d.keys
        if d.gpus and not any(n.get("GPU", 0) >= d.gpus and n.get("CPU", 0) >= d.cpus for n in nodes):
            problems.append(f"{d.what} asks {d.gpus:g} GPU per worker and no node has it (set {gpus_n}=0 to run on CPU)")
            if gpus_n:
                overrides[gpus_n] = "0"
            d = replace(d, gpus=0.0)
        if not any(n.get("CPU", 0) >= d.cpus and n.get("GPU", 0) >= d.gpus for n in nodes):
            biggest = max((n.get("CPU", 0) for n in nodes), default=0)
            problems.append(f"{d.what} asks {d.cpus:g} CPU per worker, the largest node has {biggest:g} "
                            f"(set {cpus_n}={biggest:g} or less)")
            if cpus_n:
                overrides[cpus_n] = f"{biggest:g}"
            d = replace(d, cpus=biggest)
        fitted.append(d)
    total_cpu = sum(n.get("CPU", 0.0) for n in nodes)
    total_gpu = sum(n.get("GPU", 0.0) for n in nodes)
    cpus = sum(d.count * d.cpus for d in fitted)
    gpus = sum(d.count * d.gpus for d in fitted)
    if cpus > total_cpu + 1e-9 or gpus > total_gpu + 1e-9:
        asks = " + ".join(f"{d.what} {d.count} x ({d.cpus:g} CPU" + (f", {d.gpus:g} GPU)" if d.gpus else ")")
                          for d in fitted)
        fits: dict[str, str] = {}
        for d in fitted:
            workers_n = d.keys[0]
            others_cpu = cpus - d.count * d.cpus
            others_gpu = gpus - d.count * d.gpus
            limits = [math.floor((total_cpu - others_cpu) / d.cpus + 1e-9) if d.cpus else d.count,
                      math.floor((total_gpu - others_gpu) / d.gpus + 1e-9) if d.gpus else d.count]
            if min(limits) >= 1 and workers_n:
                fits[workers_n] = str(min(d.count, min(limits)))
        if not fits and cpus > total_cpu:  # no one pool can shrink enough: give every worker less CPU
            factor = total_cpu / cpus
            for d in fitted:
                key = d.keys[1]
                if key and d.cpus:
                    value = math.floor(d.cpus * factor / 0.05 + 1e-9) * 0.05
                    if value > 0:
                        fits[key] = _number(min(float(fits.get(key, value)), value))
        hint = f"; for example {' '.join(f'{k}={v}' for k, v in fits.items())}" if fits else ""
        first = next(iter(fits.items()), None)  # one of the alternatives goes into the combined command
        if first:
            overrides[first[0]] = first[1]
            if first[0].endswith(".cpus"):  # every pool's CPUs scaled together
                overrides.update(fits)
        problems.append(f"{'with that, ' if problems else ''}it asks {asks} = {cpus:g} CPU, {gpus:g} GPU at once; "
                        f"the cluster has {total_cpu:g} CPU, {total_gpu:g} GPU{hint}")
    return problems, overrides
