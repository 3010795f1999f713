"""Any Gymnasium env with image observations, in vismpc's observation schema.

`PixelEnv` wraps an env so that every observation is what vismpc's own scenes return:

    {"rgb": {camera: [h,w,3] uint8}, "robot": [R] float32, "last_action": [A] float32}
    (+ "depth": {camera: [h,w] float32} where the env has depth)

- images come from `env.render()` in `rgb_array` mode (camera "render"), from the observation itself
  when it is an image (camera "observation", e.g. Gymnasium's `AddRenderObservation(env,
  render_only=True)`), or from image entries of a Dict observation (each key a camera); names and
  sizes are read from the first observation and must not change (a different size later is an
  error, never a resize);
- "robot" is the proprioceptive vector (`proprio`: a slice of a Box observation such as "0:14", a
  Dict key, or "key[0:7]"); without one it is the last action, so the video model still sees its
  own command;
- "last_action" is the flat action that led to this observation (zeros after reset): video models
  read the actions between their context frames from it;
- `info["success"]` is mapped from the env's own key (`success_key`), `info["distance"]` from an
  info entry holding a distance or a negated one (`distance_key`, "-reward_dist" for Pusher);
- `info["ground_truth"]` holds what `ground_truth(env)` returns (for evaluation only, in the units
  of `ground_truth_units`); models never see it.

`GymEnvSpec` names how to build and wrap an env by its Gymnasium id, picklable for Ray workers and
JSON-able for a dataset's attributes: `vismpc collect --env gym:Pusher-v5` builds one. MuJoCo envs
(Gymnasium's `MujocoEnv`) rendered from their free camera also get camera parameters (K and
world_from_camera, the convention of `vismpc.envs.cameras`), so simulator points can be projected
to pixels for scoring.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import gymnasium as gym
import numpy as np

from vismpc.actions import ActionSpec
from vismpc.errors import ConfigError

GYM_PREFIX = "gym:"
RENDER = "render"  # the camera name of images from env.render()
OBSERVATION = "observation"  # the camera name of an observation that is itself the image (a Box [h,w,3])


def parse_proprio(text: str | None) -> tuple[str | None, slice | None]:
    """`"0:14"` -> (None, slice(0, 14)); `"qpos"` -> ("qpos", None); `"obs[0:7]"` -> ("obs", slice(0, 7))."""
    if not text:
        return None, None
    m = re.fullmatch(r"(?:([A-Za-z_][\w.]*))?(?:\[?(-?\d*):(-?\d*)\]?)?", text.strip())
    if m is None or (m.group(1) is None and m.group(2) is None):
        raise ConfigError(f"proprio {text!r}: give a slice of a Box observation (e.g. 0:14), a Dict key (e.g. "
                          f"qpos) or a key with a slice (e.g. state[0:7])")
    key, lo, hi = m.group(1), m.group(2), m.group(3)
    sl = None if lo is None else slice(int(lo) if lo else None, int(hi) if hi else None)
    return key, sl


def flat_action_space(spec: ActionSpec) -> gym.spaces.Box:
    """The flat Box vismpc plans in for an action spec (`ActionSpec.from_space` of the env's space)."""
    return gym.spaces.Box(spec.low().numpy(), spec.high().numpy(), dtype=np.float32)


def part_sizes(space: gym.Space) -> tuple[int, ...]:
    """Flat sizes of a Tuple space's parts (a Box or Discrete space: its own size), for `unflatten_action`."""
    parts = space.spaces if isinstance(space, gym.spaces.Tuple) else (space,)
    return tuple(ActionSpec.from_space(p).size for p in parts)


def unflatten_action(space: gym.Space, flat: np.ndarray, sizes: tuple[int, ...] | None = None):
    """A flat action `[A]` in the structure `space.step` takes (Discrete: an int; Tuple: a tuple);
    `sizes`: `part_sizes(space)`, computed once by a caller that steps often."""
    flat = np.asarray(flat, dtype=np.float64).reshape(-1)
    if isinstance(space, gym.spaces.Box):
        return flat.reshape(space.shape).astype(space.dtype)
    if isinstance(space, gym.spaces.Discrete):
        return int(np.clip(np.rint(flat[0]), space.start, space.start + space.n - 1))
    if isinstance(space, gym.spaces.Tuple):
        bounds = np.cumsum((0, *(sizes or part_sizes(space))))
        return tuple(unflatten_action(part, flat[a:b]) for part, a, b in zip(space.spaces, bounds[:-1], bounds[1:],
                                                                              strict=True))
    raise ConfigError(f"cannot act in a {type(space).__name__} action space; use Box, Discrete or a Tuple of them")


def _image(x, where: str) -> np.ndarray:
    """An RGB image `[h,w,3]` uint8 from an env's image (uint8, or float in [0,1]); one line if not one."""
    img = np.asarray(x) if x is not None else None
    if img is None or img.ndim != 3 or img.shape[-1] not in (3, 4):
        shape = None if img is None else list(img.shape)
        raise ConfigError(f"{where} is not an RGB image [h,w,3] (got {shape}); vismpc needs image observations: make "
                          f"the env with render_mode='rgb_array' or name a Dict image key with --image")
    img = img[..., :3]
    if img.dtype != np.uint8:
        if not np.issubdtype(img.dtype, np.floating) or not np.isfinite(img).all():
            raise ConfigError(f"{where}: images must be uint8 or float in [0,1], got {img.dtype}")
        img = (np.clip(img, 0, 1) * 255).round().astype(np.uint8)
    return np.ascontiguousarray(img)


class PixelEnv(gym.Wrapper):
    """An env with image observations in vismpc's schema (see the module docstring).

    images: "render", "observation" (the observation is the image) or the Dict observation keys
    holding images (each a camera); proprio: see
    `parse_proprio` (None: the last action); depth: Dict keys of depth images, one per image key
    (optional); success_key / distance_key: info entries (a leading "-" negates); ground_truth:
    `env -> {name: array}` for evaluation, units in ground_truth_units; camera_params: `env ->
    [camera records]` (name, height, width and optionally K, world_from_camera), default for MuJoCo
    envs rendered from their free camera; absolute_actions: actions are position targets (the
    planners' warm start then holds the last target instead of padding with the centre).
    """

    def __init__(self, env: gym.Env, images: tuple[str, ...] = (RENDER,), proprio: str | None = None,
                 depth: tuple[str, ...] = (), success_key: str | None = "success", distance_key: str | None = None,
                 ground_truth: Callable[[gym.Env], dict] | None = None, ground_truth_units: dict | None = None,
                 camera_params: Callable[[gym.Env], list[dict]] | None = None, absolute_actions: bool = False):
        super().__init__(env)
        self.images, self.depth_keys = tuple(images), tuple(depth)
        if not self.images:
            raise ConfigError("PixelEnv needs at least one image source: 'render' or Dict observation keys")
        if self.depth_keys and len(self.depth_keys) != len(self.images):
            raise ConfigError(f"give one depth key per image key, got {self.depth_keys} for {self.images}")
        if RENDER in self.images and getattr(env, "render_mode", None) != "rgb_array":
            raise ConfigError(f"{env.spec.id if env.spec else type(env.unwrapped).__name__}: images from render() "
                              f"need render_mode='rgb_array' (got {getattr(env, 'render_mode', None)!r})")
        self.proprio = parse_proprio(proprio)
        self.success_key, self.distance_key = success_key, distance_key
        self._ground_truth, self.ground_truth_units = ground_truth, dict(ground_truth_units or {})
        self._camera_params = camera_params
        self.inner_action_space = env.action_space
        self.spec_actions = ActionSpec.from_space(env.action_space, absolute=absolute_actions)
        self.absolute_actions = absolute_actions
        self.action_space = flat_action_space(self.spec_actions)
        self._part_sizes = part_sizes(env.action_space)
        self._last_action = np.zeros(self.spec_actions.size, np.float32)
        self.sizes: dict[str, tuple[int, int]] | None = None
        self.observation_space = None  # known after the first reset (sizes come from the first observation)

    # ---- schema --------------------------------------------------------------------------------
    @property
    def camera_names(self) -> list[str]:
        return list(self.images)

    def _convert(self, obs) -> dict:
        rgb = {}
        for key in self.images:
            if key == RENDER:
                try:
                    frame = self.env.render()
                except gym.error.Error as exc:  # e.g. a renderer's missing dependency
                    raise ConfigError(f"env.render() failed: {exc}") from exc
                rgb[key] = _image(frame, "env.render()")
            elif key == OBSERVATION and not isinstance(obs, dict):
                rgb[key] = _image(obs, "the observation")
            else:
                if not isinstance(obs, dict) or key not in obs:
                    have = list(obs) if isinstance(obs, dict) else type(obs).__name__
                    raise ConfigError(f"the observation has no image key {key!r} (it has {have})")
                rgb[key] = _image(obs[key], f"observation[{key!r}]")
        self._check_sizes(rgb)
        out = {"rgb": rgb, "robot": self._robot(obs), "last_action": self._last_action.copy()}
        if self.depth_keys:
            out["depth"] = {cam: np.asarray(obs[k], np.float32).reshape(rgb[cam].shape[:2])
                            for cam, k in zip(self.images, self.depth_keys, strict=True)}
        return out

    def _check_sizes(self, rgb: dict[str, np.ndarray]) -> None:
        sizes = {k: v.shape[:2] for k, v in rgb.items()}
        if self.sizes is None:
            self.sizes = sizes
            return
        for k, s in sizes.items():
            if s != self.sizes[k]:
                raise ConfigError(f"camera {k!r} changed size from {self.sizes[k]} to {s} within a run")

    def _robot(self, obs) -> np.ndarray:
        key, sl = self.proprio
        if key is None and sl is None:
            return self._last_action.copy()
        x = obs
        if key is not None:
            if not isinstance(obs, dict) or key not in obs:
                raise ConfigError(f"proprio key {key!r} is not in the observation")
            x = obs[key]
        x = np.asarray(x, np.float32).reshape(-1)
        x = x if sl is None else x[sl]
        if x.size == 0:
            raise ConfigError(f"proprio {self.proprio} selects nothing from an observation of {np.size(obs)} values")
        return x

    def _info(self, info: dict, after_reset: bool = False) -> dict:
        """The env's info plus success, distance (absent after a reset whose info lacks it: many envs
        report it from the first step on) and ground truth."""
        info = dict(info)
        if self.success_key and self.success_key in info:
            info["success"] = bool(info[self.success_key])
        if self.distance_key:
            key = self.distance_key.lstrip("-")
            if key in info:
                info["distance"] = (-1.0 if self.distance_key.startswith("-") else 1.0) * float(info[key])
            elif not after_reset:
                raise ConfigError(f"distance key {key!r} is not in the env's info (it has {sorted(info)})")
        if self._ground_truth is not None:
            info["ground_truth"] = {k: np.asarray(v) for k, v in self._ground_truth(self.env).items()}
        return info

    def _space(self, obs: dict) -> gym.spaces.Dict:
        rgb = gym.spaces.Dict({k: gym.spaces.Box(0, 255, v.shape, np.uint8) for k, v in obs["rgb"].items()})
        parts = {"rgb": rgb, "robot": gym.spaces.Box(-np.inf, np.inf, obs["robot"].shape, np.float32),
                 "last_action": self.action_space}
        if "depth" in obs:
            parts["depth"] = gym.spaces.Dict({k: gym.spaces.Box(0, np.inf, v.shape, np.float32)
                                              for k, v in obs["depth"].items()})
        return gym.spaces.Dict(parts)

    # ---- Gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_action = np.zeros(self.spec_actions.size, np.float32)
        out = self._convert(obs)
        if self.observation_space is None:
            self.observation_space = self._space(out)
        return out, self._info(info, after_reset=True)

    def step(self, action):
        flat = np.asarray(action, np.float32).reshape(-1)
        if flat.shape != (self.spec_actions.size,) or not np.isfinite(flat).all():
            raise ConfigError(f"action must be {self.spec_actions.size} finite numbers, got {flat.tolist()}")
        inner = unflatten_action(self.inner_action_space, flat, self._part_sizes)
        obs, reward, terminated, truncated, info = self.env.step(inner)
        self._last_action = flat
        return self._convert(obs), reward, terminated, truncated, self._info(info)

    def observation(self, raw) -> dict:
        """The schema observation of the env's raw observation `raw` as things stand now (images
        rendered now, the last action kept): e.g. of a goal scene set up through the simulator."""
        return self._convert(raw)

    def camera_params(self) -> list[dict]:
        """Per camera: name, height, width (and K, world_from_camera where known). Needs a reset first."""
        if self.sizes is None:
            raise ConfigError("reset the env before asking for its camera parameters")
        if self._camera_params is not None:
            return self._camera_params(self)
        if self.images == (RENDER,):
            params = mujoco_render_camera(self.env, *self.sizes[RENDER])
            if params is not None:
                return [params]
        return [{"name": k, "height": int(s[0]), "width": int(s[1])} for k, s in self.sizes.items()]

    def ground_truth(self) -> dict:
        """The ground-truth hook's values now ({} without one): evaluation only."""
        return {} if self._ground_truth is None else self._ground_truth(self.env)


def env_action_spec(env: gym.Env) -> ActionSpec:
    """The action spec planners use for `env`: a `PixelEnv`'s (discrete dimensions and position
    targets kept, though it steps flat actions), else `ActionSpec.from_space(env.action_space)`."""
    pixel = find_pixel_env(env)
    return pixel.spec_actions if pixel is not None else ActionSpec.from_space(env.action_space)


def find_pixel_env(env: gym.Env) -> PixelEnv | None:
    """The `PixelEnv` in a wrapper stack, or None."""
    e = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, PixelEnv):
            return e
        e = e.env
    return None


