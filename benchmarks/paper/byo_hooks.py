"""The hooks a user writes to bring panda-gym's `PandaPush-v3` (PyBullet) to vismpc, as
`benchmarks/paper/byo_env.py` uses them: a small module of the kind `vismpc evaluate --env gym:<id>
--ground-truth module:function --task-sampler module:function` takes (run from this folder, or with
it on PYTHONPATH).

- `PandaPushContinuing-v3` (`gym:byo_hooks:PandaPushContinuing-v3`): PandaPush-v3 whose episodes
  run to its 50-step time limit instead of ending at success. panda-gym ends an episode as soon as
  the cube is within 5 cm of the goal (`terminated = is_success`), which also happens at reset in
  about 8% of its scenes (cube and goal are drawn independently in the same 30 cm square); vismpc's
  store holds episodes of one fixed length, so collection refuses an episode an env ends early.
  `info["is_success"]` is still the env's own success flag, after every step.
- `panda_objects(env)`: the ground truth, the cube (body "object") and the goal
  (`env.unwrapped.task.goal`, the translucent target cube) as world points [2,3] (metres) with the
  camera of panda-gym's render (`vismpc.envs.pybullet_truth.panda_gym_camera`); for evaluation and
  dataset statistics only, never an observation.
- `object_to_marker(env, seed)`: the task sampler: the designated pixel on the cube, its goal pixel
  on the goal marker (object 0 to object 1 of the ground truth: also right for Pusher-v5 with
  `--ground-truth-bodies object,goal`). The env samples its own goal, so success is the env's own
  `is_success` and the distance the cube's to the goal.
- `panda_robot_pixel(env, world)`, `pusher_robot_pixel(env, world)`: the robot-pixel hooks of the
  reach term (`vismpc evaluate --robot-pixel`, `vismpc.mpc.robot_pixel_hook`): the end effector's
  predicted x-y (PandaPush: the proprio's first two entries, `observation[0:6]`; Pusher-v5: entries
  14-15 of the proprio `0:17`, the fingertip; metres) at the object's centre height, projected
  through the env's camera (`vismpc.mpc.ProjectedRobot`), and the pushing spot behind the object in
  the model's pixels.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from vismpc.envs.pybullet_truth import panda_gym_camera

CONTINUING = "PandaPushContinuing-v3"
REACH_SPOT_M = 0.03         # PandaPush: the pushing spot behind the cube, its half-size + a fingertip
PANDA_PUSH_HEIGHT = 0.02    # PandaPush: the cube's centre height, where the projected end effector pushes
PUSHER_SPOT_M = 0.06        # Pusher-v5: the pushing spot behind the object, its 5 cm radius + a fingertip
PUSHER_OBJECT_HEIGHT = -0.275  # Pusher-v5: the object's centre height (its body origin, m)


class ContinueAfterSuccess(gym.Wrapper):
    """Never ends an episode at success (`terminated` is always False); the time limit still truncates."""

    def step(self, action):
        obs, reward, _, truncated, info = self.env.step(action)
        return obs, reward, False, truncated, info


def make_continuing(**kwargs) -> gym.Env:
    """PandaPush-v3 (the same kwargs) without its end at success, under its own 50-step time limit."""
    import panda_gym  # noqa: F401  (registers PandaPush-v3)

    return ContinueAfterSuccess(gym.make("PandaPush-v3", **kwargs))


if CONTINUING not in gym.registry:
    # the inner gym.make already applies PandaPush-v3's time limit; none added here
    gym.register(CONTINUING, entry_point=make_continuing)


def panda_objects(env):
    """`([cube, goal] [2,3] metres, camera)`: a ground-truth hook (`vismpc.envs.ground_truth`)."""
    base = env.unwrapped
    points = np.stack([np.asarray(base.sim.get_base_position("object"), float), np.asarray(base.task.goal, float)])
    return points, panda_gym_camera(env)


def object_to_marker(env, seed: int) -> dict:
    """A task sampler: the designated pixel on object 0 (the cube, Pusher's object), its goal on object 1
    (the goal marker), both where the ground truth projects them after `env.reset(seed=seed)`."""
    pixels = env.object_pixels()
    if pixels is None or len(pixels) < 2:
        raise ValueError("object_to_marker needs ground truth of two objects: the object and the goal marker")
    return {"designated": [pixels[0].tolist()], "goals": [pixels[1].tolist()]}


def projected_robot_pixel(K, world_from_camera, world, height: float, spot_m: float, index: int = 0,
                          workspace: float = 1.0):
    """`(robot, offset)` of a robot-pixel hook for an end effector whose world x-y is the robot state's
    entries `index:index+2`: `vismpc.mpc.ProjectedRobot` at `height` (m) through the camera, and the
    pushing spot `spot_m` behind the object in the model's pixels (at the depth of the world origin's
    point at `height`, the table's centre for both envs)."""
    import torch

    from vismpc.envs.cameras import project
    from vismpc.mpc import ProjectedRobot

    K, pose = np.asarray(K, float), np.asarray(world_from_camera, float)
    scale = torch.tensor([m / o for m, o in zip(world.size, world.obs_size, strict=True)], dtype=torch.float32)
    robot = ProjectedRobot(torch.tensor(K, dtype=torch.float32), torch.tensor(pose, dtype=torch.float32), height,
                           workspace, scale, index)
    depth = project(np.array([0.0, 0.0, height]), K, pose)[2]
    return robot, float(K[1, 1] * spot_m / depth * scale[1])


def panda_robot_pixel(env, world):
    """PandaPush's robot-pixel hook: the end effector's x-y (proprio `observation[0:6]`, entries 0-1)
    at the cube's centre height through the render camera; the spot REACH_SPOT_M behind the cube."""
    cam = panda_gym_camera(env)
    return projected_robot_pixel(cam["K"], cam["world_from_camera"], world, PANDA_PUSH_HEIGHT, REACH_SPOT_M)


def pusher_robot_pixel(env, world):
    """Pusher-v5's robot-pixel hook: the fingertip's x-y (proprio `0:17`: joint angles, velocities and
    the fingertip `tips_arm` position, entries 14-15) at the object's centre height through the free
    camera (vismpc's MuJoCo camera, `env.camera_params()`); the spot PUSHER_SPOT_M behind the object."""
    cam = env.camera_params()[0]
    return projected_robot_pixel(cam["K"], cam["world_from_camera"], world, PUSHER_OBJECT_HEIGHT, PUSHER_SPOT_M,
                                 index=14, workspace=2.0)
