"""Torch device and precision selection shared by every entry point."""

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


_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def precision_dtype(precision: str) -> torch.dtype:
    """torch dtype for 'fp32' | 'bf16'."""
    if precision not in _DTYPES:
        raise ConfigError(f"unknown precision {precision!r}: use fp32 or bf16")
    return _DTYPES[precision]