def mujoco_render_camera(env: gym.Env, height: int, width: int) -> dict | None:
    """Camera record of a Gymnasium `MujocoEnv` rendered from its free (default) camera: K and
    world_from_camera from MuJoCo's free-camera geometry (lookat, distance, azimuth, elevation and
    the model's fovy); None for other envs or fixed cameras. Needs one render first."""
    base = env.unwrapped
    renderer = getattr(base, "mujoco_renderer", None)
    viewer = getattr(renderer, "viewer", None)
    if viewer is None or getattr(renderer, "camera_id", -1) not in (-1, None):
        return None
    import mujoco

    from vismpc.envs.cameras import CameraSpec, camera_params

    cam = viewer.cam
    if cam.type != mujoco.mjtCamera.mjCAMERA_FREE:
        return None
    az, el = np.deg2rad(cam.azimuth), np.deg2rad(cam.elevation)
    forward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    up = np.array([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)])
    lookat = np.array(cam.lookat, dtype=np.float64)
    spec = CameraSpec(RENDER, tuple(lookat - cam.distance * forward), tuple(lookat), tuple(up),
                      float(base.model.vis.global_.fovy))
    return camera_params(spec, height, width)


def mujoco_body_positions(*bodies: str) -> Callable[[gym.Env], dict]:
    """A ground-truth hook for MuJoCo envs: the world positions `[3]` (metres) of the named bodies."""
    def positions(env: gym.Env) -> dict:
        data = env.unwrapped.data
        return {b: np.array(data.body(b).xpos, dtype=np.float64) for b in bodies}
    return positions


