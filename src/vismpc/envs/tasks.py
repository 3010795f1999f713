"""Init/goal task sampling and pose error, per the keypoint paper's protocol (§9.2).

A goal is made by applying random control for 15 steps from the initial state; pairs whose object
moved too little in translation or in rotation are rejected. Errors come from simulator ground truth.
By default the initial state is taken once the random pusher has walked up behind the object
(`start="contact"`), so that all 15 steps push: 200 top-down pairs then start 12.7 cm / 28.8 deg
apart on average (the paper: 11.3 cm / 32 deg). From the reset state (`start="reset"`) part of the
steps are spent walking and the pairs start 5.8 cm / 23 deg apart.

Success is the paper's hardware criterion: position error < SUCCESS_POS_CM and angle error <
SUCCESS_ANGLE_DEG. The env (`TabletopPushEnv.set_goal`) reports both in every step's info.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from vismpc.envs.policy import RandomPushConfig, RandomPushPolicy
from vismpc.errors import ConfigError

if TYPE_CHECKING:  # tabletop imports this module (success criterion), so only for annotations
    from vismpc.envs.tabletop import EnvState, TabletopPushEnv

SUCCESS_POS_CM = 3.0     # the keypoint paper's hardware success criterion: position error < 3 cm
SUCCESS_ANGLE_DEG = 30.0  # ... and angle error < 30 degrees

TASK_STARTS = {"contact": "once the random pusher reaches the object", "reset": "right after reset"}


def check_task_start(start: str) -> None:
    """Raises ConfigError unless `start` names one of TASK_STARTS."""
    if start not in TASK_STARTS:
        raise ConfigError(f"unknown task start {start!r}: {' or '.join(TASK_STARTS)}")


@dataclass
class PushTask:
    """One init/goal pair: exact simulator states, the goal observation, both object poses [O,7] and
    the object `obj` whose displacement was checked (the one `env.set_goal(task)` judges)."""

    seed: int
    init_state: EnvState
    goal_state: EnvState
    goal_obs: dict
    init_pose: np.ndarray
    goal_pose: np.ndarray
    obj: int = 0

    def displacement(self, obj: int | None = None) -> tuple[float, float]:
        """(cm, degrees) between the initial and goal pose of object `obj` (default: the task's)."""
        k = self.obj if obj is None else obj
        return pose_error(self.init_pose[k], self.goal_pose[k])


def rotation_angle_deg(q_a: np.ndarray, q_b: np.ndarray) -> float:
    """Angle in degrees of the relative rotation between unit quaternions (w, x, y, z)."""
    dot = abs(float(np.dot(q_a, q_b)) / (np.linalg.norm(q_a) * np.linalg.norm(q_b)))
    return float(np.degrees(2.0 * np.arccos(min(1.0, dot))))


def quat_yaw(quat: np.ndarray) -> np.ndarray:
    """Yaw `[...]` (rad, about the world z axis) of unit quaternions `[...,4]` (w, x, y, z)."""
    w, x, y, z = np.moveaxis(np.asarray(quat, dtype=np.float64), -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def pose_error(pose: np.ndarray, goal: np.ndarray) -> tuple[float, float]:
    """Position error in cm (x-y plane) and rotation error in degrees between poses [7]."""
    pos_cm = 100.0 * float(np.linalg.norm(np.asarray(pose[:2]) - np.asarray(goal[:2])))
    return pos_cm, rotation_angle_deg(np.asarray(pose[3:7]), np.asarray(goal[3:7]))


def is_success(pos_cm: float, angle_deg: float) -> bool:
    """The paper's criterion: position error < SUCCESS_POS_CM and angle error < SUCCESS_ANGLE_DEG."""
    return bool(pos_cm < SUCCESS_POS_CM and angle_deg < SUCCESS_ANGLE_DEG)


def pose_distance(pos_cm: float, angle_deg: float) -> float:
    """pos_cm / SUCCESS_POS_CM + angle_deg / SUCCESS_ANGLE_DEG: each term is 1 at the success threshold.
    The env's reward with a goal is its negative."""
    return float(pos_cm / SUCCESS_POS_CM + angle_deg / SUCCESS_ANGLE_DEG)


def sample_task(env: TabletopPushEnv, seed: int, goal_steps: int = 15, min_pos_cm: float = 3.0,
                min_angle_deg: float = 10.0, max_tries: int = 200, obj: int = 0, start: str = "contact") -> PushTask:
    """Samples an init/goal pair: reset (and, for start="contact", walk up to an object), random
    pushing for `goal_steps`, reject if too close.

    Deterministic in `seed`; the env is left at the initial state of the returned task, without a
    goal (each reset clears it; `env.set_goal(task)` sets one).
    """
    check_task_start(start)
    rng = np.random.default_rng(seed)
    for _ in range(max_tries):
        task_seed = int(rng.integers(2**31))
        env.reset(seed=task_seed)
        policy = RandomPushPolicy(RandomPushConfig(p_aim=1.0), np.random.default_rng(task_seed))
        if start == "contact":
            policy.approach(env)
        init_state, init_pose = env.get_state(), env.object_poses()
        obs = None
        for _ in range(goal_steps):
            obs, *_ = env.step(policy.act(env))
        goal_pose = env.object_poses()
        pos_cm, angle_deg = pose_error(init_pose[obj], goal_pose[obj])
        if pos_cm >= min_pos_cm and angle_deg >= min_angle_deg:
            task = PushTask(task_seed, init_state, env.get_state(), obs, init_pose, goal_pose, obj)
            env.set_state(init_state)
            return task
    raise ConfigError(f"no init/goal pair moved the object by >= {min_pos_cm} cm and >= {min_angle_deg} deg "
                      f"in {max_tries} tries; lower the thresholds")
