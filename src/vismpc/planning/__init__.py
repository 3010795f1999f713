"""Batched optimisers over action sequences `[B,H,A]`: CEM, MPPI, random and gradient shooting.

Planners know nothing of images or models: they call an objective `[B,H,A] -> [B]` (lower is
better) and return the best sequence `[H,A]`. Every planner takes an `ActionSpec` (bounds and
discrete choices), a config dataclass with the papers' defaults, a device and a torch.Generator.
Each is registered by name (`vismpc.planning.registry`): `make_planner("cem", spec, {"horizon": 5})`.
"""

from collections.abc import Callable
from typing import Protocol

from torch import Tensor

from vismpc.actions import ActionSpec
from vismpc.planning.cem import CEMConfig, CEMPlanner
from vismpc.planning.common import PlannerBase, make_generator, shift_plan
from vismpc.planning.icem import ICEMConfig, ICEMPlanner, colored_noise
from vismpc.planning.mppi import MPPIConfig, MPPIPlanner
from vismpc.planning.registry import (
    PLANNERS,
    PlannerEntry,
    get_planner,
    make_planner,
    planner_names,
    register_planner,
)
from vismpc.planning.shooting import (
    GradientShootingConfig,
    GradientShootingPlanner,
    RandomShootingConfig,
    RandomShootingPlanner,
    UniformActionsConfig,
)


class Planner(Protocol):
    """What the MPC controller needs of a planner: its action spec (bounds; the warm-start shift
    appends its neutral action), its horizon H, `plan(objective, warm_start) -> best [H,A]`, and
    `last_cost`, the objective's value of the plan the last `plan` call returned."""

    spec: ActionSpec
    horizon: int
    last_cost: float

    def plan(self, objective: Callable[[Tensor], Tensor], warm_start: Tensor | None = None) -> Tensor: ...


__all__ = [
    "PLANNERS", "CEMConfig", "CEMPlanner", "ICEMConfig", "ICEMPlanner", "colored_noise",
    "GradientShootingConfig", "GradientShootingPlanner", "MPPIConfig",
    "MPPIPlanner", "Planner", "PlannerBase", "PlannerEntry", "RandomShootingConfig", "RandomShootingPlanner",
    "UniformActionsConfig", "get_planner", "make_generator", "make_planner", "planner_names", "register_planner",
    "shift_plan",
]