@dataclass(frozen=True)
class GymEnvSpec:
    """How to make and wrap an external env: the Gymnasium id, `gym.make` keyword arguments (JSON
    values) and the `PixelEnv` options. Picklable and JSON-able (a dataset records it)."""

    id: str
    kwargs: dict = field(default_factory=dict)
    images: tuple[str, ...] = (RENDER,)
    proprio: str | None = None
    depth: tuple[str, ...] = ()
    success_key: str | None = "success"
    distance_key: str | None = None
    ground_truth_bodies: tuple[str, ...] = ()  # MuJoCo bodies whose positions are ground truth (metres)
    absolute_actions: bool = False

    def __post_init__(self) -> None:
        try:
            json.dumps(self.kwargs)
        except TypeError as exc:
            raise ConfigError(f"env kwargs must be JSON values, got {self.kwargs!r}") from exc

    @classmethod
    def parse(cls, name: str, **options) -> GymEnvSpec:
        """`"gym:Pusher-v5"` (or a bare registered id) with PixelEnv options."""
        return cls(id=name.removeprefix(GYM_PREFIX), **options)

    @property
    def name(self) -> str:
        return GYM_PREFIX + self.id

    def make(self) -> PixelEnv:
        """The wrapped env (images by render() get render_mode='rgb_array')."""
        import vismpc.envs  # noqa: F401  (registers vismpc's own ids too)

        kwargs = dict(self.kwargs)
        if RENDER in self.images:
            kwargs.setdefault("render_mode", "rgb_array")
        try:
            env = gym.make(self.id, **kwargs)
        except gym.error.Error as exc:
            raise ConfigError(f"cannot make Gymnasium env {self.id!r}: {exc}") from exc
        except TypeError as exc:
            raise ConfigError(f"Gymnasium env {self.id!r} rejected its kwargs {kwargs}: {exc}") from exc
        gt = mujoco_body_positions(*self.ground_truth_bodies) if self.ground_truth_bodies else None
        wrapped = PixelEnv(env, self.images, self.proprio, self.depth, self.success_key, self.distance_key, gt,
                           {b: "m" for b in self.ground_truth_bodies}, absolute_actions=self.absolute_actions)
        if RENDER in self.images:
            # Gymnasium's MuJoCo renderer aims its free camera (where default_camera_config leaves it open)
            # at the scene of the first render: render a fixed scene first, so that every process (1 or
            # N collection workers, a later `plan`) sees through the same camera
            wrapped.reset(seed=0)
        return wrapped

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> GymEnvSpec:
        tuples = ("images", "depth", "ground_truth_bodies")
        return cls(**{k: tuple(v) if k in tuples else v for k, v in d.items()})


