"""Gymnasium wrappers for closed-loop runs: start an episode at an exact simulator state, and hand
simulator ground truth to the one baseline allowed to read it under an explicit observation key.

Wrap in this order: `GroundTruthPoints(ResetToState(env))` (ground truth of the restored state).
Action repeat is a runner option (`vismpc.control.run_episode(repeat=...)`), so that hooks and the
model's context see every real step.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np


def current_observation(env) -> dict:
    """The observation of the env's current simulator state, with the keys reset/step return (RGB of
    every camera, "robot", and "depth" where the observation space has it), built from the env's
    public sensing API, so it is right after `set_state` too."""
    base = env.unwrapped
    obs = {"rgb": {c: base.render_camera(c, "rgb") for c in base.camera_names},
           "robot": base.robot_state().astype(np.float32)}
    if "depth" in base.observation_space.spaces:
        obs["depth"] = {c: base.render_camera(c, "depth") for c in base.camera_names}
    return obs


class ResetToState(gym.Wrapper):
    """`reset(options={"state": s})` starts the episode at the exact simulator state `s` (an
    `EnvState`, e.g. `PushTask.init_state`; its step count restarts at 0). An ordinary reset runs
    first with the other options, so every inner wrapper starts a new episode; the info returned is
    the ground truth of the restored state (the env's info for it, goal entries aside)."""

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        state = options.pop("state", None)
        obs, info = self.env.reset(seed=seed, options=options or None)
        if state is None:
            return obs, info
        base = self.env.unwrapped
        base.set_state(dataclasses.replace(state, step=0) if dataclasses.is_dataclass(state) else state)
        return current_observation(base), base.ground_truth()


class GroundTruthPoints(gym.ObservationWrapper):
    """Adds the simulator's fixed object points `[O,4,3]` (world frame, metres) to every observation
    as `obs["ground_truth"]["object_points"]`. Only for the GT-3D baseline: models meant to learn
    from pixels never get this wrapper."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        shape = np.shape(env.unwrapped.object_points())
        points = gym.spaces.Box(-np.inf, np.inf, shape, np.float64)
        self.observation_space = gym.spaces.Dict({**env.observation_space.spaces,
                                                  "ground_truth": gym.spaces.Dict({"object_points": points})})

    def observation(self, observation: dict) -> dict:
        return {**observation, "ground_truth": {"object_points": self.env.unwrapped.object_points()}}
