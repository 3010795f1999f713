"""The grasp reflex (Visual Foresight §7) as one rule for the places that use it: the random
collector, a closed-loop run on the robot, and the planner's rollouts in that run.

The gripper closes by itself while its fingertips are below `height` above the table. The paper
uses it for data collection. Data collected with it never shows an open gripper at table level,
so a planner that may command one asks the video model about actions it never saw (and CEM finds
such actions whose predictions are wrong in its favour: `benchmarks/diagnose/grasp_diagnosis.py`). With the
reflex kept at run time (`PlanSettings.run_reflex`, `vismpc plan --run-reflex`) the robot closes
below the height whatever the plan says (`ReflexActions`), and the planner's rollouts apply the
same rule to the fingertip height integrated from the planned z velocity (`GraspReflex.plan`), so
the model is asked only about actions of the kind it was trained on.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from vismpc.errors import ConfigError

REFLEX_HEIGHT = 0.012  # m, fingertips above the table (the collector's default)


@dataclass(frozen=True)
class GraspReflex:
    """The reflex for an action `[.., A]` of x-y-z velocity (m/s, z at index `z`) and a close
    command (index `close`, 1 closes), with the fingertip height at index `z` of the robot vector.

    height: the reflex closes below it (m); dt: control period (s); floor, ceiling: the fingertip
    height's range (m), for integrating planned heights."""

    height: float = REFLEX_HEIGHT
    dt: float = 0.1
    floor: float = 0.0
    ceiling: float = float("inf")
    z: int = 2
    close: int = 3

    @classmethod
    def for_env(cls, env, height: float = REFLEX_HEIGHT) -> GraspReflex:
        """The reflex of a gripper env (`TabletopPushEnv` with `robot='gripper'`, or a wrapper of one)."""
        base = getattr(env, "unwrapped", env)
        if not getattr(base, "gripper", False):
            raise ConfigError("the grasp reflex needs a gripper env (e.g. grasp); this env has no gripper")
        return cls(height=height, dt=base.config.dt, floor=0.0, ceiling=base.config.max_height)

    def command(self, fingertip_z: float, close: float) -> float:
        """The close command after the reflex: 1 below `height`, else `close`."""
        return 1.0 if fingertip_z < self.height else float(close)

    def apply(self, action: np.ndarray, fingertip_z: float) -> np.ndarray:
        """One real step's action `[A]` with the reflex's close command."""
        out = np.array(action, dtype=np.float32, copy=True)
        out[self.close] = self.command(fingertip_z, out[self.close])
        return out

    def plan(self, robot: Tensor, actions: Tensor) -> Tensor:
        """Planned actions `[B,T,A]` (one per model step) from the robot vector `[R]` now, with the
        close command set to 1 at every step whose fingertip height, integrated from the planned z
        velocity (clamped to the height range), is below `height`."""
        z = robot.reshape(-1)[self.z].to(actions.device, torch.float32).expand(actions.shape[0])
        low = []
        for t in range(actions.shape[1]):
            low.append(z < self.height)
            z = (z + actions[:, t, self.z] * self.dt).clamp(self.floor, self.ceiling)
        out = actions.clone()
        out[..., self.close] = torch.where(torch.stack(low, 1), torch.ones_like(out[..., self.close]),
                                           out[..., self.close])
        return out


class ReflexActions(gym.ActionWrapper):
    """A gripper env whose robot keeps the grasp reflex: every step's close command is the reflex's
    for the fingertip height before the step. `info["applied_action"]` holds the action the robot
    ran (what a `StoreRecorder` keeps)."""

    def __init__(self, env: gym.Env, height: float = REFLEX_HEIGHT) -> None:
        super().__init__(env)
        self.reflex = GraspReflex.for_env(env, height)
        self._applied: np.ndarray | None = None

    def action(self, action):
        z = float(self.env.unwrapped.robot_state()[self.reflex.z])
        if isinstance(action, tuple | list):  # the space's (Box [3], Discrete) form
            action = np.concatenate([np.ravel(np.asarray(a, dtype=np.float32)) for a in action])
        self._applied = self.reflex.apply(np.asarray(action, dtype=np.float32).reshape(-1), z)
        return self._applied

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, {**info, "applied_action": self._applied}
