"""Analytic world models written in torch, and tiny Gymnasium envs running the same dynamics.

They implement the `WorldModel` protocol (`observe(obs_seq) -> state`, `rollout(state,
actions [B,H,A]) -> Prediction`) so that the MPC controller and planners can be tested in closed
loop before learned models exist.

- Point mass: a damped double integrator in the plane; action = acceleration in [-1,1]^2.
- Pusher and disc: a point pusher moved by velocity commands in [-1,1]^2 pushes a disc out of
  penetration (quasi-static contact, no friction torque): if the pusher ends a step inside the
  disc's radius, the disc is moved along the centre line until they just touch.

`precision='bf16'` runs the rollout arithmetic in bfloat16 (costs are still accumulated in fp32).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium
import numpy as np
import torch
from torch import Tensor

from vismpc.actions import ActionSpec
from vismpc.device import precision_dtype


def unroll(step, state: Tensor, actions: Tensor, params, dtype: torch.dtype) -> Tensor:
    """States `[B,H,S]` from `state [S]` under `actions [B,H,A]`, with `step(s [B,S], a [B,A], params)`."""
    s = state.to(actions.device, dtype).expand(actions.shape[0], -1)
    a = actions.to(dtype)
    out = []
    for t in range(actions.shape[1]):
        s = step(s, a[:, t], params)
        out.append(s)
    return torch.stack(out, 1)


@dataclass
class StatePrediction:
    """Predicted states `[B,H,S]` after each action, and the cost-relevant `latents [B,H,D]`
    (point mass: position and velocity; pusher: disc position) plus `pusher [B,H,2]` (pusher only)."""

    states: Tensor
    latents: Tensor
    pusher: Tensor | None = None


# ---- point mass ---------------------------------------------------------------------------------
@dataclass
class PointMassParams:
    dt: float = 0.1
    damping: float = 0.5  # velocity decay rate per second
    max_speed: float = 2.0


def point_mass_step(state: Tensor, action: Tensor, p: PointMassParams) -> Tensor:
    """One step of `state [...,4]` = (x, y, vx, vy) under acceleration `action [...,2]`."""
    pos, vel = state[..., :2], state[..., 2:]
    vel = (vel * (1 - p.damping * p.dt) + p.dt * action).clamp(-p.max_speed, p.max_speed)
    return torch.cat([pos + p.dt * vel, vel], dim=-1)


class PointMassModel:
    """WorldModel of the point mass; observations are arrays (x, y, vx, vy)."""

    spec = ActionSpec.box([-1.0, -1.0], [1.0, 1.0])

    def __init__(self, params: PointMassParams | None = None, precision: str = "fp32") -> None:
        self.params = params or PointMassParams()
        self.dtype = precision_dtype(precision)

    def observe(self, obs: Sequence) -> Tensor:
        """State `[4]` from the latest observation."""
        return torch.as_tensor(np.asarray(obs[-1]), dtype=torch.float32)

    def rollout(self, state: Tensor, actions: Tensor) -> StatePrediction:
        """States `[B,H,4]` after each of `actions [B,H,2]` from `state [4]`."""
        states = unroll(point_mass_step, state, actions, self.params, self.dtype)
        return StatePrediction(states=states, latents=states)


class PointMassEnv(gymnasium.Env):
    """The point mass as a Gymnasium env: reach `goal` (x, y) and stop; obs (x, y, vx, vy)."""

    metadata = {"render_modes": []}

    def __init__(self, params: PointMassParams | None = None, tolerance: float = 0.05, max_steps: int = 100):
        self.params = params or PointMassParams()
        self.tolerance = tolerance
        self.max_steps = max_steps
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        self.state = torch.zeros(4)
        self.state[:2] = torch.as_tensor(options.get("start", self.np_random.uniform(-1, 1, 2)), dtype=torch.float32)
        self.goal = torch.as_tensor(options.get("goal", self.np_random.uniform(-1, 1, 2)), dtype=torch.float32)
        self.steps = 0
        return self.state.numpy().copy(), self._info()

    def _info(self) -> dict:
        dist = float(torch.linalg.vector_norm(self.state[:2] - self.goal))
        return {"distance": dist, "success": dist < self.tolerance, "goal": self.goal.numpy().copy()}

    def step(self, action):
        a = torch.as_tensor(np.asarray(action, dtype=np.float32)).clamp(-1, 1)
        self.state = point_mass_step(self.state, a, self.params)
        self.steps += 1
        info = self._info()
        return self.state.numpy().copy(), -info["distance"], info["success"], self.steps >= self.max_steps, info


# ---- pusher and disc -----------------------------------------------------------------------------
@dataclass
class PusherParams:
    dt: float = 0.1
    speed: float = 1.0  # pusher speed at |action| = 1 (units per second)
    pusher_radius: float = 0.05
    disc_radius: float = 0.1


def pusher_step(state: Tensor, action: Tensor, p: PusherParams) -> Tensor:
    """One step of `state [...,4]` = (pusher x, y, disc x, y) under pusher velocity `action [...,2]`."""
    pusher = state[..., :2] + p.dt * p.speed * action
    disc = state[..., 2:]
    gap = disc - pusher
    dist = torch.linalg.vector_norm(gap.float(), dim=-1, keepdim=True).to(gap.dtype)
    reach = p.pusher_radius + p.disc_radius
    push = (reach - dist).clamp_min(0) * gap / dist.clamp_min(1e-6)
    return torch.cat([pusher, disc + push], dim=-1)


class PusherDiscModel:
    """WorldModel of the pusher and disc; observations are dicts {'pusher': [2], 'disc': [2]}."""

    spec = ActionSpec.box([-1.0, -1.0], [1.0, 1.0])

    def __init__(self, params: PusherParams | None = None, precision: str = "fp32") -> None:
        self.params = params or PusherParams()
        self.dtype = precision_dtype(precision)

    def observe(self, obs: Sequence[dict]) -> Tensor:
        """State `[4]` (pusher, disc) from the latest observation."""
        last = obs[-1]
        return torch.as_tensor(np.concatenate([last["pusher"], last["disc"]]), dtype=torch.float32)

    def rollout(self, state: Tensor, actions: Tensor) -> StatePrediction:
        """States `[B,H,4]` after each of `actions [B,H,2]`; latents are the disc positions."""
        states = unroll(pusher_step, state, actions, self.params, self.dtype)
        return StatePrediction(states=states, latents=states[..., 2:], pusher=states[..., :2])


@dataclass
class PusherDiscCost:
    """Cost of the pushing task, `[B]`: Σ_t ||disc_t - goal|| plus `approach` times
    Σ_t ||pusher_t - behind_t||, where behind_t is the contact point on the far side of the disc
    from the goal (shaping that brings the pusher to where pushing helps). goal: disc target `[2]`."""

    approach: float = 0.3
    params: PusherParams | None = None

    def __call__(self, pred: StatePrediction, goal: Tensor) -> Tensor:
        p = self.params or PusherParams()
        disc, pusher, goal = pred.latents.float(), pred.pusher.float(), goal.to(pred.latents.device).float()
        away = disc - goal
        away = away / torch.linalg.vector_norm(away, dim=-1, keepdim=True).clamp_min(1e-6)
        behind = disc + (p.pusher_radius + p.disc_radius) * away
        return (torch.linalg.vector_norm(disc - goal, dim=-1)
                + self.approach * torch.linalg.vector_norm(pusher - behind, dim=-1)).sum(1)


class PusherDiscEnv(gymnasium.Env):
    """Push the disc to `goal` (x, y) in the table [-1,1]^2; obs {'pusher': [2], 'disc': [2]}."""

    metadata = {"render_modes": []}

    def __init__(self, params: PusherParams | None = None, tolerance: float = 0.05, max_steps: int = 150):
        self.params = params or PusherParams()
        self.tolerance = tolerance
        self.max_steps = max_steps
        box = gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.observation_space = gymnasium.spaces.Dict({"pusher": box, "disc": box})
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        disc = options.get("disc", self.np_random.uniform(-0.3, 0.3, 2))
        pusher = options.get("pusher", self.np_random.uniform(-0.8, 0.8, 2))
        angle, radius = self.np_random.uniform(0, 2 * np.pi), self.np_random.uniform(0.3, 0.5)
        goal = options.get("goal", disc + radius * np.array([np.cos(angle), np.sin(angle)]))
        self.state = torch.as_tensor(np.concatenate([pusher, disc]), dtype=torch.float32)
        self.state = pusher_step(self.state, torch.zeros(2), self.params)  # resolve initial overlap
        self.goal = torch.as_tensor(goal, dtype=torch.float32)
        self.steps = 0
        return self._obs(), self._info()

    def _obs(self) -> dict:
        s = self.state.numpy()
        return {"pusher": s[:2].copy(), "disc": s[2:].copy()}

    def _info(self) -> dict:
        dist = float(torch.linalg.vector_norm(self.state[2:] - self.goal))
        return {"distance": dist, "success": dist < self.tolerance, "goal": self.goal.numpy().copy()}

    def step(self, action):
        a = torch.as_tensor(np.asarray(action, dtype=np.float32)).clamp(-1, 1)
        self.state = pusher_step(self.state, a, self.params)
        self.steps += 1
        info = self._info()
        return self._obs(), -info["distance"], info["success"], self.steps >= self.max_steps, info
