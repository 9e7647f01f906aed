"""Device and precision choices, made once per run and recorded in its manifest."""

from __future__ import annotations

import platform
from functools import cache

import torch

from d2bc.errors import D2BCError

PRECISIONS = ("fp32", "bf16", "auto")  # auto: bf16 where the hardware has fast bf16


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise D2BCError(f"train.device = {name!r} but no CUDA device is available")
    return torch.device(name)


@cache
def cpu_has_fast_bf16() -> bool:
    """True on CPUs with AMX or AVX512-BF16 (Linux: read from /proc/cpuinfo)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = f.read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(name: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype, or None for plain fp32."""
    if name == "fp32":
        return None
    if name == "bf16":
        return torch.bfloat16
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    return torch.bfloat16 if cpu_has_fast_bf16() else None


def precision_name(name: str, device: torch.device) -> str:
    """What precision `name` resolves to on `device`: "fp32" or "bf16"."""
    return "fp32" if resolve_precision(name, device) is None else "bf16"


def describe(device: torch.device) -> str:
    """A human name for the device, e.g. "NVIDIA H100" or "Intel Xeon ... (2 threads)"."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        model = names[0] if names else model
    except OSError:
        pass
    return f"{model} ({torch.get_num_threads()} threads)"
