"""Tasks of the gripper scene (Visual Foresight §7, §8.2.2), given by pixels in both camera views.

- relocate: move object 0 to a target on the table 10-18 cm away (the paper's object relocation
  benchmark; the plan may push or grasp it). Success: its centre within 5 cm of the target.
- lift: raise object 0 by 10 cm where it is, a 3-D task only the two views together define (in the
  front view alone "up" and "away from the camera" look alike). Success: 8 cm or more higher.

A task's designated pixel is object 0's mean top point projected into each view and its goal
pixels are the target's projections, view-major `[V,2]`, equally weighted (no registration in this
scene yet). Scored from the simulator (`Task.goal_point`, `TaskResult.final_dist_cm`, `lift_cm`).
"""

from __future__ import annotations

import numpy as np

from vismpc.envs.tabletop import TabletopPushEnv
from vismpc.errors import ConfigError
from vismpc.evaluate.visual_tasks import Task, object_pixels

RELOCATE_RANGE = (0.10, 0.18)  # m between object 0's start and its target
LIFT_HEIGHT = 0.10             # m the lift goal raises the object
RELOCATE_SUCCESS_CM = 5.0      # relocation: within 5 cm of the target
LIFT_SUCCESS_CM = 8.0          # lift: raised at least 8 cm


def sample_relocate_task(env: TabletopPushEnv, seed: int) -> Task:
    """Object 0 and a target on the table RELOCATE_RANGE away, inside the workspace and clear of object 1."""
    rng = np.random.default_rng(seed)
    margin = env.config.workspace - 0.04
    for _ in range(200):
        env.reset(seed=int(rng.integers(2**31)))
        pose = env.object_poses()
        angle = rng.uniform(-np.pi, np.pi)
        target = pose[0, :2] + rng.uniform(*RELOCATE_RANGE) * np.array([np.cos(angle), np.sin(angle)])
        if np.abs(target).max() < margin and np.linalg.norm(target - pose[1, :2]) > 0.07:
            return _task(env, seed, np.r_[target - pose[0, :2], 0.0])
    raise ConfigError(f"no relocation target fits the table for seed {seed}")


def sample_lift_task(env: TabletopPushEnv, seed: int) -> Task:
    """Object 0 where the scene put it; its goal LIFT_HEIGHT straight above."""
    env.reset(seed=int(np.random.default_rng(seed).integers(2**31)))
    return _task(env, seed, np.array([0.0, 0.0, LIFT_HEIGHT]))


def _task(env: TabletopPushEnv, seed: int, move: np.ndarray) -> Task:
    """Object 0's task to move by `move [3]` (m): designated and goal pixels in every view."""
    if not env.gripper:
        raise ConfigError("gripper tasks need the grasp scene (a gripper env)")
    views = tuple(range(len(env.camera_names)))
    top = env.object_points().mean(1)[0]
    designated = np.concatenate([object_pixels(env, v)[:1] for v in views])
    goals = np.concatenate([object_pixels(env, v, (top + move)[None]) for v in views])
    return Task(seed, env.get_state(), designated, goals, objects=(0,), weights=(1.0,) * len(views), views=views,
                goal_point=env.object_poses()[0, :3] + move)


def success(kind: str, final_dist_cm: float, lift_cm: float) -> bool:
    """Whether a relocate or lift task succeeded."""
    return lift_cm >= LIFT_SUCCESS_CM if kind == "lift" else final_dist_cm <= RELOCATE_SUCCESS_CM


GRASP_SAMPLERS = {"relocate": sample_relocate_task, "lift": sample_lift_task}
