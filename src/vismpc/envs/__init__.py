"""MuJoCo pushing environments, registered with Gymnasium as `vismpc/<Variant>-v0`."""

from vismpc.envs.policy import RandomPushConfig, RandomPushPolicy
from vismpc.envs.registration import ENV_IDS, make_env, register_envs
from vismpc.envs.tabletop import VARIANTS, EnvConfig, EnvState, TabletopPushEnv, variant_config

register_envs()

__all__ = ["ENV_IDS", "VARIANTS", "EnvConfig", "EnvState", "TabletopPushEnv", "make_env", "variant_config",
           "register_envs", "RandomPushConfig", "RandomPushPolicy"]
