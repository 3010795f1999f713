"""Typed action specs: continuous dimensions with bounds plus discrete dimensions with choices.

An action is a float vector `[A]`. Continuous dimension `i` lies in `[low_i, high_i]`; a discrete
dimension (e.g. a gripper open/close) takes one of a few allowed float values, e.g. `(-1, 1)`.
Planners sample continuous dimensions from Gaussians and discrete ones from categoricals.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from vismpc.errors import ConfigError


@dataclass(frozen=True)
class Continuous:
    """A continuous action dimension bounded to `[low, high]`."""

    low: float
    high: float

    def __post_init__(self) -> None:
        if not self.low < self.high:
            raise ConfigError(f"continuous action bounds need low < high, got [{self.low}, {self.high}]")


@dataclass(frozen=True)
class Discrete:
    """A discrete action dimension taking one of `values` (e.g. gripper `(-1.0, 1.0)`)."""

    values: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.values) < 1 or len(set(self.values)) != len(self.values):
            raise ConfigError(f"a discrete action dimension needs distinct values, got {self.values}")


@dataclass(frozen=True)
class ActionSpec:
    """The action space: one entry per action dimension, in order. absolute: the actions are
    position targets rather than velocities or forces, so "no new command" means holding the last
    target (the warm start pads with it) rather than the centre of the range."""

    dims: tuple[Continuous | Discrete, ...]
    absolute: bool = False

    def __post_init__(self) -> None:
        if len(self.dims) == 0:
            raise ConfigError("an action spec needs at least one dimension")

    @classmethod
    def box(cls, low: Sequence[float], high: Sequence[float]) -> ActionSpec:
        """All-continuous spec from per-dimension bounds."""
        if len(low) != len(high):
            raise ConfigError(f"low has {len(low)} entries but high has {len(high)}")
        return cls(tuple(Continuous(float(lo), float(hi)) for lo, hi in zip(low, high, strict=False)))

    @classmethod
    def from_space(cls, space, absolute: bool = False) -> ActionSpec:
        """Spec of a gymnasium `Box` (continuous), `Discrete` (values start..start+n-1, one dim) or a
        `Tuple` of them, flattened in order (e.g. the gripper's (Box [3], Discrete(2)) -> 3 continuous
        dims and one discrete, as the env's step takes it flat). A Box must be bounded."""
        import gymnasium
        import numpy as np

        if isinstance(space, gymnasium.spaces.Box):
            if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
                raise ConfigError(f"cannot plan over an unbounded Box action space {space}: the planners sample "
                                  f"within bounds (wrap the env to clip its actions to a finite range)")
            return replace(cls.box(space.low.reshape(-1).tolist(), space.high.reshape(-1).tolist()), absolute=absolute)
        if isinstance(space, gymnasium.spaces.Discrete):
            return cls((Discrete(tuple(float(space.start + i) for i in range(space.n))),), absolute)
        if isinstance(space, gymnasium.spaces.Tuple):
            return cls(tuple(d for part in space.spaces for d in cls.from_space(part).dims), absolute)
        raise ConfigError(f"cannot plan over a {type(space).__name__} action space; use Box, Discrete or a "
                          f"Tuple of them")

    @property
    def size(self) -> int:
        """Number of action dimensions A."""
        return len(self.dims)

    @property
    def continuous_index(self) -> list[int]:
        return [i for i, d in enumerate(self.dims) if isinstance(d, Continuous)]

    @property
    def discrete_index(self) -> list[int]:
        return [i for i, d in enumerate(self.dims) if isinstance(d, Discrete)]

    def low(self, device=None, dtype=torch.float32) -> Tensor:
        """Lower bounds `[A]` (a discrete dimension's smallest value)."""
        return torch.tensor([_low(d) for d in self.dims], device=device, dtype=dtype)

    def high(self, device=None, dtype=torch.float32) -> Tensor:
        """Upper bounds `[A]` (a discrete dimension's largest value)."""
        return torch.tensor([_high(d) for d in self.dims], device=device, dtype=dtype)

    def centre(self, device=None, dtype=torch.float32) -> Tensor:
        """A neutral action `[A]`: mid-range for continuous dims, first allowed value for discrete."""
        return torch.tensor(
            [(d.low + d.high) / 2 if isinstance(d, Continuous) else d.values[0] for d in self.dims],
            device=device,
            dtype=dtype,
        )

    def choices(self, device=None, dtype=torch.float32) -> tuple[Tensor, Tensor]:
        """Discrete choices padded to a table: values `[D,V]` and a validity mask `[D,V]`."""
        disc = [self.dims[i] for i in self.discrete_index]
        width = max((len(d.values) for d in disc), default=1)
        values = torch.zeros(len(disc), width, device=device, dtype=dtype)
        valid = torch.zeros(len(disc), width, device=device, dtype=torch.bool)
        for j, d in enumerate(disc):
            values[j, : len(d.values)] = torch.tensor(d.values, dtype=dtype)
            values[j, len(d.values) :] = d.values[0]
            valid[j, : len(d.values)] = True
        return values, valid

    def snap(self, actions: Tensor) -> Tensor:
        """Discrete dims of `actions [...,A]` moved to the nearest allowed value (new tensor)."""
        out = actions.clone()
        idx = self.discrete_index
        if not idx:
            return out
        values, valid = self.choices(actions.device, actions.dtype)  # [D,V]
        x = actions[..., idx].unsqueeze(-1)  # [...,D,1]
        dist = (x - values).abs().masked_fill(~valid, float("inf"))
        out[..., idx] = torch.gather(values.expand(*x.shape[:-1], -1), -1, dist.argmin(-1, keepdim=True))[..., 0]
        return out

    def clip(self, actions: Tensor) -> Tensor:
        """`actions [...,A]` clamped to the bounds, discrete dims snapped to allowed values."""
        low, high = self.low(actions.device, actions.dtype), self.high(actions.device, actions.dtype)
        return self.snap(torch.maximum(torch.minimum(actions, high), low))

    def contains(self, actions: Tensor, atol: float = 1e-6) -> bool:
        """Whether every action in `[...,A]` is within bounds and on an allowed discrete value."""
        low, high = self.low(actions.device, actions.dtype), self.high(actions.device, actions.dtype)
        inside = bool(((actions >= low - atol) & (actions <= high + atol)).all())
        return inside and bool(((self.snap(actions) - actions).abs() <= atol).all())


def _low(d: Continuous | Discrete) -> float:
    return d.low if isinstance(d, Continuous) else min(d.values)


def _high(d: Continuous | Discrete) -> float:
    return d.high if isinstance(d, Continuous) else max(d.values)
