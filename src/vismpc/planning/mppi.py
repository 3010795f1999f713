"""MPPI as in Keypoints into the Future, appendix §8, eqs. 16-18.

Each of M iterations draws u_t^i ~ N(0, Σ) (time-major, `[H,N,A]`), filters it over time
n_t = β u_t + (1-β) n_{t-1} (n_{-1} = 0), samples a_t^i = μ_t + n_t^i (clamped to the bounds),
and refits μ_t = Σ_k e^{-γ c_k} a_t^k / Σ_k e^{-γ c_k} (the paper's e^{γ R_k} with R = -c).
After M iterations the lowest-cost sampled sequence is returned. Discrete dims, if any, use a
categorical per step refit with the same exponentiated weights.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from vismpc.actions import ActionSpec
from vismpc.errors import ConfigError
from vismpc.planning.common import Objective, PlannerBase, finite_weights
from vismpc.planning.registry import register_planner


@dataclass
class MPPIConfig:
    """MPPI settings; N, M, H, β are the paper's. Σ and γ are not given there."""

    samples: int = 1000  # N
    iterations: int = 3  # M
    horizon: int = 10  # H
    beta: float = 0.7  # β, noise filter coefficient
    temperature: float = 10.0  # γ, weights e^{-γ cost}
    noise_std: float = 0.5  # sqrt of diag Σ, as a fraction of each continuous dim's half-range

    def __post_init__(self) -> None:
        if self.samples < 1 or self.iterations < 1:
            raise ConfigError(f"MPPI needs samples >= 1 and iterations >= 1, got {self.samples}, {self.iterations}")
        if not 0.0 < self.beta <= 1.0:
            raise ConfigError(f"MPPI beta must be in (0, 1], got {self.beta}")


def noise_filter_matrix(horizon: int, beta: float, device=None) -> Tensor:
    """Lower-triangular `[H,H]` L with n = L u for n_t = β u_t + (1-β) n_{t-1}: L[t,s] = β(1-β)^(t-s)."""
    t = torch.arange(horizon, device=device, dtype=torch.float32)
    lag = t[:, None] - t[None, :]
    return torch.where(lag >= 0, beta * (1 - beta) ** lag.clamp_min(0), torch.zeros(()))


class MPPIPlanner(PlannerBase):
    """Batched MPPI: `plan(objective, warm_start)` returns the best sampled sequence `[H,A]`."""

    def __init__(self, spec: ActionSpec, config: MPPIConfig | None = None, device: torch.device | str = "cpu",
                 generator: torch.Generator | None = None, seed: int = 0) -> None:
        self.config = config or MPPIConfig()
        super().__init__(spec, self.config.horizon, device, generator, seed)
        self.filter = noise_filter_matrix(self.horizon, self.config.beta, self.device)
        self.sigma = self.config.noise_std * self.half_range  # [C]

    def sample(self, mean: Tensor, probs: Tensor) -> tuple[Tensor, Tensor | None]:
        """Continuous actions `[N,H,C]` (eqs. 16-18, clamped) and choice indices `[N,H,D]`."""
        n, (h, c) = self.config.samples, mean.shape
        u = torch.randn(h, n, c, device=self.device, generator=self.generator) * self.sigma  # drawn time-major
        noise = (self.filter @ u.view(h, n * c)).view(h, n, c)  # the filter as one [H,H] x [H,N*C] matmul
        cont = self.clamp(mean[:, None] + noise).transpose(0, 1)  # [N,H,C] view of a time-major tensor
        idx = self.sample_choices(probs, n) if self.disc.numel() else None
        return cont, idx

    @torch.no_grad()
    def plan(self, objective: Objective, warm_start: Tensor | None = None) -> Tensor:
        """Best action sequence `[H,A]` for `objective: [N,H,A] -> [N]`."""
        warm_start = self.check_warm_start(warm_start)
        start = warm_start if warm_start is not None else self.centre.expand(self.horizon, -1)
        mean = start[:, self.cont].clone()
        probs = self.uniform_probs()
        self.reset_best()
        for _ in range(self.config.iterations):
            cont, idx = self.sample(mean, probs)
            costs = self.evaluate(objective, self.assemble(cont, idx))
            w = finite_weights(costs, -self.config.temperature * (costs - costs.min()))
            has = w.sum() > 0
            mean = torch.where(has, torch.einsum("n,nhc->hc", w, cont), mean)
            if idx is not None:
                probs = torch.where(has, self.refit_choices(idx, w), probs)
        self.final_mean = mean
        return self.best()


register_planner("mppi", MPPIPlanner, MPPIConfig, "MPPI with filtered noise (Keypoints into the Future §3.4, "
                 "eqs. 15-18)")
