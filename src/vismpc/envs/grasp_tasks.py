"""Tasks of the gripper scene (Visual Foresight §7, §8.2.2), given by pixels in both camera views.

- relocate: move object 0 to a target on the table 10-18 cm away (the paper's object relocation
  benchmark; the plan may push or grasp it). Success: its centre within 5 cm of the target.
- lift: raise object 0 by 10 cm where it is, a 3-D task only the two views together define (in the
  front view alone "up" and "away from the camera" look alike). Success: 8 cm or more higher.

Each also has a `_near` form (`relocate_near`, `lift_near`): the same scene with the gripper moved
to NEAR_RANGE beside object 0 and NEAR_HEIGHT above the table, so that the object is within one
plan's reach from the first plan. An easier benchmark than the paper's (its gripper starts anywhere
above the table), for telling "cannot find the object" from "cannot grasp it" apart.

A task's designated pixel is object 0's mean top point projected into each view and its goal
pixels are the target's projections, view-major `[V,2]`, equally weighted (no registration in this
scene yet). Scored from the simulator (`Task.goal_point`, `TaskResult.final_dist_cm`, `lift_cm`).

`ScriptedPickPlace` does a task from the simulator's true state (the benchmark's ceiling);
`scripted_episode` runs it, `scripted_midway` restarts a task part way through it (the drop test).
"""

from __future__ import annotations

from dataclasses import replace
from functools import partial

import numpy as np

from vismpc.envs.tabletop import TabletopPushEnv
from vismpc.envs.visual_tasks import Task, object_pixels
from vismpc.envs.wrappers import ResetToState
from vismpc.errors import ConfigError

RELOCATE_RANGE = (0.10, 0.18)  # m between object 0's start and its target
LIFT_HEIGHT = 0.10             # m the lift goal raises the object
RELOCATE_SUCCESS_CM = 5.0      # relocation: within 5 cm of the target
LIFT_SUCCESS_CM = 8.0          # lift: raised at least 8 cm
NEAR_RANGE = (0.02, 0.04)      # m: the _near tasks' gripper, horizontally from object 0's centre
NEAR_HEIGHT = (0.05, 0.07)     # m: and its fingertips above the table (over the tallest object, 4 cm)


def sample_relocate_task(env: TabletopPushEnv, seed: int, near: bool = False) -> Task:
    """Object 0 and a target on the table RELOCATE_RANGE away, inside the workspace and clear of object 1
    (`near`: the gripper then moved beside object 0 by `place_gripper_near`, from its own generator, so
    the objects and the target are the scene task's)."""
    rng = np.random.default_rng(seed)
    margin = env.config.workspace - 0.04
    for _ in range(200):
        env.reset(seed=int(rng.integers(2**31)))
        pose = env.object_poses()
        angle = rng.uniform(-np.pi, np.pi)
        target = pose[0, :2] + rng.uniform(*RELOCATE_RANGE) * np.array([np.cos(angle), np.sin(angle)])
        if np.abs(target).max() < margin and np.linalg.norm(target - pose[1, :2]) > 0.07:
            if near:
                place_gripper_near(env, np.random.default_rng([seed, 1]))
            return _task(env, seed, np.r_[target - pose[0, :2], 0.0])
    raise ConfigError(f"no relocation target fits the table for seed {seed}")


def sample_lift_task(env: TabletopPushEnv, seed: int, near: bool = False) -> Task:
    """Object 0 where the scene put it; its goal LIFT_HEIGHT straight above (`near`: as for relocate)."""
    env.reset(seed=int(np.random.default_rng(seed).integers(2**31)))
    if near:
        place_gripper_near(env, np.random.default_rng([seed, 1]))
    return _task(env, seed, np.array([0.0, 0.0, LIFT_HEIGHT]))


def place_gripper_near(env: TabletopPushEnv, rng: np.random.Generator) -> None:
    """The open gripper's fingertips NEAR_RANGE from object 0's centre in a random direction (inside the
    workspace) and NEAR_HEIGHT above the table, at rest; the objects stay where they are."""
    if not env.gripper:
        raise ConfigError("gripper tasks need the grasp scene (a gripper env)")
    centre, ws = env.object_poses()[0, :2], env.config.workspace
    angle = rng.uniform(-np.pi, np.pi)
    xy = np.clip(centre + rng.uniform(*NEAR_RANGE) * np.array([np.cos(angle), np.sin(angle)]), -ws, ws)
    env.place_gripper(np.r_[xy, rng.uniform(*NEAR_HEIGHT)])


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
    """Whether a relocate or lift task (`kind`: a GRASP_SAMPLERS name) succeeded."""
    return lift_cm >= LIFT_SUCCESS_CM if kind.startswith("lift") else final_dist_cm <= RELOCATE_SUCCESS_CM


