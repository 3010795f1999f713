"""Cross-entropy method over action sequences (Rubinstein & Kroese; Visual Foresight §3, §6).

Continuous dims: a diagonal Gaussian per time step and dimension; discrete dims: a categorical per
time step and dimension, both refit to the elites each iteration. Warm start (§6): the first
iteration's mean is the (already shifted) previous plan, its std is reduced for the first H-1
steps and kept at full size for the last step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from vismpc.actions import ActionSpec
from vismpc.errors import ConfigError
from vismpc.planning.common import Objective, PlannerBase
from vismpc.planning.registry import register_planner


@dataclass
class CEMConfig:
    """CEM settings. The Visual Foresight text gives no numbers; defaults follow its predecessors
    (Finn & Levine 2017, Ebert et al. 2017): 200 samples, 10 elites, 3 iterations."""

    horizon: int = 10
    population: int = 200
    elites: int = 10
    iterations: int = 3
    init_std: float = 0.5  # initial std as a fraction of each continuous dim's half-range
    min_std: float = 1e-3  # floor on the std, as a fraction of the half-range
    smoothing: float = 0.0  # new = smoothing * old + (1 - smoothing) * refit, for mean and std
    warm_std_scale: float = 0.5  # std factor for the first H-1 steps of a warm start
    warm_discrete_keep: float = 0.8  # probability mass on the warm start's discrete choice (H-1 steps)

    def __post_init__(self) -> None:
        if not 1 <= self.elites <= self.population:
            raise ConfigError(f"CEM needs 1 <= elites <= population, got {self.elites} and {self.population}")
        if self.iterations < 1:
            raise ConfigError(f"CEM needs at least one iteration, got {self.iterations}")
        if not 0.0 <= self.smoothing < 1.0:
            raise ConfigError(f"CEM smoothing must be in [0, 1), got {self.smoothing}")


class CEMPlanner(PlannerBase):
    """Batched CEM: `plan(objective, warm_start)` returns the best sequence `[H,A]` seen."""

    def __init__(self, spec: ActionSpec, config: CEMConfig | None = None, device: torch.device | str = "cpu",
                 generator: torch.Generator | None = None, seed: int = 0) -> None:
        self.config = config or CEMConfig()
        super().__init__(spec, self.config.horizon, device, generator, seed)

    def initial_distribution(self, warm_start: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """Mean `[H,C]`, std `[H,C]` and categorical `[H,D,V]` of the first iteration."""
        cfg, h = self.config, self.horizon
        std = (cfg.init_std * self.half_range).expand(h, -1).clone()
        probs = self.uniform_probs()
        if warm_start is None:
            return self.centre[self.cont].expand(h, -1).clone(), std, probs
        mean = warm_start[:, self.cont].clone()
        std[: h - 1] *= cfg.warm_std_scale
        if self.disc.numel():
            keep = torch.nn.functional.one_hot(self.choice_index(warm_start), probs.shape[-1]).float()
            probs[: h - 1] = cfg.warm_discrete_keep * keep[: h - 1] + (1 - cfg.warm_discrete_keep) * probs[: h - 1]
        return mean, std, probs

    def sample(self, mean: Tensor, std: Tensor, probs: Tensor) -> tuple[Tensor, Tensor | None]:
        """Population of continuous values `[N,H,C]` (clamped) and choice indices `[N,H,D]`."""
        n = self.config.population
        noise = torch.randn(n, *mean.shape, device=self.device, generator=self.generator)
        cont = self.clamp(mean + std * noise)
        idx = self.sample_choices(probs, n) if self.disc.numel() else None
        return cont, idx

    def refit(self, costs: Tensor, cont: Tensor, idx: Tensor | None, mean: Tensor, std: Tensor,
              probs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Distribution refit to the elites (finite-cost samples only; unchanged if none)."""
        cfg = self.config
        elite = torch.topk(costs, cfg.elites, largest=False).indices
        ok = torch.isfinite(costs[elite]).float()
        count = ok.sum()
        w = ok / count.clamp_min(1.0)  # [K]
        e = cont[elite]
        new_mean = torch.einsum("k,khc->hc", w, e)
        new_std = torch.einsum("k,khc->hc", w, (e - new_mean) ** 2).sqrt()
        new_std = new_std.clamp_min(cfg.min_std * self.half_range)
        has = count > 0
        new_mean, new_std = torch.where(has, new_mean, mean), torch.where(has, new_std, std)
        a = cfg.smoothing
        mean, std = a * mean + (1 - a) * new_mean, a * std + (1 - a) * new_std
        if idx is not None:
            new_probs = torch.where(has, self.refit_choices(idx[elite], w), probs)
            probs = a * probs + (1 - a) * new_probs
        return mean, std, probs

    @torch.no_grad()
    def plan(self, objective: Objective, warm_start: Tensor | None = None) -> Tensor:
        """Best action sequence `[H,A]` for `objective: [N,H,A] -> [N]`."""
        warm_start = self.check_warm_start(warm_start)
        mean, std, probs = self.initial_distribution(warm_start)
        self.reset_best()
        for _ in range(self.config.iterations):
            cont, idx = self.sample(mean, std, probs)
            costs = self.evaluate(objective, self.assemble(cont, idx))
            mean, std, probs = self.refit(costs, cont, idx, mean, std, probs)
        self.final_mean, self.final_std, self.final_probs = mean, std, probs
        return self.best()


register_planner("cem", CEMPlanner, CEMConfig, "the cross-entropy method with the previous plan as the warm start "
                  "(Visual Foresight §6; continuous + discrete dims)")
