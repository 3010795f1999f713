"""Torch device and precision selection shared by every entry point.

`VISMPC_CPU_ISA=avx2` makes vismpc treat this CPU as an AVX2-only one (no native bf16, no fused
oneDNN paths) and caps oneDNN at AVX2 too (`ONEDNN_MAX_CPU_ISA`, unless set): the fallback paths
of an older x86-64 CPU, testable on a newer one. Set it before torch runs its first oneDNN op.
"""

import functools
import os
from pathlib import Path

import torch

from vismpc.errors import ConfigError


def resolve_device(name: str = "auto") -> torch.device:
    """Maps 'auto' | 'cpu' | 'cuda' | 'cuda:N' to a torch.device; 'auto' picks CUDA when present."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise ConfigError(f"unknown device {name!r}: use auto, cpu, cuda or cuda:N") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} asked for but CUDA is not available here")
    return device


if os.environ.get("VISMPC_CPU_ISA", "").lower() == "avx2":
    os.environ.setdefault("ONEDNN_MAX_CPU_ISA", "AVX2")


def cpu_isa_limited() -> bool:
    """Whether `VISMPC_CPU_ISA=avx2` asks for the AVX2-only fallback paths."""
    return os.environ.get("VISMPC_CPU_ISA", "").lower() == "avx2"


_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
PRECISIONS = ("auto", "fp32", "bf16")


@functools.cache
def cpu_has_native_bf16() -> bool:
    """Whether this CPU does bf16 matrix work in hardware (AMX or AVX512-BF16, read from
    /proc/cpuinfo; never under `VISMPC_CPU_ISA=avx2`); without it oneDNN emulates bf16 and it runs
    ~3x slower than fp32 (and some of its fused bf16 ops do not exist)."""
    if cpu_isa_limited():
        return False
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, device: torch.device | str = "cpu") -> str:
    """'auto' -> 'bf16' where it is fast (CUDA with bf16 support, a CPU with native bf16), else
    'fp32'; 'fp32' and 'bf16' are returned as given."""
    if precision not in PRECISIONS:
        raise ConfigError(f"unknown precision {precision!r}: use {', '.join(PRECISIONS)}")
    if precision != "auto":
        return precision
    device = torch.device(device)
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if device.type == "cpu" and cpu_has_native_bf16() else "fp32"


def precision_dtype(precision: str, device: torch.device | str = "cpu") -> torch.dtype:
    """torch dtype for 'fp32' | 'bf16' | 'auto' (see `resolve_precision`)."""
    return _DTYPES[resolve_precision(precision, device)]


def cpu_op_works(fn, *args) -> bool:
    """Whether `fn(*args)` runs on this CPU: the probe for an op (e.g. a fused oneDNN kernel) that
    exists only for some instruction sets and dtypes; call it with the dtype and shapes to be run.
    False under `VISMPC_CPU_ISA=avx2`."""
    if cpu_isa_limited():
        return False
    try:
        fn(*args)
    except (RuntimeError, NotImplementedError):
        return False
    return True