def is_gym_name(name: str) -> bool:
    """Whether an --env value names an external Gymnasium env (`gym:<id>`)."""
    return isinstance(name, str) and name.startswith(GYM_PREFIX)


@dataclass(frozen=True)
class CorrelatedNoiseConfig:
    """The default random policy for any env: filtered Gaussian noise in each continuous dimension,
    n_t = beta * u_t + (1 - beta) * n_{t-1} with u_t ~ N(0, scale * half-range) around the centre of
    the range (both papers' collectors use temporally correlated noise), clipped to the bounds;
    discrete dimensions keep their value with probability p_hold, else draw a new one."""

    beta: float = 0.3
    scale: float = 1.0
    p_hold: float = 0.9


class CorrelatedNoisePolicy:
    """`policy(obs, info) -> action [A]` float32 for an `ActionSpec` (see `CorrelatedNoiseConfig`)."""

    def __init__(self, spec: ActionSpec, config: CorrelatedNoiseConfig, rng: np.random.Generator):
        self.spec, self.config, self.rng = spec, config, rng
        self.low, self.high = spec.low().numpy().astype(np.float64), spec.high().numpy().astype(np.float64)
        self.centre, self.half = (self.low + self.high) / 2, (self.high - self.low) / 2
        self.noise = np.zeros(spec.size)
        self.discrete = {i: self.rng.choice(spec.dims[i].values) for i in spec.discrete_index}

    def __call__(self, obs, info) -> np.ndarray:
        c = self.config
        u = self.rng.normal(0.0, c.scale, self.spec.size) * self.half
        self.noise = c.beta * u + (1 - c.beta) * self.noise
        action = np.clip(self.centre + self.noise, self.low, self.high)
        for i in self.spec.discrete_index:
            if self.rng.uniform() >= c.p_hold:
                self.discrete[i] = self.rng.choice(self.spec.dims[i].values)
            action[i] = self.discrete[i]
        return action.astype(np.float32)
