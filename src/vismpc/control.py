"""The one closed-loop runner: an MPC controller (world model + cost + planner) and `run_episode`
with hooks. Many episodes on Ray workers: `vismpc.parallel.parallel_map`.

At every plan the controller builds the objective `actions [B,H,A] -> cost [B]` from the model's
rollout from the current state, plans with the previous best plan shifted by one step as the warm
start and returns the plan's record. `run_episode` drives any Gymnasium env with it:

    reset -> [plan -> `repeat` real steps (each observation joins the model's context) -> executed] ... -> end

and calls each hook at every one of those points (`Hook`): GIFs, live views, logs and belief
updates such as Visual Foresight's designated-pixel propagation are hooks, never copies of the
loop. World models see observations only; the env's `info` (simulator ground truth) goes to the
hooks and the episode record, i.e. to evaluation.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from vismpc.actions import ActionSpec
from vismpc.errors import ConfigError
from vismpc.planning import Planner, shift_plan

Observation = Any  # an env observation: an array or a dict of arrays
State = Any  # whatever a world model's observe returns (a tensor, or a dataclass of tensors)
Prediction = Any  # a small dataclass of predicted tensors, e.g. latents [B,H,D]
Goal = Any  # whatever the cost compares against: goal pixels [P,2], a latent [D], a reference [H,D]

__all__ = ["Cost", "EpisodeRecord", "GoalConditionedWorldModel", "Hook", "MPCController", "PlanEvent", "PlanProgress",
           "PlanRecord", "Planner", "PolicyController", "StepEvent", "StepRecord", "StopFlag", "WorldModel",
           "run_episode"]


class WorldModel(Protocol):
    def observe(self, obs: Sequence[Observation]) -> State:
        """Context state from the most recent real observations (oldest first)."""

    def rollout(self, state: State, actions: Tensor) -> Prediction:
        """Batched predictions for `actions [B,H,A]` from `state`."""


class Cost(Protocol):
    def __call__(self, pred: Prediction, goal: Goal) -> Tensor:
        """Costs `[B]`, lower is better."""


class GoalConditionedWorldModel(WorldModel, Protocol):
    """A world model that is given its goal as an observation (a goal image) and knows the cost
    that compares its predictions with that goal (e.g. keypoints: latent L2)."""

    context: int  # how many recent observations `observe` uses

    def encode_goal(self, obs: Observation) -> Goal:
        """The goal its default cost compares against, from a goal observation."""

    def default_cost(self) -> Cost:
        """The cost of this model's predictions against an `encode_goal` goal."""


# ---- records and events ------------------------------------------------------------------------
@dataclass
class PlanRecord:
    """One plan: the real step `step` it was made at, the plan `[H,A]`, the planner's cost of it,
    planning wall time (s, observe + plan) and the real actions executed from it `[n,A]` (filled
    in as they run; `n` is `repeat` unless the episode ended first), and the action sequences the
    planner scored for it (model rollouts; 0 for a planner that does not count them)."""

    step: int
    plan: Tensor
    predicted_cost: float
    plan_time_s: float
    executed: np.ndarray
    rollouts: int = 0


@dataclass
class StepRecord:
    """One real step: the action `[A]`, the env's reward, termination flags and info (simulator
    ground truth: for evaluation, never for world models)."""

    action: np.ndarray
    reward: float = 0.0
    terminated: bool = False
    truncated: bool = False
    info: dict = field(default_factory=dict)


@dataclass
class EpisodeRecord:
    """A closed-loop episode: its plans, its real steps, `success` (the last info's 'success', else
    termination), the infos after reset and after the last step, and whether a hook stopped it."""

    plans: list[PlanRecord]
    steps: list[StepRecord]
    success: bool
    initial_info: dict
    final_info: dict
    stopped: bool = False

    @property
    def plan_sequences(self) -> Tensor:
        """`[P,H,A]`"""
        return torch.stack([p.plan for p in self.plans])

    @property
    def actions(self) -> np.ndarray:
        """`[T,A]`"""
        return np.stack([s.action for s in self.steps])

    @property
    def predicted_costs(self) -> np.ndarray:
        """`[P]`"""
        return np.array([p.predicted_cost for p in self.plans])

    @property
    def plan_times_s(self) -> np.ndarray:
        """`[P]`"""
        return np.array([p.plan_time_s for p in self.plans])

    @property
    def total_reward(self) -> float:
        return float(sum(s.reward for s in self.steps))


