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
- `panda_robot_pixel(env, world)`: the robot-pixel hook of the reach term (`vismpc evaluate
  --robot-pixel`, `vismpc.mpc.robot_pixel_hook`): the end effector's predicted x-y (the proprio's
  first two entries, `observation[0:6]`, metres) at the cube's centre height, projected through the
  render camera (`vismpc.mpc.ProjectedRobot`), and the pushing spot REACH_SPOT_M behind the cube in
  the model's pixels.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from vismpc.envs.pybullet_truth import panda_gym_camera

CONTINUING = "PandaPushContinuing-v3"
REACH_SPOT_M = 0.03         # the pushing spot behind the cube: its half-size + a fingertip
PANDA_PUSH_HEIGHT = 0.02    # the cube's centre height: where the projected end effector pushes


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


def panda_robot_pixel(env, world):
    """`(robot, offset)`: a robot-pixel hook (`vismpc.mpc.robot_pixel_hook`), see the module docstring."""
    import torch

    from vismpc.envs.cameras import project
    from vismpc.mpc import ProjectedRobot

    cam = panda_gym_camera(env)
    K, pose = np.asarray(cam["K"]), np.asarray(cam["world_from_camera"])
    scale = torch.tensor([m / o for m, o in zip(world.size, world.obs_size, strict=True)], dtype=torch.float32)
    robot = ProjectedRobot(torch.tensor(K, dtype=torch.float32), torch.tensor(pose, dtype=torch.float32),
                           PANDA_PUSH_HEIGHT, 1.0, scale)
    depth = project(np.array([0.0, 0.0, PANDA_PUSH_HEIGHT]), K, pose)[2]  # the cube's start region's depth
    return robot, float(K[1, 1] * REACH_SPOT_M / depth * scale[1])
