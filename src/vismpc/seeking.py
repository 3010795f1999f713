"""Interaction-seeking data collection for any env (ours; issue 43, part 2): `vismpc collect --policy
seeking --model CKPT`.

Random actions rarely move anything but the robot (Gymnasium's Pusher: no object moved in 50 random
episodes), and a model trained on such data has not seen what a push does. The seeking policy is
MPC over a video model trained on the env's random data, with a cost (`vismpc.costs.interaction_cost`)
that prefers action sequences predicted to

- change pixels that are not the robot's, now or at that predicted step (what the plan moves other
  than the robot: the term that pays once the model has seen pushes), and
- bring the predicted robot onto the objects of the image now, blurred so that approaching them
  counts (contact comes before every push, and the robot's own motion is what a model trained on
  random data predicts best, so this term works from the first round).

Where the robot is comes from the data, not from an env-specific script: `vismpc.data.robot_region`
learns masks of the robot from its robot vector (proprio) on the model's dataset (each episode's
median image is the scene without the robot) and the scene's background; the objects now are the
pixels that differ from the background and are not the robot's. The planner (CEM by default, any
registered one) sees only this cost; each plan's first action is held `repeat` steps, as in the
closed loop of `vismpc.mpc`.

Why not goal-reaching rounds (plan toward random designated-pixel goals on objects): their cost is
flat until the model predicts object motion, which a model trained on random data barely does (the
Pusher planner rows of `results/byo_env.json` all ended where they started); the contact term here
needs only the robot's predicted motion. Rounds still help: train the next model on the seeking data
and collect with it.

`object_motion` and `compare_collection` measure what it buys: the fraction of collected steps that
move an object (ground truth), random vs seeking data of the same size and seeds.
"""

from __future__ import annotations

import math
import warnings
import weakref
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from vismpc.costs import InteractionCost, InteractionGoal
from vismpc.data.robot_region import LEVEL, RobotRegion, differs, dilate
from vismpc.data.windows import resize_images
from vismpc.errors import ConfigError, DatasetError, VismpcWarning
from vismpc.ops import to_float_images

POOR_REGION_IOU = 0.3  # below this held-out IoU the robot vector does not say where the robot is: a warning


@dataclass(frozen=True)
class SeekingConfig:
    """The seeking policy's settings (`--set policy.FIELD=VALUE`); a policy factory `(env, rng) ->
    (obs, info) -> action` for `vismpc.data.collect.collect`. model: a video (dna/sna) checkpoint of
    this env; data: the dataset the robot region is learned from (None: the model's); change,
    contact, tol: `interaction_cost`'s weights and blur tolerance; novelty: `InteractionCost`'s weight
    of predicted robot states unlike the data's (0: off); reach: the attraction map's blur,
    a fraction of the image's shorter side; k: the robot region's neighbours; the planner and its
    budget as `vismpc.mpc.PlanSettings` (horizon `blocks` actions, each held `repeat` steps)."""

    model: str
    data: str | None = None
    change: float = 1.0
    contact: float = 1.0
    tol: float = 0.05
    novelty: float = 0.0
    reach: float = 0.25
    k: int = 8
    planner: str = "cem"
    population: int = 32
    elites: int = 4
    iterations: int = 2
    blocks: int = 3
    repeat: int = 2
    device: str = "auto"
    precision: str = "auto"

    def __post_init__(self) -> None:
        bad = [f"{n} {getattr(self, n)}" for n in ("change", "contact", "tol", "novelty", "reach")
               if not (isinstance(getattr(self, n), (int, float)) and math.isfinite(getattr(self, n))
                       and getattr(self, n) >= 0)]
        bad += [f"{n} {getattr(self, n)}" for n in ("k", "population", "elites", "iterations", "blocks", "repeat")
                if not isinstance(getattr(self, n), int) or getattr(self, n) < 1]
        if bad:
            raise ConfigError(f"seeking policy: {', '.join(bad)}: weights, tol and reach must be numbers >= 0; k, "
                              f"population, elites, iterations, blocks and repeat integers >= 1")

    def plan_settings(self, seed: int = 0):
        """The `PlanSettings` of the planner part, seeded `seed`."""
        from vismpc.mpc import QUICK

        settings = replace(QUICK, population=self.population, elites=self.elites, iterations=self.iterations,
                           blocks=self.blocks, repeat=self.repeat, precision=self.precision, seed=seed)
        return settings.with_planner(self.planner)

    def __call__(self, env, rng: np.random.Generator) -> SeekingPolicy:
        """A seeking policy for one episode in `env` (the model and robot region loaded once per env)."""
        world, region, spec = _loaded(self, env)
        return SeekingPolicy(world, region, world.config.camera, spec, self.plan_settings(int(rng.integers(2**31))),
                             InteractionCost(region, self.change, self.contact, self.tol, self.novelty),
                             self.reach, world.device)


