"""The device and dtype rule, written once: CUDA when there is one (unless a device is named),
bf16 there when asked, fp32 on the CPU (CPU bf16 matmuls are slow; None = the model's fp32)."""

from __future__ import annotations

import torch


def device_and_dtype(device: str | torch.device | None = None, bf16: bool = True) -> tuple[torch.device, torch.dtype | None]:
    device = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return device, (torch.bfloat16 if bf16 and device.type == "cuda" else None)
