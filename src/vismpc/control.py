"""MPC controller: a world model, a cost and a planner in closed loop with any Gymnasium env.

At every real step the controller builds the objective `actions [B,H,A] -> cost [B]` from the
model's rollout from the current state, plans with the previous best plan shifted by one step as
the warm start, executes the first action and records the plan, its predicted cost and the
planning wall time.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from vismpc.actions import ActionSpec
from vismpc.planning import Planner, shift_plan

Observation = Any  # an env observation: an array or a dict of arrays
State = Any  # whatever a world model's observe returns (a tensor, or a dataclass of tensors)
Prediction = Any  # a small dataclass of predicted tensors, e.g. latents [B,H,D]
Goal = Any  # whatever the cost compares against: goal pixels [P,2], a latent [D], a reference [H,D]

__all__ = ["Cost", "EpisodeRecord", "MPCController", "Planner", "StepRecord", "WorldModel"]


class WorldModel(Protocol):
    def observe(self, obs: Sequence[Observation]) -> State:
        """Context state from the most recent real observations (oldest first)."""

    def rollout(self, state: State, actions: Tensor) -> Prediction:
        """Batched predictions for `actions [B,H,A]` from `state`."""


class Cost(Protocol):
    def __call__(self, pred: Prediction, goal: Goal) -> Tensor:
        """Costs `[B]`, lower is better."""


@dataclass
class StepRecord:
    """One real step: the plan `[H,A]`, the executed action `[A]`, the planner's predicted cost of
    the plan, planning wall time (s), and the env's reward and info."""

    plan: Tensor
    action: np.ndarray
    predicted_cost: float
    plan_time_s: float
    reward: float = 0.0
    info: dict = field(default_factory=dict)


@dataclass
class EpisodeRecord:
    """A closed-loop episode; `success` is the env's `info['success']` (or termination)."""

    steps: list[StepRecord]
    success: bool
    final_info: dict

    @property
    def plans(self) -> Tensor:
        """`[T,H,A]`"""
        return torch.stack([s.plan for s in self.steps])

    @property
    def actions(self) -> np.ndarray:
        """`[T,A]`"""
        return np.stack([s.action for s in self.steps])

    @property
    def predicted_costs(self) -> np.ndarray:
        """`[T]`"""
        return np.array([s.predicted_cost for s in self.steps])

    @property
    def plan_times_s(self) -> np.ndarray:
        """`[T]`"""
        return np.array([s.plan_time_s for s in self.steps])

    @property
    def total_reward(self) -> float:
        return float(sum(s.reward for s in self.steps))


class MPCController:
    """Replans every step; `act(obs, goal)` returns the first action of the new best plan.

    model: WorldModel; cost: Cost; planner: Planner (its horizon sets H); spec: the action spec
    (used for the warm-start shift; defaults to `planner.spec`); context: how many recent
    observations `model.observe` receives; warm_start: shift the previous plan into the next one.
    """

    def __init__(self, model: WorldModel, cost: Cost, planner: Planner, spec: ActionSpec | None = None,
                 context: int = 1, warm_start: bool = True) -> None:
        self.model, self.cost, self.planner = model, cost, planner
        self.spec = spec if spec is not None else planner.spec
        self.context = context
        self.use_warm_start = warm_start
        self.reset()

    def reset(self) -> None:
        """Forget the observation history and the previous plan."""
        self.history: deque = deque(maxlen=self.context)
        self.previous_plan: Tensor | None = None
        self.steps: list[StepRecord] = []

    def objective(self, state: State, goal: Goal) -> Callable[[Tensor], Tensor]:
        """`actions [B,H,A] -> costs [B]` for the model's predictions from `state`."""
        return lambda actions: self.cost(self.model.rollout(state, actions), goal)

    def warm_start(self) -> Tensor | None:
        """The previous best plan shifted by one step, or None."""
        if not self.use_warm_start or self.previous_plan is None:
            return None
        return shift_plan(self.previous_plan, self.spec)

    def act(self, obs: Observation, goal: Goal) -> np.ndarray:
        """Plans from `obs` towards `goal` and returns the first action `[A]` (float32)."""
        self.history.append(obs)
        start = time.perf_counter()
        state = self.model.observe(list(self.history))
        objective = self.objective(state, goal)
        plan = self.planner.plan(objective, self.warm_start())
        elapsed = time.perf_counter() - start
        predicted = getattr(self.planner, "last_cost", float("nan"))
        if not np.isfinite(predicted):
            with torch.no_grad():
                predicted = float(objective(plan[None])[0])
        self.previous_plan = plan
        action = plan[0].detach().cpu().numpy().astype(np.float32)
        self.steps.append(StepRecord(plan=plan.detach().cpu(), action=action, predicted_cost=float(predicted),
                                     plan_time_s=elapsed))
        return action

    def run_episode(self, env, goal: Goal | None = None, max_steps: int = 100, seed: int | None = None,
                    options: dict | None = None, goal_fn: Callable[[int, dict], Goal] | None = None) -> EpisodeRecord:
        """Runs one episode in a Gymnasium `env` until termination, truncation or `max_steps`.

        The goal is `goal`, or `goal_fn(step, info)` when given (e.g. a tracking reference window).
        """
        self.reset()
        obs, info = env.reset(seed=seed, options=options)
        success = bool(info.get("success", False))
        for step in range(max_steps):
            g = goal_fn(step, info) if goal_fn is not None else goal
            action = self.act(obs, g)
            obs, reward, terminated, truncated, info = env.step(action)
            self.steps[-1].reward, self.steps[-1].info = float(reward), dict(info)
            success = bool(info.get("success", terminated))
            if terminated or truncated:
                break
        return EpisodeRecord(steps=list(self.steps), success=success, final_info=dict(info))
