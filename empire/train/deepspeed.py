"""The DeepSpeed configuration of a training stage, from `TrainConfig` and the stage's batch.

Global batch = micro batch x gradient accumulation x workers (the paper's Stage I: 2 x 4 x 8 =
64); a global batch the product cannot reach is an error, not a silent change. bf16 on GPU,
fp32 on CPU (CPU bf16 matmuls are slow and gloo is the backend there). The optimizer is a
torch AdamW built by the caller: DeepSpeed's fused/CPU Adam would compile an extension op at
start-up (about a minute on 2 cores, g++ and ninja) and adds nothing at this scale.
"""

from __future__ import annotations

from empire.config.training import TrainConfig


def import_deepspeed():
    """`import deepspeed`, without the MLflow import it makes on the way. DeepSpeed's config
    module imports its autotuner, which tries `import mlflow` to log autotuning experiments
    (deepspeed/autotuning/autotuner.py): about 2.5 s of a core in every training worker that
    logs nothing (every rank but 0; rank 0 imports MLflow itself). The autotuner is DeepSpeed's
    launcher's (`deepspeed --autotuning`), which the jobs never run; `deepspeed.initialize` and
    the engine do not read its flag. A process that has MLflow already keeps it as it is."""
    import sys

    hidden = "mlflow" not in sys.modules
    if hidden:
        sys.modules["mlflow"] = None  # `import mlflow` raises ImportError (as if not installed)
    try:
        import deepspeed
    finally:
        if hidden and sys.modules.get("mlflow", 0) is None:
            del sys.modules["mlflow"]
    return deepspeed


def skip_cpu_inference_ops() -> None:
    """Before the first `deepspeed.initialize` of a CPU worker. DeepSpeed's torch backend then
    JIT-compiles its shared-memory all-reduce op (`deepspeed_shm_comm`): 42 s of both cores at
    the first start on a machine (measured here; the op is cached in ~/.cache/torch_extensions),
    after a probe of every op's compiler at every start. The op serves only
    `deepspeed.comm.inference_all_reduce` (tensor-parallel inference), which training never
    calls: ZeRO reduces through torch.distributed (gloo on CPU). `deepspeed.ops.__compatible_ops__`
    is what that build asks (deepspeed/comm/torch.py, `build_shm_op`, its only reader); naming
    the op incompatible skips the probe and the build, and the engine is the same."""
    import deepspeed.ops

    deepspeed.ops.__compatible_ops__ = {"deepspeed_shm_comm": False}


MUON = "deepspeed.runtime.zero.muon.muon_optimizer"


def import_muon_uncompiled() -> None:
    """Before the first `deepspeed.initialize` with ZeRO. The engine's optimizer check (and each
    ZeRO stage's set-up) imports DeepSpeed's Muon optimizer module to ask whether the optimizer is
    one (ours is torch's AdamW), and that module decorates three kernels with `torch.compile` at
    import. The first decoration imports torch's inductor: 1.0-1.4 s of a core in every training worker
    at every start, before any step (measured here; the engine's whole start-up is 1.4-2.2 s).
    Imported first with `torch.compile` deferred to a kernel's first call, the module is the same
    for every question asked of it, and a kernel that is ever called is compiled then, with the
    same arguments (`torch.compile` compiles at the first call anyway)."""
    import functools
    import importlib
    import sys

    import torch

    if MUON in sys.modules:
        return
    compile_now = torch.compile

    def compile_later(model=None, **options):
        if model is None:  # `@torch.compile(...)`: the decorator
            return functools.partial(compile_later, **options)
        compiled = None

        @functools.wraps(model)
        def first_call_compiles(*args, **kwargs):
            nonlocal compiled
            if compiled is None:
                compiled = compile_now(model, **options)
            return compiled(*args, **kwargs)

        return first_call_compiles

    torch.compile = compile_later
    try:
        importlib.import_module(MUON)
    finally:
        torch.compile = compile_now


def gradient_accumulation(global_batch: int, micro_batch: int, workers: int) -> int:
    per_step = micro_batch * workers
    if global_batch % per_step:
        raise ValueError(f"global_batch_size {global_batch} is not a multiple of micro batch {micro_batch} "
                         f"x {workers} workers; change one of them")
    return global_batch // per_step


def deepspeed_config(train: TrainConfig, global_batch: int, micro_batch: int, workers: int, on_gpu: bool) -> dict:
    if train.zero_stage not in (0, 1, 2, 3):
        raise ValueError(f"train.zero_stage must be 0, 1, 2 or 3, got {train.zero_stage}")
    config = {
        "train_micro_batch_size_per_gpu": micro_batch,
        "gradient_accumulation_steps": gradient_accumulation(global_batch, micro_batch, workers),
        "train_batch_size": global_batch,
        "gradient_clipping": train.grad_clip,
        "zero_optimization": {"stage": train.zero_stage},
        "zero_allow_untested_optimizer": True,  # the torch AdamW above
        "bf16": {"enabled": bool(on_gpu and train.bf16)},
        "steps_per_print": 10**9,  # progress goes to MLflow and the job log instead
        "wall_clock_breakdown": False,
    }
    if train.zero_stage == 3:
        # The export gathers full weights itself (deepspeed.zero.GatheredParameters).
        config["zero_optimization"].update({"stage3_gather_16bit_weights_on_model_save": False})
    return config