@dataclass
class PlanEvent:
    """What hooks see of a plan: its record, the latest observation it was planned from, the
    model's state and the goal."""

    record: PlanRecord
    obs: Observation
    state: State
    goal: Goal


@dataclass
class StepEvent:
    """What hooks see of a real step: its record and the observation after it; `index` counts real
    steps from 0."""

    index: int
    record: StepRecord
    obs: Observation


class Hook:
    """Called by `run_episode`, in this order: `on_reset`, then per plan `on_plan`, `on_step` for
    each real step of it, `on_executed`, and finally `on_end`. Subclass and override what you need
    (the defaults do nothing). Hooks may read ground truth (`info`); world models never get it."""

    def on_reset(self, obs: Observation, info: dict, goal: Goal) -> None:
        """After `env.reset`; `goal` is the first plan's goal."""

    def on_plan(self, event: PlanEvent) -> None:
        """After planning, before any of the plan's actions runs."""

    def on_step(self, event: StepEvent) -> None:
        """After each real `env.step`."""

    def on_executed(self, event: PlanEvent) -> None:
        """After the plan's actions ran (`event.record.executed`), before the next plan."""

    def on_end(self, record: EpisodeRecord) -> None:
        """After the last step."""

    def on_abort(self, error: BaseException) -> None:
        """When the episode ends in an exception (raised again after the hooks): e.g. close a bar."""

    def wants_stop(self) -> bool:
        """Asked after every real step: True ends the episode there (a stop button); the record
        says `stopped`."""
        return False


# ---- controller --------------------------------------------------------------------------------
class MPCController:
    """Replans from its observation history; `plan(goal)` returns the new plan's record.

    model: WorldModel; cost: Cost; planner: Planner (its horizon sets H, its spec the warm-start
    shift); context: how many recent observations `model.observe` receives; warm_start: shift the
    previous plan into the next one.
    """

    def __init__(self, model: WorldModel, cost: Cost, planner: Planner, context: int = 1,
                 warm_start: bool = True) -> None:
        if context < 1:
            raise ConfigError(f"controller context must be >= 1, got {context}")
        self.model, self.cost, self.planner = model, cost, planner
        self.context = context
        self.use_warm_start = warm_start
        self.reset()

    @property
    def spec(self) -> ActionSpec:
        return self.planner.spec

    def reset(self) -> None:
        """Forget the observation history and the previous plan."""
        self.history: deque = deque(maxlen=self.context)
        self.previous_plan: Tensor | None = None

    def observe(self, obs: Observation) -> None:
        """Adds a real observation to the context (oldest dropped)."""
        self.history.append(obs)

    def objective(self, state: State, goal: Goal) -> Callable[[Tensor], Tensor]:
        """`actions [B,H,A] -> costs [B]` for the model's predictions from `state`."""
        return lambda actions: self.cost(self.model.rollout(state, actions), goal)

    def warm_start(self) -> Tensor | None:
        """The previous best plan shifted by one step, or None."""
        if not self.use_warm_start or self.previous_plan is None:
            return None
        return shift_plan(self.previous_plan, self.spec)

    def plan(self, goal: Goal, step: int = 0) -> tuple[PlanRecord, State]:
        """Plans from the observation history towards `goal`; returns the plan's record (made at
        real step `step`) and the model state it was planned from."""
        if not self.history:
            raise ConfigError("the controller has no observation yet: observe(obs) before plan(goal)")
        start = time.perf_counter()
        state = self.model.observe(list(self.history))
        plan = self.planner.plan(self.objective(state, goal), self.warm_start())
        elapsed = time.perf_counter() - start
        self.previous_plan = plan
        record = PlanRecord(step, plan.detach().cpu(), float(self.planner.last_cost), elapsed,
                            np.zeros((0, self.spec.size), np.float32), int(getattr(self.planner, "rollouts", 0)))
        return record, state

    def act(self, obs: Observation, goal: Goal) -> np.ndarray:
        """Observes `obs`, plans towards `goal` and returns the plan's first action `[A]` (float32)."""
        self.observe(obs)
        record, _ = self.plan(goal)
        return first_action(record)


