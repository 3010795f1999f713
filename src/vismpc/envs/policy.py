"""The scripted random pushing policy, shared by data collection and task sampling.

It follows both papers' scripted collectors: pushes in random directions with temporally correlated
noise, biased towards the objects so that most episodes move one. It reads object positions from the
simulator, as the papers' scripted collectors do; models never see them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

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
