"""The scripted random policies (pushing; gripper with the grasp reflex), shared by data collection
and task sampling.

It follows both papers' scripted collectors: pushes in random directions with temporally correlated
noise, biased towards the objects so that most episodes move one. It reads object positions from the
simulator, as the papers' scripted collectors do; models never see them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from vismpc.errors import ConfigError

if TYPE_CHECKING:
    from vismpc.envs.tabletop import TabletopPushEnv


@dataclass(frozen=True)
class RandomPushConfig:
    """Scripted random pushing: pick an object and a random spot to push it to, walk behind it, push."""

    p_aim: float = 0.85        # probability that a segment pushes an object (else a random walk)
    segment_steps: tuple[int, int] = (15, 30)  # segment length range, steps
    goal_range: float = 0.12   # push goals are uniform in [-goal_range, goal_range]^2 metres
    standoff: float = 0.02     # distance behind the object's edge where a push starts, metres
    overshoot: float = 0.03    # how far past the push goal the pusher heads, metres
    beta: float = 0.5          # noise filter n_t = beta * u_t + (1 - beta) * n_{t-1}
    noise_scale: float = 0.2   # noise std as a fraction of max speed
    speed: tuple[float, float] = (0.6, 1.0)  # pushing speed range, fraction of max speed


class RandomPushPolicy:
    """Stateful scripted policy; `act(env)` returns an action [2] for the current state.

    A push segment walks to a point behind a random object (opposite a random push goal), then
    heads through the object to just past the goal; filtered Gaussian noise is added throughout.
    """

    def __init__(self, config: RandomPushConfig, rng: np.random.Generator):
        self.config, self.rng = config, rng
        self.noise = np.zeros(2)
        self.steps_left = 0
        self.waypoints: list[np.ndarray] = []
        self.speed = 1.0
        self.target: int | None = None  # the object this segment pushes (None: a random walk)

    def _new_segment(self, env: TabletopPushEnv) -> None:
        c, rng = self.config, self.rng
        self.steps_left = int(rng.integers(c.segment_steps[0], c.segment_steps[1] + 1))
        self.speed = rng.uniform(*c.speed) * env.config.max_speed
        self.target = None
        if rng.uniform() < c.p_aim:
            k = self.target = int(rng.integers(len(env.objects)))
            centre = env.object_poses()[k, :2]
            goal = rng.uniform(-c.goal_range, c.goal_range, size=2)
            direction = goal - centre
            direction /= np.linalg.norm(direction) + 1e-9
            clearance = env.footprint_radius(env.objects[k]) + c.standoff
            behind = centre - direction * clearance
            self.waypoints = [behind, goal + c.overshoot * direction]
            offset = env.data.qpos[:2] - centre
            if np.dot(offset, direction) > -0.5 * clearance:  # on the wrong side: walk around the object
                side = np.array([-direction[1], direction[0]])
                side *= np.sign(np.dot(offset, side)) or 1.0
                self.waypoints.insert(0, centre + side * clearance)
        else:
            ws = env.config.workspace
            self.waypoints = [rng.uniform(-ws, ws, size=2)]

    def _ensure_segment(self, env: TabletopPushEnv) -> None:
        if self.steps_left <= 0 or not self.waypoints:
            self._new_segment(env)

    def approach(self, env: TabletopPushEnv, max_steps: int = 100) -> None:
        """Steps `env` (at most `max_steps`) until the pusher stands behind an object it is about to push."""
        for _ in range(max_steps):
            self._ensure_segment(env)
            if self.target is not None and len(self.waypoints) == 1:
                return
            env.step(self.act(env))

    def act(self, env: TabletopPushEnv) -> np.ndarray:
        """The action [2] float32 (m/s) for the env's current state."""
        c = self.config
        self._ensure_segment(env)
        self.steps_left -= 1
        delta = self.waypoints[0] - env.data.qpos[:2]
        dist = np.linalg.norm(delta)
        if dist < 0.01:
            self.waypoints.pop(0)
        speed = self.speed if len(self.waypoints) == 1 else env.config.max_speed  # walk fast, push at random speed
        desired = delta / (dist + 1e-9) * min(speed, dist / env.config.dt)
        self.noise = c.beta * self.rng.normal(0, c.noise_scale * env.config.max_speed, 2) + (1 - c.beta) * self.noise
        return np.clip(desired + self.noise, -env.config.max_speed, env.config.max_speed).astype(np.float32)


