"""Any Gymnasium env with image observations, in vismpc's observation schema.

`PixelEnv` wraps an env so that every observation is what vismpc's own scenes return:

    {"rgb": {camera: [h,w,3] uint8}, "robot": [R] float32, "last_action": [A] float32}
    (+ "depth": {camera: [h,w] float32} where the env has depth)

- images come from `env.render()` in `rgb_array` mode (camera "render"), from the observation itself
  when it is an image (camera "observation", e.g. Gymnasium's `AddRenderObservation(env,
  render_only=True)`), or from image entries of a Dict observation (each key a camera); "auto" (a
  `GymEnvSpec`'s default) takes the env's image observations where its observation space has them
  (what the env means an agent to see) and `render()` only otherwise (a human's view, often large
  and with overlays; `image_sources`); names and sizes are read from the first observation and must
  not change (a different size later is an error, never a resize);
- "robot" is the proprioceptive vector (`proprio`: a slice of a Box observation such as "0:14", a
  Dict key, or "key[0:7]"); without one it is the last action, so the video model still sees its
  own command;
- "last_action" is the flat action that led to this observation (zeros after reset): video models
  read the actions between their context frames from it;
- `info["success"]` is mapped from the env's own key (`success_key`), `info["distance"]` from an
  info entry holding a distance or a negated one (`distance_key`, "-reward_dist" for Pusher);
- `info["ground_truth"]` holds what the ground-truth hook `ground_truth(env)` returns (in the units
  of `ground_truth_units`) and `info["object_pixels"]` the objects' `[O,2]` (row, col) in the first
  camera's image, whatever form the hook gives (`vismpc.envs.ground_truth`): for evaluation only,
  models never see them.

`GymEnvSpec` names how to build and wrap an env by its Gymnasium id, picklable for Ray workers and
JSON-able for a dataset's attributes: `vismpc collect --env gym:Pusher-v5` builds one. A namespaced
id (`namespace/Env-v0`) whose namespace nothing has registered yet imports the module of that name
first (`import_namespace`), as `module:namespace/Env-v0` would. MuJoCo envs
(Gymnasium's `MujocoEnv`) rendered from their free camera also get camera parameters (K and
world_from_camera, the convention of `vismpc.envs.cameras`), so simulator points can be projected
to pixels for scoring.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import json
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import gymnasium as gym
import numpy as np
import torch

from vismpc.actions import ActionSpec
from vismpc.envs.ground_truth import as_arrays, hook_name, make_hook, object_pixels
from vismpc.errors import ConfigError

GYM_PREFIX = "gym:"
RENDER = "render"  # the camera name of images from env.render()
OBSERVATION = "observation"  # the camera name of an observation that is itself the image (a Box [h,w,3])
AUTO = "auto"  # image observations where the env has them, else render() (`image_sources`)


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
    `env -> object positions` for evaluation (the forms of `vismpc.envs.ground_truth`), units in
    ground_truth_units; camera_params: `env ->
    [camera records]` (name, height, width and optionally K, world_from_camera), default for MuJoCo
    envs rendered from their free camera; absolute_actions: actions are position targets (the
    planners' warm start then holds the last target instead of padding with the centre).
    """

    def __init__(self, env: gym.Env, images: tuple[str, ...] = (RENDER,), proprio: str | None = None,
                 depth: tuple[str, ...] = (), success_key: str | None = "success", distance_key: str | None = None,
                 ground_truth: Callable[[gym.Env], object] | None = None, ground_truth_units: dict | None = None,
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
        self._n_objects: int | None = None  # how many objects the ground truth gives (fixed by its first call)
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
        report it from the first step on) and ground truth (its hook's value and the object pixels)."""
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
            value = self._ground_truth(self.env)
            info["ground_truth"], info["object_pixels"] = as_arrays(value), self._object_pixels(value)
        return info

    def _object_pixels(self, value) -> np.ndarray:
        """`[O,2]` pixels of a ground-truth value (`vismpc.envs.ground_truth.object_pixels`), the same
        number of objects at every call."""
        name = hook_name(self._ground_truth)
        pixels = object_pixels(value, lambda: self.camera_params()[0], name)
        if self._n_objects is None:
            self._n_objects = len(pixels)
        elif len(pixels) != self._n_objects:
            raise ConfigError(f"ground truth {name} returned {len(pixels)} objects after {self._n_objects}: give "
                              f"the same objects at every step")
        return pixels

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
        position = self._position(self._robot(obs)) if self.absolute_actions else None
        if position is not None:  # "no command yet" is the target it stands at, not a target of 0
            self._last_action = position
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

    def _position(self, robot: np.ndarray) -> np.ndarray | None:
        """The current position in action coordinates: the robot vector where a proprio gives as many
        values as the action (clipped into the bounds), else None."""
        robot = np.asarray(robot, np.float32).reshape(-1)
        return self._clip(robot) if self.proprio != (None, None) and robot.size == self.spec_actions.size else None

    def hold(self, obs: dict) -> np.ndarray:
        """The action `[A]` that changes nothing, for a schema observation `obs`: with position targets
        (`absolute_actions`) the current position (the robot vector: give a proprio of as many values
        as the action); else 0 in continuous dimensions (clipped into the bounds) and the last
        action's value in discrete ones."""
        if self.absolute_actions:
            position = self._position(obs["robot"])
            if position is None:
                given = ("no --proprio is given" if self.proprio == (None, None)
                         else f"the robot vector has {np.size(obs['robot'])} values")
                raise ConfigError(f"holding position-target actions needs the current position: give --proprio the "
                                  f"observation entry holding it, {self.spec_actions.size} values in action "
                                  f"coordinates ({given})")
            return position
        action = np.zeros(self.spec_actions.size, np.float32)
        idx = self.spec_actions.discrete_index
        action[idx] = np.asarray(obs["last_action"], np.float32)[idx]
        return self._clip(action)

    def _clip(self, action) -> np.ndarray:
        return self.spec_actions.clip(torch.as_tensor(np.asarray(action, np.float32))).numpy()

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

    def object_pixels(self) -> np.ndarray | None:
        """`[O,2]` (row, col) of the ground-truth objects in the first camera's image now (None
        without a hook; needs a reset first): evaluation only."""
        return None if self._ground_truth is None else self._object_pixels(self._ground_truth(self.env))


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


def _is_image_space(space: gym.Space) -> bool:
    """A Box of RGB(A) images `[h,w,3|4]`: uint8, or float within [0,1]."""
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 3 or space.shape[-1] not in (3, 4):
        return False
    return space.dtype == np.uint8 or (np.issubdtype(space.dtype, np.floating) and space.low.min() >= 0
                                       and space.high.max() <= 1)


def image_sources(space: gym.Space) -> tuple[str, ...]:
    """What `images="auto"` reads from an env with observation space `space`: ("observation",) for
    an image observation, a Dict's image keys (each a camera), else ("render",)."""
    if _is_image_space(space):
        return (OBSERVATION,)
    if isinstance(space, gym.spaces.Dict):
        keys = tuple(k for k, s in space.spaces.items() if _is_image_space(s))
        if keys:
            return keys
    return (RENDER,)


def import_namespace(env_id: str) -> None:
    """Makes a namespaced id (`namespace/Env-v0`) known to Gymnasium: when no env of its namespace is
    registered yet, imports the module of that name (also lower-case, '-' as '_'), as a
    `module:namespace/Env-v0` id would; a one-line error if none is importable or registers it. A
    `module:Env-v0` id's module is imported as a hook's is (a file in the current folder found too)."""
    if ":" in env_id:  # `module:Env-v0`: the module imported here, so that one in the current folder is found
        from vismpc.envs.ground_truth import import_user_module

        module = env_id.split(":")[0]
        try:
            import_user_module(module)
        except ImportError as exc:
            raise ConfigError(f"cannot make Gymnasium env {env_id!r}: cannot import {module!r} ({exc}); install it, "
                              f"put it on PYTHONPATH or run from its folder") from exc
        return
    try:
        namespace = gym.envs.registration.parse_env_id(env_id)[0]
    except gym.error.Error as exc:
        raise ConfigError(f"cannot make Gymnasium env {env_id!r}: {exc}") from exc
    known = lambda: any(s.namespace == namespace for s in gym.registry.values())  # noqa: E731
    if namespace is None or known():
        return
    names = dict.fromkeys((namespace, namespace.replace("-", "_"), namespace.lower().replace("-", "_")))
    modules = [m for m in names if m.isidentifier() and importlib.util.find_spec(m) is not None]
    for module in modules:
        importlib.import_module(module)
        if known():
            return
    found = f"importing {', '.join(modules)} registered no env in it" if modules else \
        f"no module named {namespace!r} is installed"
    raise ConfigError(f"cannot make Gymnasium env {env_id!r}: namespace {namespace!r} is not registered and {found}; "
                      f"install the package that registers it, or name that module: gym:MODULE:{env_id}")


def _size_arguments(env: gym.Env) -> list[str]:
    """The names of the env's constructor arguments (and the kwargs it was made with)."""
    base = env.unwrapped
    creator = getattr(base.spec, "entry_point", None) if base.spec is not None else None
    try:
        if isinstance(creator, str):
            creator = gym.envs.registration.load_env_creator(creator)
        params = inspect.signature(creator or type(base)).parameters.values()
        names = [p.name for p in params if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
    except (TypeError, ValueError, ImportError, AttributeError):
        names = []
    return list(dict.fromkeys(names + list(base.spec.kwargs if base.spec is not None else {})))


def size_kwargs(env: gym.Env, camera: str, height: int, width: int) -> dict | None:
    """`gym.make` keyword arguments that would make `camera`'s images `height`x`width`, read from the
    env's own constructor: a width/height pair (width, height; render_width, render_height; ...) or
    one size argument (render_size, image_size, resolution, ...: an int, or a pair in the order it
    has now); arguments named for the camera's source (render or observation) first. None if it has none."""
    names = _size_arguments(env)
    current = env.unwrapped.spec.kwargs if env.unwrapped.spec is not None else {}
    words = ("render",) if camera == RENDER else ("obs", "observation", "image", "img", "pixel", camera.lower())
    rank = lambda name: (not any(w in name.lower() for w in words), len(name))  # noqa: E731
    pairs = [(n, n.lower().replace("width", "height")) for n in names if "width" in n.lower()]
    pairs = [(w, next(n for n in names if n.lower() == h)) for w, h in pairs if h in map(str.lower, names)]
    if pairs:
        w_name, h_name = min(pairs, key=lambda p: rank(p[0]))
        return {w_name: width, h_name: height}
    singles = [n for n in names if re.search(r"(^|_)(size|resolution|res)$", n.lower())]
    if not singles:
        return None
    name = min(singles, key=rank)
    now, pixel = current.get(name), find_pixel_env(env)
    if isinstance(now, (list, tuple)) and len(now) == 2:
        h, w = pixel.sizes[camera] if pixel is not None and pixel.sizes else (None, None)
        return {name: [width, height] if now[0] != now[1] and list(now) == [w, h] else [height, width]}
    return {name: max(height, width)}


def size_hint(env: PixelEnv, spec: GymEnvSpec | None, camera: str, longest: int = 64) -> str:
    """How to make `camera`'s images small (longest side `longest`): the env's own size arguments
    as a full `--env-kwargs` value (the spec's kwargs kept), or that vismpc finds none."""
    h, w = env.sizes[camera]
    scale = longest / max(h, w)
    found = size_kwargs(env, camera, max(8, round(h * scale)), max(8, round(w * scale)))
    if found is None:
        return ("its constructor takes no width/height or size argument vismpc can find: make it render smaller "
                "(or give image observations: --image KEY)")
    kwargs = {**(spec.kwargs if spec is not None else {}), **found}
    return f"render small with its own arguments, e.g. --env-kwargs '{json.dumps(kwargs)}'"


@dataclass(frozen=True)
class GymEnvSpec:
    """How to make and wrap an external env: the Gymnasium id, `gym.make` keyword arguments (JSON
    values) and the `PixelEnv` options. Picklable and JSON-able (a dataset records it)."""

    id: str
    kwargs: dict = field(default_factory=dict)
    images: tuple[str, ...] = (AUTO,)
    proprio: str | None = None
    depth: tuple[str, ...] = ()
    success_key: str | None = "success"
    distance_key: str | None = None
    ground_truth_bodies: tuple[str, ...] = ()  # MuJoCo bodies whose positions are ground truth (metres)
    absolute_actions: bool = False
    ground_truth: str | None = None  # a ground-truth hook, module:function (`vismpc.envs.ground_truth`)

    def __post_init__(self) -> None:
        if self.ground_truth and self.ground_truth_bodies:
            raise ConfigError("give --ground-truth or --ground-truth-bodies, not both")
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

    def _gym_make(self, kwargs: dict) -> gym.Env:
        import vismpc.envs  # noqa: F401  (registers vismpc's own ids too)

        import_namespace(self.id)
        try:
            return gym.make(self.id, **kwargs)
        except gym.error.Error as exc:
            raise ConfigError(f"cannot make Gymnasium env {self.id!r}: {exc}") from exc
        except TypeError as exc:
            raise ConfigError(f"Gymnasium env {self.id!r} rejected its kwargs {kwargs}: {exc}") from exc

    def make(self) -> PixelEnv:
        """The wrapped env (images by render() get render_mode='rgb_array'; "auto" images:
        `image_sources` of the env's observation space)."""
        kwargs, images, env = dict(self.kwargs), self.images, None
        if images == (AUTO,):
            env = self._gym_make(kwargs)
            images = image_sources(env.observation_space)
            if RENDER in images and "render_mode" not in kwargs:
                env.close()
                env = None  # made again below, to render
        if RENDER in images:
            kwargs.setdefault("render_mode", "rgb_array")
        if env is None:
            env = self._gym_make(kwargs)
        gt = make_hook(self.ground_truth, self.ground_truth_bodies)
        wrapped = PixelEnv(env, images, self.proprio, self.depth, self.success_key, self.distance_key, gt,
                           {b: "m" for b in self.ground_truth_bodies}, absolute_actions=self.absolute_actions)
        if RENDER in images:
            # Gymnasium's MuJoCo renderer aims its free camera (where default_camera_config leaves it open)
            # at the scene of the first render: render a fixed scene first, so that every process (1 or
            # N collection workers, a later `plan`) sees through the same camera
            wrapped.reset(seed=0)
        return wrapped

    def resolved(self) -> GymEnvSpec:
        """This spec with "auto" images replaced by the sources the env gives (made once to see)."""
        if self.images != (AUTO,):
            return self
        env = self.make()
        try:
            return replace(self, images=tuple(env.images))
        finally:
            env.close()

    def to_dict(self) -> dict:
        """JSON values; `ground_truth` only where set (so datasets recorded before it still resume)."""
        d = json.loads(json.dumps(asdict(self)))
        if d["ground_truth"] is None:
            del d["ground_truth"]
        return d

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
