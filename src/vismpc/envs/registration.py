"""Gymnasium ids for the variants, and one `make_env` that accepts a variant name or an id."""

from __future__ import annotations

import gymnasium as gym

from vismpc.envs.tabletop import VARIANTS, TabletopPushEnv
from vismpc.errors import ConfigError

ENV_IDS = {name: "vismpc/" + "".join(p.capitalize() for p in name.split("-"))
           + ("" if config.robot == "gripper" else "Push") + "-v0" for name, config in VARIANTS.items()}


def register_envs() -> None:
    """Registers every variant (idempotent), e.g. `gym.make("vismpc/TopDownPush-v0")`, with its
    episode length (`EnvConfig.max_episode_steps`, 40) as Gymnasium's TimeLimit: override it with
    `gym.make(id, max_episode_steps=100)`."""
    for name, env_id in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="vismpc.envs.tabletop:TabletopPushEnv",
                         kwargs={"config": name}, max_episode_steps=VARIANTS[name].max_episode_steps)


def variant_name(name: str) -> str:
    """The variant of a variant name ('top-down') or Gymnasium id ('vismpc/TopDownPush-v0')."""
    variant = {v: k for k, v in ENV_IDS.items()}.get(name, name)
    if variant not in VARIANTS:
        raise ConfigError(f"unknown env {name!r}: choose one of {', '.join(VARIANTS)} "
                          f"(or ids {', '.join(ENV_IDS.values())})")
    return variant


def make_env(name: str, **overrides) -> TabletopPushEnv:
    """A variant by name ('top-down') or Gymnasium id ('vismpc/TopDownPush-v0'), with config overrides.

    The bare env, no wrappers: it never truncates (callers step it as long as they like and use its
    methods directly); `gym.make(ENV_IDS[name], ...)` gives the Gymnasium-wrapped one with a TimeLimit.
    """
    return TabletopPushEnv(variant_name(name), **overrides)
