"""Baseline policies for any env with image observations (a `PixelEnv`), to compare a planner with.

Each is a factory `(env, rng) -> policy`, the policy `(obs, info) -> action [A]` float32, as the
collection policies are (`vismpc.data.collect`):

- random: uniformly random actions within the bounds (a random allowed value in discrete dimensions);
- collection_policy: the collector's default for external envs, temporally correlated noise
  (`CorrelatedNoisePolicy` with `CorrelatedNoiseConfig()`);
- hold: the action that changes nothing (`PixelEnv.hold`): zero for velocities or forces, the current
  position for position targets (`absolute_actions`), where a zero action is a target like any
  other and moves the robot there.

`vismpc.control.PolicyController` runs any of them through `run_episode`, like an MPC controller.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from vismpc.envs.adapters import CorrelatedNoiseConfig, CorrelatedNoisePolicy, env_action_spec, find_pixel_env
from vismpc.errors import ConfigError

Policy = Callable[[dict, dict], np.ndarray]  # (obs, info) -> action [A]


def random_actions(env, rng: np.random.Generator) -> Policy:
    """Uniformly random actions in `env`'s action spec."""
    spec = env_action_spec(env)
    low, high = spec.low().numpy(), spec.high().numpy()
    discrete = {i: np.asarray(spec.dims[i].values, np.float32) for i in spec.discrete_index}

    def act(obs, info) -> np.ndarray:
        action = rng.uniform(low, high).astype(np.float32)
        for i, values in discrete.items():
            action[i] = rng.choice(values)
        return action
    return act


def collection_policy(env, rng: np.random.Generator) -> Policy:
    """The external envs' default collection policy (`CorrelatedNoisePolicy`, default config)."""
    return CorrelatedNoisePolicy(env_action_spec(env), CorrelatedNoiseConfig(), rng)


def hold(env, rng: np.random.Generator) -> Policy:
    """The action that changes nothing, each step (`PixelEnv.hold`)."""
    pixel = find_pixel_env(env)
    if pixel is None:
        raise ConfigError("the hold baseline needs an env in vismpc's schema: wrap it in vismpc.envs.adapters.PixelEnv")
    return lambda obs, info: pixel.hold(obs)


BASELINES: dict[str, Callable[[object, np.random.Generator], Policy]] = {
    "random": random_actions, "collection_policy": collection_policy, "hold": hold}


def baseline(name: str) -> Callable[[object, np.random.Generator], Policy]:
    """The baseline policy factory `name`, else a one-line error naming the choices."""
    if name not in BASELINES:
        raise ConfigError(f"unknown baseline {name!r}: choose one of {', '.join(BASELINES)}")
    return BASELINES[name]
