"""Random shooting and gradient-based shooting (the baselines of Keypoints into the Future §3.4).

Random shooting: N sequences uniform within the bounds (discrete dims uniform over their choices),
the best one wins. Gradient shooting: R restarts optimised jointly with Adam through a
differentiable objective; bounds are kept by a tanh reparameterisation
a = centre + half_range * tanh(θ); discrete dims are drawn per restart and held fixed.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from vismpc.actions import ActionSpec
from vismpc.errors import ConfigError, PlanningError
from vismpc.planning.common import Objective, PlannerBase
from vismpc.planning.registry import register_planner


@dataclass
class RandomShootingConfig:
    horizon: int = 10
    samples: int = 1000

    def __post_init__(self) -> None:
        if self.samples < 1:
            raise ConfigError(f"random shooting needs samples >= 1, got {self.samples}")


@dataclass
class UniformActionsConfig(RandomShootingConfig):
    """One uniformly random sequence per plan and no warm start: random actions, the floor of a table."""

    samples: int = 1


@dataclass
class GradientShootingConfig:
    horizon: int = 10
    restarts: int = 8  # R sequences optimised in parallel
    steps: int = 50  # Adam steps
    lr: float = 0.1  # Adam learning rate on θ (tanh space)

    def __post_init__(self) -> None:
        if self.restarts < 1 or self.steps < 0:
            raise ConfigError(f"gradient shooting needs restarts >= 1 and steps >= 0, got {self.restarts}, "
                              f"{self.steps}")


class _UniformSampling(PlannerBase):
    """Uniform sampling of whole sequences, shared by both shooting planners."""

    def uniform(self, n: int) -> tuple[Tensor, Tensor | None]:
        """Continuous values `[n,H,C]` uniform in the bounds and choice indices `[n,H,D]`."""
        r = torch.rand(n, self.horizon, self.cont.numel(), device=self.device, generator=self.generator)
        cont = self.low + (self.high - self.low) * r
        idx = self.sample_choices(self.uniform_probs(), n) if self.disc.numel() else None
        return cont, idx

    def with_warm_start(self, cont: Tensor, idx: Tensor | None, warm_start: Tensor | None):
        """Replaces sample 0 by the warm start, when there is one."""
        if warm_start is not None:
            cont[0] = warm_start[:, self.cont]
            if idx is not None:
                idx[0] = self.choice_index(warm_start)
        return cont, idx


class RandomShootingPlanner(_UniformSampling):
    """Best of N uniform samples (the warm start, if given, is one of them)."""

    def __init__(self, spec: ActionSpec, config: RandomShootingConfig | None = None,
                 device: torch.device | str = "cpu", generator: torch.Generator | None = None, seed: int = 0) -> None:
        self.config = config or RandomShootingConfig()
        super().__init__(spec, self.config.horizon, device, generator, seed)

    @torch.no_grad()
    def plan(self, objective: Objective, warm_start: Tensor | None = None) -> Tensor:
        """Best action sequence `[H,A]` for `objective: [N,H,A] -> [N]`."""
        warm_start = self.check_warm_start(warm_start)
        cont, idx = self.with_warm_start(*self.uniform(self.config.samples), warm_start)
        self.reset_best()
        self.evaluate(objective, self.assemble(cont, idx))
        return self.best()


class GradientShootingPlanner(_UniformSampling):
    """Adam on R action sequences through a differentiable objective; best iterate wins."""

    def __init__(self, spec: ActionSpec, config: GradientShootingConfig | None = None,
                 device: torch.device | str = "cpu", generator: torch.Generator | None = None, seed: int = 0) -> None:
        self.config = config or GradientShootingConfig()
        super().__init__(spec, self.config.horizon, device, generator, seed)
        self._mid = (self.low + self.high) / 2  # [C]

    def to_actions(self, theta: Tensor) -> Tensor:
        """Continuous actions `[R,H,C]` within the bounds from unconstrained `theta [R,H,C]`."""
        return self._mid + self.half_range * torch.tanh(theta)

    def to_theta(self, cont: Tensor) -> Tensor:
        """Inverse of `to_actions`, clipped away from the saturated ends."""
        return torch.atanh(((cont - self._mid) / self.half_range).clamp(-0.995, 0.995))

    def plan(self, objective: Objective, warm_start: Tensor | None = None) -> Tensor:
        """Best action sequence `[H,A]` for a differentiable `objective: [R,H,A] -> [R]`."""
        warm_start = self.check_warm_start(warm_start)
        cont, idx = self.with_warm_start(*self.uniform(self.config.restarts), warm_start)
        theta = self.to_theta(cont).requires_grad_(True)
        opt = torch.optim.Adam([theta], lr=self.config.lr)
        self.reset_best()
        with torch.enable_grad():
            for step in range(self.config.steps + 1):
                actions = self.assemble(self.to_actions(theta), idx)
                raw = objective(actions)
                costs = self.evaluate(lambda _: raw, actions.detach())  # noqa: B023 (called at once)
                if step == self.config.steps:
                    break
                loss = torch.where(torch.isfinite(costs), raw, torch.zeros_like(raw)).sum()
                if not loss.requires_grad:
                    raise PlanningError("gradient shooting needs an objective differentiable in the actions")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                theta.grad.nan_to_num_(0.0, 0.0, 0.0)
                opt.step()
        return self.best()


register_planner("random", RandomShootingPlanner, RandomShootingConfig, "random shooting: the best of N uniform "
                 "samples (Keypoints into the Future §3.4's baseline)")
register_planner("gradient", GradientShootingPlanner, GradientShootingConfig, "Adam through a differentiable "
                 "objective from R uniform restarts")
register_planner("uniform", RandomShootingPlanner, UniformActionsConfig, "one uniformly random sequence per plan, "
                 "no search: random actions (the floor of a table)", warm_start=False)
