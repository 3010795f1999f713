"""Pieces every planner shares: the planner base (spec, device, generator, evaluation with NaN/inf
handling, best-so-far tracking), categorical sampling for discrete dims, and the warm-start shift.

Shapes: `N` samples, `H` horizon, `A` action dims, `C` continuous and `D` discrete dims, `V` the
largest number of choices of a discrete dim. Action sequences are `[N,H,A]` float32.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from vismpc.actions import ActionSpec
from vismpc.errors import ConfigError, PlanningError

Objective = Callable[[Tensor], Tensor]  # actions [B,H,A] -> costs [B], lower is better


def make_generator(device: torch.device, seed: int) -> torch.Generator:
    """A torch.Generator on `device` seeded with `seed`."""
    return torch.Generator(device=device).manual_seed(seed)


def shift_plan(plan: Tensor, spec: ActionSpec) -> Tensor:
    """Warm start from the previous best plan `[H,A]`: drop the executed first action, append the
    spec's neutral action as the new last step (it gets full exploration in the planners): the
    centre of the range, or for position-target actions (`spec.absolute`) the plan's last target."""
    pad = plan[-1] if spec.absolute else spec.centre(plan.device, plan.dtype)
    return torch.cat([plan[1:], pad[None]], dim=0)


class PlannerBase:
    """Holds the action spec, horizon, device and generator; evaluates objectives safely and
    keeps the best sequence seen. Subclasses implement `plan(objective, warm_start)`."""

    def __init__(self, spec: ActionSpec, horizon: int, device: torch.device | str = "cpu",
                 generator: torch.Generator | None = None, seed: int = 0) -> None:
        if horizon < 1:
            raise ConfigError(f"planning horizon must be >= 1, got {horizon}")
        self.spec = spec
        self.horizon = horizon
        self.device = torch.device(device)
        self.generator = generator if generator is not None else make_generator(self.device, seed)
        self.cont = torch.tensor(spec.continuous_index, dtype=torch.long, device=self.device)
        self.disc = torch.tensor(spec.discrete_index, dtype=torch.long, device=self.device)
        low, high = spec.low(self.device), spec.high(self.device)
        self.low, self.high = low[self.cont], high[self.cont]  # [C]
        self.half_range = (self.high - self.low) / 2  # [C]
        self.centre = spec.centre(self.device)  # [A]
        self.values, self.valid = spec.choices(self.device)  # [D,V]
        self.last_cost: float = float("nan")  # the objective's value of the plan `plan` last returned
        self.rollouts = 0  # action sequences the objective scored in the last `plan` call (model rollouts)
        self._best_cost: Tensor | None = None
        self._best_plan: Tensor | None = None

    # ---- shapes and assembly -------------------------------------------------------------
    def check_warm_start(self, warm_start: Tensor | None) -> Tensor | None:
        """Validated warm start `[H,A]` on the planner's device, or None."""
        if warm_start is None:
            return None
        shape = (self.horizon, self.spec.size)
        if tuple(warm_start.shape) != shape:
            raise ConfigError(f"warm start must have shape {list(shape)}, got {list(warm_start.shape)}")
        if not bool(torch.isfinite(warm_start).all()):
            raise PlanningError("the warm start holds NaN or infinite actions")
        return self.spec.clip(warm_start.to(self.device, torch.float32))

    def assemble(self, cont: Tensor, disc_idx: Tensor | None) -> Tensor:
        """Full actions `[N,H,A]` from continuous values `[N,H,C]` and discrete choice indices
        `[N,H,D]` (indices into the spec's choice table)."""
        if not self.disc.numel():  # all continuous, in order: nothing to assemble
            return cont
        n, h = cont.shape[:2]
        out = torch.empty(n, h, self.spec.size, device=self.device, dtype=torch.float32)
        out[..., self.cont] = cont
        if self.disc.numel():
            out[..., self.disc] = torch.gather(self.values.expand(n, h, -1, -1), -1, disc_idx.unsqueeze(-1))[..., 0]
        return out

    def clamp(self, cont: Tensor) -> Tensor:
        """Continuous values `[...,C]` clamped to the bounds."""
        return torch.maximum(torch.minimum(cont, self.high), self.low)

    def choice_index(self, actions: Tensor) -> Tensor:
        """Indices `[...,D]` of the discrete values of `actions [...,A]` in the choice table."""
        x = actions[..., self.disc].unsqueeze(-1)
        return (x - self.values).abs().masked_fill(~self.valid, float("inf")).argmin(-1)

    # ---- discrete dims: categoricals -----------------------------------------------------
    def uniform_probs(self) -> Tensor:
        """Uniform categorical over each discrete dim's choices, `[H,D,V]`."""
        p = self.valid.float() / self.valid.sum(-1, keepdim=True)
        return p.expand(self.horizon, -1, -1).clone()

    def sample_choices(self, probs: Tensor, n: int) -> Tensor:
        """`n` samples of choice indices `[n,H,D]` from categoricals `probs [H,D,V]`."""
        h, d, v = probs.shape
        idx = torch.multinomial(probs.reshape(h * d, v), n, replacement=True, generator=self.generator)
        return idx.reshape(h, d, n).permute(2, 0, 1)

    def refit_choices(self, idx: Tensor, weights: Tensor) -> Tensor:
        """Categoricals `[H,D,V]` fitted to choice indices `[K,H,D]` with sample weights `[K]`
        (weights sum to 1; all-zero weights give the uniform distribution)."""
        v = self.values.shape[-1]
        onehot = torch.nn.functional.one_hot(idx, v).float()  # [K,H,D,V]
        probs = torch.einsum("k,khdv->hdv", weights, onehot)
        total = probs.sum(-1, keepdim=True)
        return torch.where(total > 0, probs / total.clamp_min(1e-30), self.uniform_probs())

    # ---- evaluation and best tracking ----------------------------------------------------
    def reset_best(self) -> None:
        """Starts a plan: no best sequence yet, no rollouts counted."""
        self.rollouts = 0
        self._best_cost = torch.tensor(float("inf"), device=self.device)
        self._best_plan = self.centre.expand(self.horizon, -1).clone()

    def evaluate(self, objective: Objective, actions: Tensor) -> Tensor:
        """Costs `[N]` float32 of `actions [N,H,A]`; NaN/inf costs, and sequences holding a NaN or
        inf action, become +inf (such samples never win). Updates the best sequence seen."""
        costs = objective(actions)
        self.rollouts += actions.shape[0]
        if costs.shape != (actions.shape[0],):
            raise PlanningError(f"objective must return costs of shape [{actions.shape[0]}], got {list(costs.shape)}")
        costs = costs.detach().float()
        ok = torch.isfinite(costs) & torch.isfinite(actions.detach()).flatten(1).all(1)
        costs = torch.where(ok, costs, torch.full_like(costs, float("inf")))
        self.track(costs, actions)
        return costs

    def track(self, costs: Tensor, actions: Tensor) -> None:
        """Keeps the lowest-cost sequence among `actions [N,H,A]` with `costs [N]` (no host sync)."""
        i = torch.argmin(costs)
        better = costs[i] < self._best_cost
        self._best_cost = torch.where(better, costs[i], self._best_cost)
        self._best_plan = torch.where(better, actions[i].detach(), self._best_plan)

    def best(self) -> Tensor:
        """The best sequence `[H,A]`; raises PlanningError when every sample was invalid."""
        cost = float(self._best_cost)
        if not cost < float("inf"):
            raise PlanningError("every sampled action sequence had a NaN or infinite cost; check the model and cost")
        self.last_cost = cost
        return self._best_plan.clone()


def finite_weights(costs: Tensor, logits: Tensor) -> Tensor:
    """Normalised weights `[N]` = softmax(logits) over samples with finite `costs [N]`; zeros when
    no sample is finite."""
    ok = torch.isfinite(costs)
    logits = torch.where(ok, logits, torch.full_like(logits, float("-inf")))
    w = torch.softmax(logits, 0)
    return torch.where(ok, w, torch.zeros_like(w)).nan_to_num(0.0)