class PolicyController:
    """Runs a policy through `run_episode` in place of an MPC controller, for baselines
    (`vismpc.envs.baselines`): `factory(env, rng)` makes the policy `(obs, info) -> action [A]` at
    each episode's start; each plan is its action for the latest observation (a one-step plan of
    cost NaN; the policy is given no info)."""

    def __init__(self, factory: Callable, env, spec: ActionSpec, seed: int = 0) -> None:
        self.factory, self.env, self.spec = factory, env, spec
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        """A fresh policy for a new episode."""
        self.policy, self.obs = self.factory(self.env, self.rng), None

    def observe(self, obs: Observation) -> None:
        self.obs = obs

    def plan(self, goal: Goal, step: int = 0) -> tuple[PlanRecord, None]:
        """The policy's action for the latest observation, as a plan `[1,A]` (`goal` is ignored)."""
        if self.obs is None:
            raise ConfigError("the controller has no observation yet: observe(obs) before plan(goal)")
        start = time.perf_counter()
        action = np.asarray(self.policy(self.obs, {}), np.float32).reshape(1, self.spec.size)
        return PlanRecord(step, torch.from_numpy(action), float("nan"), time.perf_counter() - start,
                          np.zeros((0, self.spec.size), np.float32)), None


def first_action(record: PlanRecord) -> np.ndarray:
    """The action `[A]` float32 a plan executes first."""
    return record.plan[0].numpy().astype(np.float32)


# ---- the episode runner ------------------------------------------------------------------------
def run_episode(env, controller: MPCController | PolicyController, goal: Goal | None = None, steps: int = 100, *,
                repeat: int = 1, hooks: Iterable[Hook] = (), seed: int | None = None, options: dict | None = None,
                goal_fn: Callable[[int], Goal] | None = None) -> EpisodeRecord:
    """Runs `controller` (an `MPCController`, or a `PolicyController` for baselines) in the
    Gymnasium `env` for at most `steps` real steps (fewer if the env terminates or truncates) and
    returns the record.

    env.reset(seed, options) starts the episode. Each plan's first action is executed `repeat` real
    steps (Visual Foresight's action blocks; the planner's horizon counts blocks), and every
    observation in between joins the controller's context. The goal is `goal`, or `goal_fn(t)` for
    the plan made after `t` real steps (e.g. a tracking reference window). Hooks see every plan and
    every step (see `Hook`); any hook's `wants_stop()` ends the episode after the current step.
    """
    if repeat < 1 or steps < 1:
        raise ConfigError(f"run_episode needs steps >= 1 and repeat >= 1, got {steps} and {repeat}")
    hooks = list(hooks)
    try:
        return _episode(env, controller, goal, steps, repeat, hooks, seed, options, goal_fn)
    except BaseException as error:
        for h in hooks:
            if hasattr(h, "on_abort"):  # hooks that only follow the protocol by its other methods
                h.on_abort(error)
        raise


def _episode(env, controller: MPCController | PolicyController, goal, steps: int, repeat: int, hooks: list[Hook],
             seed, options, goal_fn) -> EpisodeRecord:
    """`run_episode`'s loop."""
    controller.reset()
    obs, info = env.reset(seed=seed, options=options)
    initial_info = dict(info)
    goal_at = goal_fn if goal_fn is not None else (lambda t: goal)
    for h in hooks:
        h.on_reset(obs, initial_info, goal_at(0))
    plans: list[PlanRecord] = []
    records: list[StepRecord] = []
    success, done, stopped = bool(info.get("success", False)), False, False
    while len(records) < steps and not done:
        g = goal_at(len(records))
        controller.observe(obs)
        plan, state = controller.plan(g, step=len(records))
        plans.append(plan)
        event = PlanEvent(plan, obs, state, g)
        for h in hooks:
            h.on_plan(event)
        action, executed = first_action(plan), []
        for k in range(min(repeat, steps - len(records))):
            if k > 0:
                controller.observe(obs)  # the intermediate observations of a block are context too
            obs, reward, terminated, truncated, info = env.step(action)
            executed.append(action)
            step = StepRecord(action, float(reward), bool(terminated), bool(truncated), dict(info))
            records.append(step)
            for h in hooks:
                h.on_step(StepEvent(len(records) - 1, step, obs))
            success = bool(info.get("success", terminated))
            stopped = any(h.wants_stop() for h in hooks)
            if terminated or truncated or stopped:
                done = True
                break
        plan.executed = np.stack(executed)
        for h in hooks:
            h.on_executed(event)
    record = EpisodeRecord(plans, records, success, initial_info, dict(info), stopped)
    for h in hooks:
        h.on_end(record)
    return record


