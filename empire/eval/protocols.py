"""The evaluation's named samplers (docs/EVALUATION.md, "Protocols"): the paper's and the public
evaluation script's, scored side by side in one run on the same windows, plans and seeds.

The configured sampler (`eval.euler_steps`, `eval.cfg_scale`) is metrics.json's top level, as
always; every name in `eval.protocols` is a block of metrics.json's `protocols` with its
settings written beside its scores. A name whose settings are the configured sampler's is not
sampled twice: its block is the top level's.
"""

from __future__ import annotations

PROTOCOLS = {
    # Experiment, Evaluation Protocol; App. Inference Cost: 4 Euler steps, no guidance mentioned.
    "paper": {"euler_steps": 4, "cfg_scale": 0.0,
              "source": "the paper: 4 Euler steps, no classifier-free guidance"},
    # github wangwen-banban/EMPIRE scripts/eval_mse.py:286,288, which replace the config's 4 steps
    # (docs/FIDELITY.md row 40); guidance only acts above 1 there, as here.
    "public": {"euler_steps": 10, "cfg_scale": 5.0,
               "source": "the public evaluation script (scripts/eval_mse.py:286,288): 10 Euler steps, guidance 5"},
}


def check(names) -> tuple[str, ...]:
    """`eval.protocols` -> its names, each a key of PROTOCOLS, each once."""
    names = tuple(names)
    unknown = [n for n in names if n not in PROTOCOLS]
    if unknown or len(set(names)) != len(names):
        raise ValueError(f"eval.protocols must name each of {sorted(PROTOCOLS)} at most once, got {list(names)}")
    return names


def configured_name(euler_steps: int, cfg_scale: float) -> str:
    """The configured sampler's name: the named protocol with its settings, else `configured`."""
    return next((n for n, p in PROTOCOLS.items() if (p["euler_steps"], p["cfg_scale"]) == (euler_steps, cfg_scale)),
                "configured")


def extra(names, euler_steps: int, cfg_scale: float) -> dict[str, dict]:
    """The named protocols to sample besides the configured one: name -> {euler_steps, cfg_scale}."""
    return {n: {"euler_steps": PROTOCOLS[n]["euler_steps"], "cfg_scale": PROTOCOLS[n]["cfg_scale"]}
            for n in check(names) if n != configured_name(euler_steps, cfg_scale)}


def settings(name: str, euler_steps: int, cfg_scale: float) -> dict:
    """What a block of metrics.json `protocols` says of its sampler."""
    source = PROTOCOLS[name]["source"] if name in PROTOCOLS else "eval.euler_steps and eval.cfg_scale as configured"
    return {"euler_steps": euler_steps, "cfg_scale": cfg_scale, "source": source}


def others(metrics: dict) -> dict[str, dict]:
    """A metrics.json's `protocols` blocks other than the configured sampler's (its top level),
    those that scored a window."""
    main = configured_name(metrics.get("euler_steps"), metrics.get("cfg_scale"))
    return {n: b for n, b in metrics.get("protocols", {}).items() if n != main and b["num_windows"]}
