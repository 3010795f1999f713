"""The planner registry: a planner name -> its class, its config dataclass (the paper's defaults)
and whether the controller warm-starts it. A new planner is one class and one `register_planner`
call; `vismpc plan --planner NAME --set planner.x=...`, the suites and the page then reach it by name.

    from vismpc.planning import make_planner
    planner = make_planner("mppi", spec, {"horizon": 10, "samples": 500}, device="cpu", seed=0)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from vismpc.actions import ActionSpec
from vismpc.config import override
from vismpc.errors import ConfigError


@dataclass(frozen=True)
class PlannerEntry:
    """One registered planner: `cls(spec, config, device=..., seed=...)` with `config_cls()` the
    defaults; `warm_start`: the controller passes the previous plan shifted by one step."""

    name: str
    cls: type
    config_cls: type
    summary: str
    warm_start: bool = True

    def config(self, options: Mapping[str, Any] | None = None) -> Any:
        """The config: defaults, then `options` (keys are the config's fields; unknown ones fail)."""
        return override(self.config_cls(), dict(options or {}), f"planner {self.name}")

    def fields(self) -> set[str]:
        return {f.name for f in dataclasses.fields(self.config_cls)}


PLANNERS: dict[str, PlannerEntry] = {}


def register_planner(name: str, cls: type, config_cls: type, summary: str, warm_start: bool = True) -> PlannerEntry:
    """Adds a planner under `name` (which must be new); returns its entry."""
    if name in PLANNERS:
        raise ConfigError(f"planner {name!r} is registered twice")
    PLANNERS[name] = PlannerEntry(name, cls, config_cls, summary, warm_start)
    return PLANNERS[name]


def get_planner(name: str) -> PlannerEntry:
    """The registered planner `name`, else a one-line error listing the choices."""
    if name not in PLANNERS:
        raise ConfigError(f"unknown planner {name!r}: choose one of {', '.join(PLANNERS)}")
    return PLANNERS[name]


def planner_names() -> list[str]:
    return list(PLANNERS)


def make_planner(name: str, spec: ActionSpec, options: Mapping[str, Any] | None = None,
                 device: torch.device | str = "cpu", seed: int = 0):
    """A planner `name` over actions `spec` with its config's `options` (e.g. {"horizon": 5})."""
    entry = get_planner(name)
    return entry.cls(spec, entry.config(options), device=device, seed=seed)
