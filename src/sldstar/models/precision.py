"""Training precision: ``trainer.precision=auto`` picks bfloat16 mixed precision where the device runs it natively.

Lightning's ``precision`` accepts ``32-true``, ``bf16-mixed``, ``16-mixed``, ...; ``auto`` is ours and resolves
here, once, before the Trainer is built. bfloat16 autocast on a CPU without native bf16 instructions (AVX512-BF16
or AMX) is emulated and slower than float32, so ``auto`` stays float32 there.
"""

from __future__ import annotations

import torch

AUTO = "auto"


def bf16_supported(device_type: str) -> bool:
    """Whether ``device_type`` ("cpu" or "cuda") runs bfloat16 matrix kernels natively."""
    if device_type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device_type == "cpu":
        return torch.backends.mkldnn.is_available() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return False


def resolve_precision(precision, accelerator: str) -> str:
    """Lightning's ``precision`` for ``trainer.precision`` (``auto`` or any Lightning value, returned as is).

    ``auto``: ``bf16-mixed`` where :func:`bf16_supported`, else ``16-mixed`` on a GPU, ``32-true`` on a CPU.
    ``accelerator`` is ``trainer.accelerator`` (``cpu``, ``gpu``, ``cuda`` or ``auto``).
    """
    if str(precision) != AUTO:
        return precision
    on_gpu = accelerator in ("gpu", "cuda") or (accelerator == "auto" and torch.cuda.is_available())
    if on_gpu:
        return "bf16-mixed" if bf16_supported("cuda") else "16-mixed"
    return "bf16-mixed" if bf16_supported("cpu") else "32-true"
