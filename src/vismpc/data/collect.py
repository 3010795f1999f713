"""Autonomous data collection: episode rollout with the scripted random policy, on parallel
workers (`vismpc.parallel`), resumable.

The policy (`RandomPushConfig`, `RandomPushPolicy`) lives in `vismpc.envs.policy`, so that task
sampling in `vismpc.envs` needs nothing from `vismpc.data`; it is re-exported here unchanged.
"""

from __future__ import annotations

from contextlib import closing
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import numpy as np

from vismpc.data.store import EpisodeStore
from vismpc.envs import TabletopPushEnv, make_env
from vismpc.envs.policy import RandomGraspConfig, RandomPushConfig, RandomPushPolicy, random_policy
from vismpc.envs.registration import variant_name
from vismpc.envs.tabletop import variant_config
from vismpc.errors import ConfigError, DatasetError
from vismpc.parallel import check_reachable, parallel_imap

DEFAULT_POLICY = RandomPushConfig()
PolicyConfig = RandomPushConfig | RandomGraspConfig
__all__ = ["RandomGraspConfig", "RandomPushConfig", "RandomPushPolicy", "collect", "collect_episode"]


def episode_seed(seed: int, index: int) -> int:
    """The seed of episode `index`: independent of worker count and of resuming."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1, dtype=np.uint32)[0])


def collect_episode(env: TabletopPushEnv, seed: int, length: int,
                    policy: PolicyConfig | None = None) -> dict[str, np.ndarray]:
    """One episode of `length` frames; returns the store's arrays, each [length,...]. policy: the
    scripted policy's config for the env's robot (None: its defaults; the grasp reflex on)."""
    if length < 2:
        raise ConfigError(f"episode length must be at least 2 frames, got {length}")
    obs, info = env.reset(seed=seed)
    pol = random_policy(env, policy, np.random.default_rng(seed))
    frames: dict[str, list] = {}

    def record(o, i, action):
        for cam, img in o["rgb"].items():
            frames.setdefault(f"rgb/{cam}", []).append(img)
        for cam, img in o.get("depth", {}).items():
            frames.setdefault(f"depth/{cam}", []).append(img.astype(np.float16))
        frames.setdefault("robot", []).append(o["robot"])
        frames.setdefault("object_pose", []).append(i["object_pose"].astype(np.float32))
        frames.setdefault("object_points", []).append(i["object_points"].astype(np.float32))
        frames.setdefault("object_contacts", []).append(i["object_contacts"])
        if "object_lifted" in i:
            frames.setdefault("object_lifted", []).append(i["object_lifted"].astype(np.uint8))
        frames.setdefault("action", []).append(action)

    for _ in range(length - 1):
        action = pol.act(env)
        record(obs, info, action)
        obs, _, _, _, info = env.step(action)
    record(obs, info, np.zeros_like(action))
    return {k: np.stack(v) for k, v in frames.items()}


@dataclass(frozen=True)
class CollectSettings:
    """What defines a dataset's contents; a resumed run must match these exactly."""

    env: str
    length: int
    seed: int
    env_overrides: tuple[tuple[str, object], ...] = ()
    policy: PolicyConfig = RandomPushConfig()

    def to_attrs(self) -> dict:
        return {"env": self.env, "collection": {"length": self.length, "seed": self.seed,
                                                 "env_overrides": dict(self.env_overrides),
                                                 "policy": asdict(self.policy)}}


def _open_or_create(out: Path, settings: CollectSettings) -> EpisodeStore:
    attrs = settings.to_attrs()
    if out.exists():
        store = EpisodeStore.open(out, mode="a")
        old = {"env": store.attrs.get("env"), "collection": store.attrs.get("collection")}
        if old != json_roundtrip(attrs):
            raise DatasetError(f"{out}: exists with other collection settings ({old['env']}, "
                               f"{old['collection']}); use a new --out to collect different data")
        return store
    config = variant_config(settings.env, **dict(settings.env_overrides))
    env = TabletopPushEnv(config)
    try:
        env.reset(seed=settings.seed)
        store = EpisodeStore.create(
            out, cameras=env.camera_params(), action_dim=4 if env.gripper else 2, robot_dim=env.robot_dim,
            n_objects=len(env.objects), depth=config.depth, episode_length=settings.length, grasp=env.gripper,
            attrs={**attrs, "env_config": config.to_dict()})
    finally:
        env.close()
    return store


def json_roundtrip(d: dict) -> dict:
    import json
    return json.loads(json.dumps(d))


class EpisodeWorker:
    """Holds one env and collects episodes by index: `worker(i) -> (seed, arrays)` (a
    `vismpc.parallel` worker, in this process or on a Ray actor)."""

    def __init__(self, settings: CollectSettings):
        self.settings = settings
        self.env = make_env(settings.env, **dict(settings.env_overrides))

    def __call__(self, index: int) -> tuple[int, dict[str, np.ndarray]]:
        seed = episode_seed(self.settings.seed, index)
        return seed, collect_episode(self.env, seed, self.settings.length, self.settings.policy)

    def close(self) -> None:
        self.env.close()


def collect(env: str, out: str | Path, episodes: int, length: int = 40, workers: int = 1, seed: int = 0,
            ray_address: str | None = None, env_overrides: dict | None = None, progress: bool = True,
            grasp_reflex: bool | None = None) -> EpisodeStore:
    """Collects random-policy episodes into `out`, resuming an interrupted run of the same settings.

    grasp_reflex: for a gripper env, whether the gripper closes by itself near the table (§7;
    None: on); an error for a pusher env.

    Finishes with exactly `episodes` episodes, none duplicated: episode i always has the seed
    `episode_seed(seed, i)`, whichever worker collects it.
    """
    if episodes < 1 or length < 2 or workers < 1:
        raise ConfigError(f"need episodes >= 1, length >= 2, workers >= 1 (got {episodes}, {length}, {workers})")
    env = variant_name(env)  # a Gymnasium id names its variant
    config = variant_config(env, **(env_overrides or {}))  # fails fast on an unknown env or option
    if config.robot == "gripper":
        policy = RandomGraspConfig(reflex=True if grasp_reflex is None else grasp_reflex)
    elif grasp_reflex is not None:
        raise ConfigError(f"env {env!r} has a pusher, not a gripper: the grasp reflex does not apply")
    else:
        policy = RandomPushConfig()
    settings = CollectSettings(env, length, seed, tuple(sorted((env_overrides or {}).items())), policy)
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
                           progress=f"collect {env}" if progress else None, done=store.n_episodes)
    with closing(source):  # episodes arrive in index order, each stored (committed) at once
        for ep_seed, ep in source:
            store.append(ep, seed=ep_seed)
    return store
