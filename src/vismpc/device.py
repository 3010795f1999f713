"""Torch device and precision selection shared by every entry point.

`VISMPC_CPU_ISA=avx2` makes vismpc treat this CPU as an AVX2-only one (no native bf16, no fused
oneDNN paths) and caps oneDNN at AVX2 too (`ONEDNN_MAX_CPU_ISA`, unless set): the fallback paths
of an older x86-64 CPU, testable on a newer one. Set it before torch runs its first oneDNN op.
"""

import functools
import os
import platform
from pathlib import Path

import torch

from vismpc.errors import ConfigError

# the SIMD flags that decide fp32/bf16 speed, as /proc/cpuinfo names them
CPU_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512_vnni", "avx512_bf16",
             "avx512_fp16", "amx_tile", "amx_bf16", "amx_int8")


@functools.cache
def describe_machine() -> dict:
    """{"cpu": model name, "flags": its `CPU_FLAGS`, "cores", "gpu": CUDA device or None, "torch": version}
    of this machine: what every speed figure and trained model names as where it was made."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        info = ""
    fields: dict[str, str] = {}
    for line in info.splitlines():  # the first processor's entries
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    cpu = fields.get("model name") or platform.processor() or platform.machine()
    flags = [f for f in CPU_FLAGS if f in set(fields.get("flags", "").split())]
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return {"cpu": cpu, "flags": flags, "cores": os.cpu_count(), "gpu": gpu, "torch": torch.__version__}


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