def seeking_config(model: str | Path, options: Mapping | None = None, device: str = "auto") -> SeekingConfig:
    """A `SeekingConfig` for the video checkpoint `model` with `options` (its fields; values as
    `--set` reads them) on `device`, paths made absolute and the dataset found (the model's unless
    `data` is given); one line on an unknown field, a model that is not a video model or a missing
    dataset."""
    from vismpc.checkpoint import checkpoint_dataset
    from vismpc.registry import method_of

    options = dict(options or {})
    names = {f.name for f in fields(SeekingConfig)} - {"model", "device"}
    unknown = sorted(set(options) - names)
    if unknown:
        raise ConfigError(f"unknown seeking policy option(s) {', '.join(unknown)}: choose from "
                          f"{', '.join(sorted(names))}")
    method = method_of(model)
    if method.family != "video":
        raise ConfigError(f"{model}: the seeking policy plans with a video model (dna/sna), not a {method.name} model")
    data = options.pop("data", None)
    data = Path(data) if data else checkpoint_dataset(model)
    if data is None:
        raise ConfigError(f"{model} records no dataset: give the dataset to learn the robot's region from, "
                          f"--set policy.data=PATH")
    if not Path(data).is_dir():
        raise DatasetError(f"{data}: no such dataset (the seeking policy learns the robot's region from it)")
    config = SeekingConfig(str(Path(model).resolve()), str(Path(data).resolve()), device=device, **options)
    config.plan_settings()  # an unknown planner: one line now
    return config


class SeekingPolicy:
    """`policy(obs, info) -> action [A]`: every `settings.repeat` steps, plans with `cost` (an
    `InteractionCost`) from the observations so far through `world` (a video world model, or any
    model whose predictions have `images [B,H,3,h,w]` and `robot [B,H,R]`, with `size` (h, w) and
    `context`) and holds the plan's first action. camera: the image the model sees; region: the
    robot region at the model's image size; reach: the attraction blur, a fraction of the shorter side."""

    def __init__(self, world, region: RobotRegion, camera: str, spec, settings, cost: InteractionCost,
                 reach: float = 0.25, device="cpu"):
        from vismpc.mpc import make_controller

        if tuple(region.size) != tuple(world.size):
            raise ConfigError(f"the robot region is {region.size[0]}x{region.size[1]}, the model predicts "
                              f"{world.size[0]}x{world.size[1]} images: fit the region at the model's size")
        if hasattr(world, "set_designated"):
            world.set_designated(np.zeros((0, 2)))  # no designated pixels: the cost reads images and robot states
        self.world, self.region, self.camera, self.repeat = world, region, camera, settings.repeat
        self.sigma = reach * min(region.size)
        self.controller = make_controller(world, settings, spec, cost, device)
        self.actions: list[np.ndarray] = []
        self.plans = 0

    def goal(self, obs: dict) -> InteractionGoal:
        """The image now at the model's size, the robot's mask now and the attraction map."""
        frame = torch.from_numpy(np.ascontiguousarray(obs["rgb"][self.camera]))[None]
        image = to_float_images(resize_images(frame, *self.region.size), channels_last=False)[0]
        mask = self.region(torch.as_tensor(np.asarray(obs["robot"], np.float32)))
        return InteractionGoal(image, mask, attraction_map(image, self.region.background, mask, self.sigma))

    def __call__(self, obs: dict, info: dict) -> np.ndarray:
        from vismpc.control import first_action

        self.controller.observe(obs)
        if not self.actions:
            record, _ = self.controller.plan(self.goal(obs), step=self.plans)
            self.actions, self.plans = [first_action(record)] * self.repeat, self.plans + 1
        return self.actions.pop()