class ScriptedPickPlace:
    """The `scripted` row's policy, an upper bound that reads the simulator's true state (no images):
    over object 0, down around it, close, carry it (lift: straight up by the task's height;
    relocate: 4 cm above the table to the target, down, open), each waypoint approached by a
    proportional controller at the env's speed limit. `act(env) -> [vx, vy, vz, close]`."""

    GRASP_Z = 0.004   # m: fingertip height to close at
    CARRY_Z = 0.04    # m: fingertip height while carrying to a target on the table
    CLOSE_STEPS = 3   # steps the fingers get to close before lifting

    def __init__(self, task: Task):
        self.goal = np.asarray(task.goal_point, dtype=float)
        self.k = task.objects[0]
        self.phase, self.closed_for, self.grasp_offset = "above", 0, 0.0

    def _waypoint(self, env: TabletopPushEnv, gripper: np.ndarray) -> tuple[np.ndarray, int]:
        obj = env.object_poses()[self.k, :3]
        if self.phase == "above":
            wp = np.r_[obj[:2], max(gripper[2], 0.06)]
            if np.linalg.norm(gripper[:2] - obj[:2]) < 0.005:
                self.phase = "down"
        if self.phase == "down":
            wp = np.r_[obj[:2], self.GRASP_Z]
            if gripper[2] < 2 * self.GRASP_Z:
                self.phase = "close"
        if self.phase == "close":
            self.closed_for += 1
            wp = np.r_[obj[:2], self.GRASP_Z]
            if self.closed_for > self.CLOSE_STEPS:
                self.phase, self.grasp_offset = "carry", obj[2] - gripper[2]
            return wp, 1
        if self.phase == "carry":
            lift = self.goal[2] - self.grasp_offset
            wp = np.r_[self.goal[:2], max(lift, self.CARRY_Z)]
            if np.linalg.norm(gripper[:2] - self.goal[:2]) < 0.005 and lift < self.CARRY_Z:
                self.phase = "place"
            return wp, 1
        if self.phase == "place":
            wp = np.r_[self.goal[:2], self.goal[2] - self.grasp_offset]
            return wp, int(gripper[2] > wp[2] + 0.003)
        return wp, 0

    def act(self, env: TabletopPushEnv) -> np.ndarray:
        gripper = env.robot_state()[:3]
        wp, close = self._waypoint(env, gripper)
        s = env.config.max_speed
        return np.r_[np.clip((wp - gripper) / env.config.dt, -s, s), close].astype(np.float32)


GRASP_PLANS = 10  # MPC steps of a gripper task: 30 real steps, the training episodes' length (the scripted
# upper bound, `ScriptedPickPlace`, lifts 10 of 10 in 30 steps and 2 of 10 in 18)
GRASP_SAMPLERS = {"relocate": sample_relocate_task, "lift": sample_lift_task,
                  "relocate_near": partial(sample_relocate_task, near=True),
                  "lift_near": partial(sample_lift_task, near=True)}


def scripted_episode(env: TabletopPushEnv, task: Task, steps: int) -> tuple[list[np.ndarray], list[dict], list[dict]]:
    """`ScriptedPickPlace` from `task.state` for up to `steps` real steps (fewer if the episode ends):
    its actions `[A]` each, and the observations and infos, the reset's first (one more than actions)."""
    obs, info = ResetToState(env).reset(options={"state": task.state})
    policy, actions, observations, infos = ScriptedPickPlace(task), [], [obs], [dict(info)]
    for _ in range(steps):
        actions.append(policy.act(env))
        obs, _, terminated, truncated, info = env.step(actions[-1])
        observations.append(obs)
        infos.append(info)
        if terminated or truncated:
            break
    return actions, observations, infos


def scripted_midway(env: TabletopPushEnv, task: Task, k: int, steps: int) -> tuple[Task, list[dict], np.ndarray]:
    """`ScriptedPickPlace` run `k` real steps from `task.state`: the task restarted there (its state,
    its designated pixels moved to where the objects now are), the observations `0..k` (a
    controller's context) and the script's next `steps` actions `[steps,A]`. An error where the
    script ends before `k + steps`."""
    actions = np.stack(scripted_episode(env, task, k + steps)[0])
    if len(actions) < k + steps:
        raise ConfigError(f"task {task.seed}: the scripted run ended after {len(actions)} steps, before {k + steps}")
    obs, info = ResetToState(env).reset(options={"state": task.state})
    history = [obs]
    for a in actions[:k]:
        obs, _, _, _, info = env.step(a)
        history.append(obs)
    later = replace(task, state=env.get_state(), designated=task.tracked_pixels(env, info["object_points"]))
    return later, history, actions[k:]