class FrameRecorder(Hook):
    """Keeps `frame(obs)` of the first and of every later real observation (e.g. the first camera's
    RGB image, `lambda obs: obs["rgb"]["top"]`)."""

    def __init__(self, frame: Callable[[Observation], np.ndarray]) -> None:
        self.frame, self.frames = frame, []

    def on_reset(self, obs, info, goal) -> None:
        self.frames = [self.frame(obs)]

    def on_step(self, event: StepEvent) -> None:
        self.frames.append(self.frame(event.obs))


class StoreRecorder(Hook):
    """Keeps a closed-loop episode as dataset arrays: each observation with the action taken from
    it, the last with zeros, cut to the store's `length` frames (`episode`: name -> [length, ...];
    None when the episode ended before `length` frames)."""

    def __init__(self, length: int) -> None:
        if length < 2:
            raise ConfigError(f"an episode needs at least 2 frames, got length {length}")
        self.length, self.frames, self.episode, self._last = length, {}, None, None

    def on_reset(self, obs, info, goal) -> None:
        self.frames, self.episode, self._last = {}, None, (obs, dict(info))

    def on_step(self, event: StepEvent) -> None:
        from vismpc.data.store import append_frame  # (control stays free of the store's imports)

        # the action the robot ran: a wrapper that changes it (e.g. `ReflexActions`) says so in the info
        append_frame(self.frames, *self._last, event.record.info.get("applied_action", event.record.action))
        self._last = (event.obs, dict(event.record.info))

    def on_end(self, record: EpisodeRecord) -> None:
        if not self.frames:
            return  # no step was taken
        from vismpc.data.store import append_frame

        append_frame(self.frames, *self._last, np.zeros_like(self.frames["action"][-1]))
        if len(self.frames["action"]) < self.length:
            return  # ended early: a store episode has a fixed length
        self.episode = {k: np.stack(v[:self.length]) for k, v in self.frames.items()}
        self.episode["action"][-1] = 0.0  # no action is taken from a store episode's last frame


class PlanProgress(Hook):
    """A progress bar of an episode's MPC steps (on stderr): each plan's planning time, the ETA,
    and the distance `measure(info)` (e.g. to the goal) when one is given."""

    def __init__(self, plans: int, desc: str = "mpc", measure: Callable[[dict], float | None] | None = None,
                 disable: bool = False) -> None:
        self.plans, self.desc, self.measure, self.disable, self.bar = plans, desc, measure, disable, None
        self.info: dict = {}

    def on_step(self, event: StepEvent) -> None:
        self.info = event.record.info

    def on_executed(self, event: PlanEvent) -> None:
        if self.bar is None:  # drawn once the first plan is done: an error in it prints alone
            from tqdm import tqdm

            self.bar = tqdm(total=self.plans, desc=self.desc, unit="plan", disable=self.disable, dynamic_ncols=True)
        postfix = {"plan": f"{event.record.plan_time_s:.2f}s"}
        value = self.measure(self.info) if self.measure is not None else None
        if value is not None:
            postfix["distance"] = f"{value:.1f}"
        self.bar.set_postfix(postfix, refresh=False)
        self.bar.update(1)

    def on_end(self, record: EpisodeRecord) -> None:
        if self.bar is not None:
            self.bar.close()

    def on_abort(self, error: BaseException) -> None:
        if self.bar is not None:  # erased, so the error's one line stands alone
            self.bar.leave = False
            self.bar.close()


class StopFlag(Hook):
    """Ends the episode after the current real step once `stop(reason)` was called (a signal
    handler, a stop button); `reason` says why, None while running."""

    def __init__(self) -> None:
        self.reason: str | None = None

    def stop(self, reason: str = "stopped") -> None:
        self.reason = reason

    def wants_stop(self) -> bool:
        return self.reason is not None
