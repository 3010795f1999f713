"""Autonomous data collection: episode rollout with a random policy, on parallel workers
(`vismpc.parallel`), resumable. For vismpc's scenes and for any Gymnasium env with image
observations (`vismpc.envs.adapters`).

A policy is `(obs, info) -> action [A]`, made per episode by a factory `(env, rng) -> policy`.
Defaults: vismpc's scenes use their scripted random pusher or gripper (`vismpc.envs.policy`, kept
there so that task sampling needs nothing from `vismpc.data`; it reads object positions from the
simulator, as the papers' scripted collectors do); an external env gets temporally correlated
noise (`CorrelatedNoisePolicy`). Pass your own factory to collect with a scripted policy, or
`vismpc.seeking.SeekingConfig` (a callable config: a factory) for interaction-seeking MPC.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import closing
from dataclasses import asdict, dataclass, is_dataclass
from functools import partial
from pathlib import Path

import numpy as np

from vismpc.data.store import EpisodeStore, append_frame
from vismpc.envs import TabletopPushEnv, make_env
from vismpc.envs.adapters import (
    CorrelatedNoiseConfig,
    CorrelatedNoisePolicy,
    GymEnvSpec,
    PixelEnv,
    is_gym_name,
    size_hint,
)
from vismpc.envs.policy import RandomGraspConfig, RandomPushConfig, RandomPushPolicy, random_policy
from vismpc.envs.registration import variant_name
from vismpc.envs.tabletop import variant_config
from vismpc.errors import ConfigError, DatasetError
from vismpc.parallel import check_reachable, parallel_imap

DEFAULT_POLICY = RandomPushConfig()
PolicyConfig = RandomPushConfig | RandomGraspConfig | CorrelatedNoiseConfig
Policy = Callable[[dict, dict], np.ndarray]  # (obs, info) -> action [A]
PolicyFactory = Callable[[object, np.random.Generator], Policy]  # (env, rng) -> a policy for one episode
__all__ = ["CorrelatedNoiseConfig", "RandomGraspConfig", "RandomPushConfig", "RandomPushPolicy", "collect",
           "collect_episode"]


def episode_seed(seed: int, index: int) -> int:
    """The seed of episode `index`: independent of worker count and of resuming."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1, dtype=np.uint32)[0])


def make_policy(env, policy: PolicyConfig | PolicyFactory | None, rng: np.random.Generator) -> Policy:
    """The episode's policy `(obs, info) -> action`: a factory's, or the default one for `env` with
    `policy` as its config (None: defaults)."""
    if callable(policy):  # a factory (configs are not callable; a callable config is one, e.g. vismpc.seeking's)
        return policy(env, rng)
    if isinstance(env.unwrapped, TabletopPushEnv):
        scripted = random_policy(env.unwrapped, policy, rng)
        return lambda obs, info: scripted.act(env.unwrapped)
    if policy is not None and not isinstance(policy, CorrelatedNoiseConfig):
        raise ConfigError(f"an external env takes a CorrelatedNoiseConfig or a policy factory, got "
                          f"{type(policy).__name__}")
    return CorrelatedNoisePolicy(env.spec_actions, policy or CorrelatedNoiseConfig(), rng)


