"""iCEM: the sample-efficient cross-entropy method (Pinneri et al., "Sample-efficient Cross-Entropy
Method for Real-time Planning", CoRL 2020), on the CEM's mixed continuous + discrete dims.

Over `CEMPlanner` it changes four things, each off at its neutral value:
- colored noise (`beta`): the continuous samples' noise has power spectrum ∝ 1/f^beta along the
  horizon, so a sequence keeps its direction and travels further (beta = 0: white, CEM's);
- a decaying population (`decay`): iteration i samples max(population · decay^-i, 2 · elites);
- kept elites (`keep_elites`): that fraction of the elites joins the next iteration's candidates
  (with their costs), and at the next MPC step, shifted by one step like the warm start, replaces
  as many of the first iteration's samples;
- the best sequence over all iterations is returned (as every planner here does).
With beta = 0, decay = 1 and keep_elites = 0 its samples are the CEM's, draw for draw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from vismpc.errors import ConfigError
from vismpc.planning.cem import CEMConfig, CEMPlanner
from vismpc.planning.common import Objective, shift_plan
from vismpc.planning.registry import register_planner


def colored_noise(n: int, horizon: int, dims: int, beta: float, generator: torch.Generator | None = None,
                  device: torch.device | str = "cpu") -> Tensor:
    """Gaussian noise `[n,horizon,dims]` with unit variance per step whose power spectrum along the
    horizon is ∝ 1/f^beta (Timmer & König 1995: random Fourier amplitudes scaled by f^(-beta/2),
    the lowest frequency 1/horizon standing in for f = 0). beta = 0: white noise."""
    freqs = torch.fft.rfftfreq(horizon, device=device, dtype=torch.float64)
    freqs[0] = 1.0 / horizon
    scale = freqs ** (-beta / 2.0)  # [F]
    f = len(freqs)
    parts = torch.randn(2, n, dims, f, device=device, generator=generator, dtype=torch.float64) * scale
    real, imag = parts[0], parts[1]
    imag[..., 0] = 0.0  # the mean component is real
    real[..., 0] *= math.sqrt(2.0)
    if horizon % 2 == 0:  # so is the Nyquist component
        imag[..., -1] = 0.0
        real[..., -1] *= math.sqrt(2.0)
    signal = torch.fft.irfft(torch.complex(real, imag), n=horizon)  # [n,dims,horizon]
    weights = scale[1:].clone()
    if horizon % 2 == 0:
        weights[-1] *= 0.5
    sigma = 2.0 * math.sqrt(float((weights**2).sum()) + 0.5 * float(scale[0] ** 2)) / horizon
    return (signal / sigma).transpose(1, 2).float()


@dataclass
class ICEMConfig(CEMConfig):
    """iCEM settings: the CEM's, with the paper's beta = 2 (pink-brown noise), decay 1.25 and 30 %
    of the elites kept, and a smaller first population (100: with decay 1.25 and 3 iterations,
    100 + 80 + 64 = 244 rollouts per plan, 0.41x the Visual Foresight CEM's 600)."""

    population: int = 100
    beta: float = 2.0         # colored-noise exponent: power spectrum ∝ 1/f^beta (0: white, CEM)
    decay: float = 1.25       # population of iteration i: population / decay^i (1: constant, CEM)
    keep_elites: float = 0.3  # fraction of elites kept into the next iteration and the next MPC step (0: none)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.beta < 0 or not math.isfinite(self.beta):
            raise ConfigError(f"iCEM beta must be a finite number >= 0, got {self.beta}")
        if self.decay < 1:
            raise ConfigError(f"iCEM decay must be >= 1 (populations shrink or stay), got {self.decay}")
        if not 0.0 <= self.keep_elites <= 1.0:
            raise ConfigError(f"iCEM keep_elites must be in [0, 1], got {self.keep_elites}")


class ICEMPlanner(CEMPlanner):
    """iCEM: `plan(objective, warm_start)` returns the best sequence `[H,A]` seen; the elites it
    keeps for the next MPC step are forgotten when a plan comes without a warm start (a new episode)."""

    config: ICEMConfig

    def __init__(self, spec, config: ICEMConfig | None = None, device="cpu", generator=None, seed: int = 0) -> None:
        super().__init__(spec, config or ICEMConfig(), device, generator, seed)
        self.memory: Tensor | None = None  # the last plan's kept elites, full actions [M,H,A]

    def population_at(self, iteration: int) -> int:
        """Samples of iteration `iteration` (0-based): population / decay^i, at least 2 elites."""
        cfg = self.config
        return max(int(cfg.population * cfg.decay ** -iteration), min(2 * cfg.elites, cfg.population))

    def sample(self, mean: Tensor, std: Tensor, probs: Tensor, n: int | None = None) -> tuple[Tensor, Tensor | None]:
        """`n` samples (default: population): continuous `[n,H,C]` with colored noise, clamped, and
        choice indices `[n,H,D]`; beta = 0 draws exactly as `CEMPlanner.sample`."""
        n = self.config.population if n is None else n
        if self.config.beta == 0:
            noise = torch.randn(n, *mean.shape, device=self.device, generator=self.generator)
        else:
            noise = colored_noise(n, mean.shape[0], mean.shape[1], self.config.beta, self.generator, self.device)
        cont = self.clamp(mean + std * noise)
        idx = self.sample_choices(probs, n) if self.disc.numel() else None
        return cont, idx

    def kept(self) -> int:
        return int(round(self.config.keep_elites * self.config.elites))

    @torch.no_grad()
    def plan(self, objective: Objective, warm_start: Tensor | None = None) -> Tensor:
        """Best action sequence `[H,A]` for `objective: [N,H,A] -> [N]`."""
        warm_start = self.check_warm_start(warm_start)
        if warm_start is None:
            self.memory = None
        mean, std, probs = self.initial_distribution(warm_start)
        self.reset_best()
        carried: tuple[Tensor, Tensor] | None = None  # kept elites of the last iteration: actions, costs
        for i in range(self.config.iterations):
            cont, idx = self.sample(mean, std, probs, self.population_at(i))
            actions = self.assemble(cont, idx)
            mixed = i == 0 and self.memory is not None
            if mixed:  # the previous step's elites, shifted, replace the last samples
                m = min(len(self.memory), len(actions))
                actions = torch.cat([actions[: len(actions) - m], self.memory[:m]])
            costs = self.evaluate(objective, actions)
            if carried is not None:
                actions, costs = torch.cat([actions, carried[0]]), torch.cat([costs, carried[1]])
            if mixed or carried is not None:  # candidates not all drawn now: read them back from the actions
                cont = actions[..., self.cont]
                idx = self.choice_index(actions) if self.disc.numel() else None
            mean, std, probs = self.refit(costs, cont, idx, mean, std, probs)
            k = self.kept()
            if k:
                top = torch.topk(costs, min(k, len(costs)), largest=False).indices
                top = top[torch.isfinite(costs[top])]
                carried = (actions[top], costs[top])
        self.final_mean, self.final_std, self.final_probs = mean, std, probs
        best = self.best()
        self.memory = None
        if carried is not None and len(carried[0]):
            self.memory = torch.stack([shift_plan(a, self.spec) for a in carried[0]])
        return best


register_planner("icem", ICEMPlanner, ICEMConfig, "iCEM (Pinneri et al. 2020): CEM with colored-noise samples, a "
                  "decaying population and elites kept across iterations and MPC steps")
