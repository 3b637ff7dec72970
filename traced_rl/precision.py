"""Where reduced precision can run, and a clear refusal where it cannot.

bfloat16 on the CPU is fast only on CPUs with native support (AVX-512 BF16 or AMX: Intel
Xeon Sapphire Rapids and later, AMD Zen 4 and later). Elsewhere torch emulates it, slower
than float32, and oneDNN has no bfloat16 LSTM at all: ``torch.autocast("cpu", torch.bfloat16)``
around an ``nn.LSTM`` fails with "could not create a primitive descriptor for the LSTM forward
propagation primitive" (seen on an AVX2-only AMD EPYC, torch 2.13). Asking for bfloat16 there
is refused when the module is built, not at the first batch of a long run.
"""

from __future__ import annotations

import torch

__all__ = ["bf16_supported", "check_autocast"]


def bf16_supported(device: torch.device | str = "cpu") -> bool:
    """Whether ``device`` runs bfloat16 natively: on CUDA, what torch reports; on the CPU,
    whether oneDNN has bfloat16 kernels for this CPU (AVX-512 BF16 or AMX)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return False


def check_autocast(dtype: torch.dtype | None, device: torch.device | str, what: str) -> None:
    """Refuse ``torch.autocast(device, dtype)`` for ``what`` where ``device`` cannot run it."""
    if dtype is None:
        return
    if dtype != torch.bfloat16:
        raise ValueError(f"{what}: autocast dtype must be torch.bfloat16 or None, got {dtype}")
    if not bf16_supported(device):
        hint = ("this CPU has neither AVX-512 BF16 nor AMX, so bfloat16 would be emulated (slower than "
                "float32) and oneDNN cannot run an LSTM in it" if torch.device(device).type == "cpu"
                else f"{device} does not support bfloat16")
        raise ValueError(f"{what}: bfloat16 was asked for, but {hint}; use float32 "
                         f"(precision=fp32 / atpl_bfloat16=false)")