def collect_episode(env, seed: int, length: int, policy: PolicyConfig | PolicyFactory | None = None
                    ) -> dict[str, np.ndarray]:
    """One episode of `length` frames; returns the store's arrays, each [length,...]. env: a vismpc
    scene or a `PixelEnv`; policy: a config of the env's default policy, or a factory (see the
    module docstring). Ground truth (`GROUND_TRUTH_KEYS`: the simulator's, or an external env's object
    pixels from its ground-truth hook) is recorded where the info has it."""
    if length < 2:
        raise ConfigError(f"episode length must be at least 2 frames, got {length}")
    obs, info = env.reset(seed=seed)
    act = make_policy(env, policy, np.random.default_rng(seed))
    frames: dict[str, list] = {}
    for _ in range(length - 1):
        action = np.asarray(act(obs, info), np.float32)
        if not np.isfinite(action).all():
            raise ConfigError(f"the collection policy returned a non-finite action {action.tolist()}")
        append_frame(frames, obs, info, action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:  # an episode of the store has a fixed length: the env ended it early
            raise DatasetError(f"the env {'terminated' if terminated else 'truncated'} the episode after "
                               f"{len(frames['action'])} steps, before its {length} frames; collect shorter "
                               f"episodes (--length)")
    append_frame(frames, obs, info, np.zeros_like(action))
    return {k: np.stack(v) for k, v in frames.items()}


@dataclass(frozen=True)
class CollectSettings:
    """What defines a dataset's contents; a resumed run must match these exactly. env: a vismpc
    variant name or an external env's `GymEnvSpec`."""

    env: str | GymEnvSpec
    length: int
    seed: int
    env_overrides: tuple[tuple[str, object], ...] = ()
    policy: PolicyConfig | PolicyFactory = RandomPushConfig()

    @property
    def env_name(self) -> str:
        return self.env.name if isinstance(self.env, GymEnvSpec) else self.env

    def make_env(self):
        """The env collection steps: the bare vismpc scene, or the wrapped external env."""
        if isinstance(self.env, GymEnvSpec):
            return self.env.make()
        return make_env(self.env, **dict(self.env_overrides))

    def to_attrs(self) -> dict:
        policy = asdict(self.policy) if is_dataclass(self.policy) else {
            "factory": f"{getattr(self.policy, '__module__', '?')}.{getattr(self.policy, '__qualname__', '?')}"}
        attrs = {"env": self.env_name, "collection": {"length": self.length, "seed": self.seed,
                                                       "env_overrides": dict(self.env_overrides), "policy": policy}}
        if isinstance(self.env, GymEnvSpec):
            attrs["gym"] = self.env.to_dict()
        return attrs


def _open_or_create(out: Path, settings: CollectSettings) -> EpisodeStore:
    attrs = settings.to_attrs()
    if out.exists():
        store = EpisodeStore.open(out, mode="a")
        old = {k: store.attrs.get(k) for k in attrs}
        if old != json_roundtrip(attrs):
            raise DatasetError(f"{out}: exists with other collection settings ({old['env']}, "
                               f"{old['collection']}); use a new --out to collect different data")
        return store
    env = settings.make_env()
    try:
        obs, info = env.reset(seed=settings.seed)
        if isinstance(env, PixelEnv):  # an external env: sizes from its first observation; ground truth: its hook's
            big = {k: v for k, v in env.sizes.items() if max(v) > 256}
            if big:
                import warnings

                from vismpc.errors import VismpcWarning

                sizes = ", ".join(f"{k} {h}x{w}" for k, (h, w) in big.items())
                warnings.warn(VismpcWarning(f"{settings.env_name} renders {sizes}: vismpc's models run at 32-64 px "
                                            f"and every frame is stored at full size; "
                                            f"{size_hint(env, settings.env, next(iter(big)))}"), stacklevel=2)
            return EpisodeStore.create(out, cameras=env.camera_params(), action_dim=env.spec_actions.size,
                                       robot_dim=int(np.size(obs["robot"])), n_objects=0, depth="depth" in obs,
                                       episode_length=settings.length, attrs=attrs,
                                       object_pixels=len(info.get("object_pixels", ())))
        config = env.config
        return EpisodeStore.create(
            out, cameras=env.camera_params(), action_dim=4 if env.gripper else 2, robot_dim=env.robot_dim,
            n_objects=len(env.objects), depth=config.depth, episode_length=settings.length, grasp=env.gripper,
            attrs={**attrs, "env_config": config.to_dict()})
    finally:
        env.close()


def json_roundtrip(d: dict) -> dict:
    import json
    return json.loads(json.dumps(d))


class EpisodeWorker:
    """Holds one env and collects episodes by index: `worker(i) -> (seed, arrays)` (a
    `vismpc.parallel` worker, in this process or on a Ray actor)."""

    def __init__(self, settings: CollectSettings):
        self.settings = settings
        self.env = settings.make_env()

    def __call__(self, index: int) -> tuple[int, dict[str, np.ndarray]]:
        seed = episode_seed(self.settings.seed, index)
        return seed, collect_episode(self.env, seed, self.settings.length, self.settings.policy)

    def close(self) -> None:
        self.env.close()


def collect(env: str | GymEnvSpec, out: str | Path, episodes: int, length: int = 40, workers: int = 1,
            seed: int = 0, ray_address: str | None = None, env_overrides: dict | None = None, progress: bool = True,
            grasp_reflex: bool | None = None, policy: PolicyConfig | PolicyFactory | None = None) -> EpisodeStore:
    """Collects episodes (the env's random policy, or `policy`) into `out`, resuming an interrupted run
    of the same settings.

    env: a vismpc variant or Gymnasium id of one ('top-down', 'vismpc/TopDownPush-v0'), an external
    env as 'gym:<id>' or a `GymEnvSpec` (`vismpc.envs.adapters`). grasp_reflex: for a gripper
    scene, whether the gripper closes by itself near the table (§7; None: on); an error otherwise.
    policy: the default policy's config or a factory `(env, rng) -> (obs, info) -> action` (e.g.
    `vismpc.seeking.SeekingConfig`, interaction-seeking MPC; a factory's config is recorded when it is
    a dataclass, so a resumed run must give the same).

    Finishes with exactly `episodes` episodes, none duplicated: episode i always has the seed
    `episode_seed(seed, i)`, whichever worker collects it.
    """
    if episodes < 1 or length < 2 or workers < 1:
        raise ConfigError(f"need episodes >= 1, length >= 2, workers >= 1 (got {episodes}, {length}, {workers})")
    if is_gym_name(env) or isinstance(env, GymEnvSpec):
        spec = env if isinstance(env, GymEnvSpec) else GymEnvSpec.parse(env)
        if env_overrides or grasp_reflex is not None:
            raise ConfigError(f"{spec.name} is an external env: scene options and the grasp reflex do not apply "
                              f"(give gym.make keyword arguments as --env-kwargs)")
        spec = spec.resolved()  # "auto" images: the dataset records the sources they came from
        settings = CollectSettings(spec, length, seed, (), policy or CorrelatedNoiseConfig())
    else:
        env = variant_name(env)  # a Gymnasium id names its variant
        config = variant_config(env, **(env_overrides or {}))  # fails fast on an unknown env or option
        if grasp_reflex is not None and policy is not None:
            raise ConfigError("the grasp reflex is the random gripper policy's option; give a policy or the reflex")
        if config.robot == "gripper" and policy is None:
            policy = RandomGraspConfig(reflex=True if grasp_reflex is None else grasp_reflex)
        elif grasp_reflex is not None and config.robot != "gripper":
            raise ConfigError(f"env {env!r} has a pusher, not a gripper: the grasp reflex does not apply")
        settings = CollectSettings(env, length, seed, tuple(sorted((env_overrides or {}).items())),
                                   policy or RandomPushConfig())
    if ray_address:  # before anything is written
        check_reachable(ray_address)
    out = Path(out)
    store = _open_or_create(out, settings)
    if store.n_episodes > episodes:
        raise DatasetError(f"{out}: already holds {store.n_episodes} episodes, more than the {episodes} asked for")
    todo = list(range(store.n_episodes, episodes))
    if not todo:
        return store
    source = parallel_imap(partial(EpisodeWorker, settings), todo, workers, ray_address,
                           progress=f"collect {settings.env_name}" if progress else None, done=store.n_episodes)
    with closing(source):  # episodes arrive in index order, each stored (committed) at once
        for ep_seed, ep in source:
            store.append(ep, seed=ep_seed)
    return store