@dataclass(frozen=True)
class RandomGraspConfig:
    """Scripted random gripper motion with the grasp reflex (Visual Foresight §7).

    Segments head for a random point (over a random object with probability p_aim, else anywhere),
    at table level with probability p_low, else at a random height, with filtered noise as the
    pushing policy's. reflex: the gripper closes by itself whenever the fingertips are below
    reflex_height above the table, and a new segment keeps it closed with probability p_hold (it
    carries what it holds), else opens it. Without the reflex the open/close command is a coin flip
    every step (random exploration): no other grasp-specific engineering either way."""

    reflex: bool = True
    reflex_height: float = 0.012  # m, fingertips above the table
    p_aim: float = 0.8
    p_low: float = 0.5
    p_hold: float = 0.7
    segment_steps: tuple[int, int] = (6, 15)
    aim_noise: float = 0.01       # m, std of the aim point around an object's centre
    beta: float = 0.5
    noise_scale: float = 0.15     # fraction of max speed


class RandomGraspPolicy:
    """Stateful scripted gripper policy; `act(env)` returns an action [4]: x-y-z velocity (m/s) and
    the close command (0 open, 1 close), after the reflex."""

    def __init__(self, config: RandomGraspConfig, rng: np.random.Generator):
        self.config, self.rng = config, rng
        self.noise = np.zeros(3)
        self.steps_left = 0
        self.target = np.zeros(3)
        self.close = 0.0

    def _new_segment(self, env) -> None:
        c, rng = self.config, self.rng
        self.steps_left = int(rng.integers(c.segment_steps[0], c.segment_steps[1] + 1))
        ws = env.config.workspace
        if rng.uniform() < c.p_aim:
            xy = env.object_poses()[int(rng.integers(len(env.objects))), :2] + rng.normal(0, c.aim_noise, 2)
        else:
            xy = rng.uniform(-ws, ws, 2)
        z = 0.0 if rng.uniform() < c.p_low else rng.uniform(0.03, env.config.max_height)
        self.target = np.array([*np.clip(xy, -ws, ws), z])
        self.close = float(self.close and rng.uniform() < c.p_hold)

    def reflex(self, env, close: float) -> float:
        """The close command after the reflex: 1 below reflex_height (with the reflex on), else `close`."""
        from vismpc.envs.reflex import GraspReflex

        if not self.config.reflex:
            return close
        return GraspReflex(height=self.config.reflex_height).command(env.robot_state()[2], close)

    def act(self, env) -> np.ndarray:
        """The action [4] float32 for the env's current state."""
        c = self.config
        if self.steps_left <= 0:
            self._new_segment(env)
        self.steps_left -= 1
        s = env.config.max_speed
        delta = self.target - env.robot_state()[:3]
        dist = np.linalg.norm(delta)
        desired = delta / (dist + 1e-9) * min(s, dist / env.config.dt)
        self.noise = c.beta * self.rng.normal(0, c.noise_scale * s, 3) + (1 - c.beta) * self.noise
        if c.reflex:
            self.close = self.reflex(env, self.close)
        else:  # random exploration of the gripper: an independent coin flip every step
            self.close = float(self.rng.uniform() < 0.5)
        return np.array([*np.clip(desired + self.noise, -s, s), self.close], dtype=np.float32)


def random_policy(env, config: RandomPushConfig | RandomGraspConfig | None, rng: np.random.Generator):
    """The scripted policy for `env`'s robot (a pusher or a gripper) with `config` (None: defaults)."""
    want = RandomGraspConfig if env.gripper else RandomPushConfig
    config = want() if config is None else config
    if not isinstance(config, want):
        raise ConfigError(f"a {env.config.robot} env needs a {want.__name__}, got a {type(config).__name__}")
    return (RandomGraspPolicy if env.gripper else RandomPushPolicy)(config, rng)