def attraction_map(image: Tensor, background: Tensor, robot_mask: Tensor, sigma: float, level: float = LEVEL,
                   robot_radius: int = 2) -> Tensor:
    """Objects now `[h,w]` in [0,1]: the pixels of `image [3,h,w]` that differ from `background`
    (`vismpc.data.robot_region.differs`) and are not the robot's (`robot_mask` above 0.25, grown by
    `robot_radius` px), max'ed with their Gaussian blur of `sigma` px scaled to a peak of 1 (so
    that approaching an object counts)."""
    objects = differs(image, background, level) * (1 - dilate((robot_mask > 0.25).float(), robot_radius))
    if sigma <= 0 or not objects.any():
        return objects
    radius = int(math.ceil(3 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=objects.dtype)
    kernel = torch.exp(-0.5 * (x / sigma) ** 2)
    blurred = F.conv2d(objects[None, None], kernel.view(1, 1, 1, -1), padding=(0, radius))
    blurred = F.conv2d(blurred, kernel.view(1, 1, -1, 1), padding=(radius, 0))[0, 0]
    return torch.maximum(objects, blurred / blurred.max())


_LOADED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # env -> {config: (world, region, spec)}


def _loaded(config: SeekingConfig, env):
    """The world model (for `env`'s images), the robot region (at the model's size, from
    `config.data`) and the env's action spec, loaded once per env; one line on a mismatch."""
    loaded = _LOADED.setdefault(env, {})
    if config in loaded:
        return loaded[config]
    from vismpc.data.store import EpisodeStore
    from vismpc.envs.adapters import env_action_spec, find_pixel_env
    from vismpc.mpc import env_world, load_world

    settings = config.plan_settings()
    if find_pixel_env(env) is not None:
        world = env_world(config.model, settings, env, config.device)
    else:
        world = load_world(config.model, settings, config.device, env)
    spec = env_action_spec(env)
    if world.config.action_dim != spec.size:
        raise ConfigError(f"{config.model} acts with {world.config.action_dim} action values, the env takes "
                          f"{spec.size}: give a model trained on this env's data")
    store = EpisodeStore.open(config.data)
    region = RobotRegion.fit(store, world.size, world.config.camera, k=config.k)
    if region.quality < POOR_REGION_IOU:
        warnings.warn(VismpcWarning(
            f"the robot region learned from {store.path.name} locates the robot poorly (held-out IoU "
            f"{region.quality:.2f}), so the seeking policy may take the robot for an object: its robot vector must "
            f"say where the robot is (an external env: give --proprio the robot's position or joint angles) and "
            f"its episodes must move the robot"), stacklevel=2)
    loaded.clear()  # one policy per env at a time: drop another's model
    loaded[config] = (world, region, spec)
    return loaded[config]


# ---- what it buys ---------------------------------------------------------------------------------
def object_motion(datasets: Mapping[str, str | Path]) -> dict[str, float]:
    """The fraction of collected steps that move an object in each dataset, from ground truth
    (`EpisodeStore.object_motion_fraction`: object poses, or the pixels of a `--ground-truth` hook),
    e.g. `{"random": 0.04, "seeking": 0.3}` (`results/byo_env.json`'s `object_motion`)."""
    from vismpc.data.store import EpisodeStore

    return {name: round(EpisodeStore.open(path).object_motion_fraction(), 4) for name, path in datasets.items()}


def compare_collection(env, model: str | Path, out: str | Path, episodes: int, length: int = 30, seed: int = 0,
                       workers: int = 1, options: Mapping | None = None, device: str = "auto",
                       progress: bool = True) -> dict:
    """Collects `episodes` of `length` frames with the env's random policy (`out/random.zarr`) and with
    the seeking policy of `model` (`out/seeking.zarr`, `options` as `seeking_config`'s), the same
    seeds, resumably, and returns `{"random": f, "seeking": f, "steps": N, "seeking_policy": {...}}`
    (`object_motion`). env: as `collect` takes it, with ground truth (a vismpc scene, or a
    `GymEnvSpec` with a ground-truth hook)."""
    from vismpc.data.collect import collect

    out = Path(out)
    policy = seeking_config(model, options, device)
    stores = {"random": collect(env, out / "random.zarr", episodes, length, workers, seed, progress=progress),
              "seeking": collect(env, out / "seeking.zarr", episodes, length, workers, seed, progress=progress,
                                 policy=policy)}
    if stores["random"].object_motion_source is None:
        raise DatasetError(f"{env if isinstance(env, str) else getattr(env, 'name', env)}: no ground truth of the "
                           f"objects to count their motion: give the env a ground-truth hook (--ground-truth)")
    return {**object_motion({k: s.path for k, s in stores.items()}), "steps": stores["random"].n_steps,
            "seeking_policy": asdict(policy)}
