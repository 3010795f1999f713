"""Ground truth for any env: where its objects are, from a hook the user names, for evaluation
only (never an observation, never fed to a model).

    hook(env) -> object positions      # `--ground-truth module:function`; env: as gym.make made it
                                       # (env.unwrapped for its attributes)

The positions of O objects (the same O at every call; the robot is not an object), in one of:
- `[O,2]`: (row, col) pixels in the stored image of the env's first camera (vismpc's convention,
  `vismpc.envs.cameras`: the centre of pixel [r, c] is at (r, c));
- `[O,3]`: world points, projected through the env's own camera (`PixelEnv.camera_params`: K and
  world_from_camera, known for Gymnasium's MuJoCo envs rendered from their free camera);
- `([O,3], {"K": [3,3], "world_from_camera": [4,4]})`: world points and the camera that sees them
  (OpenCV pinhole; world_from_camera maps the OpenCV camera frame to the world);
- `{name: [2] or [3]}`: named objects, each a pixel or a world point as above (all alike), e.g.
  MuJoCo body positions (`mujoco_body_positions`, `--ground-truth-bodies`).
One object may be given alone (`[2]`, `[3]`). `object_pixels` turns every form into `[O,2]`
pixels of the first camera, the one form evaluation and datasets use (`info["object_pixels"]`,
`data/object_pixels`); `pixel_task_truth` scores designated pixels with them, and
`random_object_goal` is a task sampler (`vismpc evaluate --task-sampler`) for any env that has them.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vismpc.errors import ConfigError, VismpcError

FORMS = ("give [O,2] pixels (row, col), [O,3] world points, (points [O,3], {'K': [3,3], 'world_from_camera': "
         "[4,4]}) or {name: position}")


@dataclass(frozen=True)
class GroundTruthHook:
    """A hook with the name errors call it by; an exception it raises becomes one line naming it."""

    fn: Callable
    name: str

    def __call__(self, env):
        try:
            return self.fn(env)
        except VismpcError:
            raise
        except Exception as exc:
            raise ConfigError(f"ground truth {self.name} raised {type(exc).__name__}: {exc}") from exc


def load_hook(path: str, what: str = "ground truth") -> Callable:
    """The function `module:function` names (the module importable, or a module file in the current
    folder; `function` may be dotted, e.g. `Class.method`); a one-line error naming `what` if not."""
    module_name, sep, attr = str(path).partition(":")
    if not sep or not module_name or not attr:
        raise ConfigError(f"{what} hook {path!r}: name it as module:function, e.g. mypkg.gt:object_pixels")
    try:
        module = import_user_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"{what} hook {path!r}: cannot import {module_name!r} ({exc}); install it, put it on "
                          f"PYTHONPATH or run from its folder") from exc
    fn = module
    for part in attr.split("."):
        fn = getattr(fn, part, None)
        if fn is None:
            raise ConfigError(f"{what} hook {path!r}: module {module_name!r} has no {attr!r}")
    if not callable(fn):
        raise ConfigError(f"{what} hook {path!r}: {attr!r} is a {type(fn).__name__}, not a function")
    return fn


def import_user_module(module_name: str):
    """Imports `module_name` (a user's hooks, or the module of a `module:Env-v0` id); when it is not
    found, once more with the current folder on sys.path (as `python -m` would have it), where a module
    file or package of that name is there."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        top = module_name.split(".")[0]
        here = Path.cwd()
        if exc.name != top or not ((here / f"{top}.py").is_file() or (here / top).is_dir()) \
                or str(here) in sys.path:
            raise
        sys.path.insert(0, str(here))
        return importlib.import_module(module_name)


def hook_name(fn: Callable) -> str:
    """How errors name a hook: a `GroundTruthHook`'s name, else module:qualname."""
    return getattr(fn, "name", None) or f"{getattr(fn, '__module__', '?')}:{getattr(fn, '__qualname__', fn)}"


def mujoco_body_positions(*bodies: str) -> Callable:
    """A ground-truth hook for MuJoCo envs: `{body: [3]}`, the world positions (metres) of the named bodies."""
    def positions(env) -> dict:
        data = env.unwrapped.data
        return {b: np.array(data.body(b).xpos, dtype=np.float64) for b in bodies}
    return GroundTruthHook(positions, f"--ground-truth-bodies {','.join(bodies)}")


def make_hook(path: str | None, bodies: tuple[str, ...] = ()) -> Callable | None:
    """The hook of `--ground-truth` (`load_hook`) or `--ground-truth-bodies` (`mujoco_body_positions`),
    None for neither; both is a one-line error."""
    if path and bodies:
        raise ConfigError("give --ground-truth or --ground-truth-bodies, not both")
    if path:
        return GroundTruthHook(load_hook(path), path)
    return mujoco_body_positions(*bodies) if bodies else None


def as_arrays(value):
    """A hook's value with its positions as numpy arrays (dicts and the (points, camera) pair kept)."""
    if isinstance(value, dict):
        return {k: np.asarray(v) for k, v in value.items()}
    if _with_camera(value):
        return np.asarray(value[0])
    return np.asarray(value)


def _with_camera(value) -> bool:
    return isinstance(value, tuple) and len(value) == 2 and isinstance(value[1], dict)


def object_pixels(value, camera: Callable[[], dict], name: str = "ground truth") -> np.ndarray:
    """`[O,2]` float64 (row, col) pixels of a hook's `value` (any form of the module docstring) in the
    first camera's image; `camera()` gives that camera's record (name, and K, world_from_camera where
    known), asked only for world points. One line naming the hook `name` on a bad form or a NaN."""
    cam = None
    if _with_camera(value):
        value, cam = value
        missing = [k for k in ("K", "world_from_camera") if k not in cam]
        if missing:
            raise ConfigError(f"ground truth {name} gave a camera without {', '.join(missing)}: {FORMS}")
    if isinstance(value, dict):
        if not value:
            raise ConfigError(f"ground truth {name} returned no objects: {FORMS}")
        parts = [np.asarray(v, dtype=np.float64).reshape(-1) for v in value.values()]
        if len({p.size for p in parts}) != 1:
            raise ConfigError(f"ground truth {name} returned positions of sizes {[p.size for p in parts]}: give "
                              f"every object as a pixel [2] or every one as a world point [3]")
        points = np.stack(parts)
    else:
        try:
            points = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"ground truth {name} returned {type(value).__name__}, not numbers: {FORMS}") from exc
        points = points[None] if points.ndim == 1 else points
    if points.ndim != 2 or points.shape[-1] not in (2, 3) or len(points) == 0:
        raise ConfigError(f"ground truth {name} returned shape {list(np.shape(points))}: {FORMS}")
    if not np.isfinite(points).all():
        raise ConfigError(f"ground truth {name} returned a non-finite position ({points.tolist()}): every object "
                          f"needs a position at every step")
    if points.shape[-1] == 2:
        if cam is not None:
            raise ConfigError(f"ground truth {name} gave a camera with pixels [O,2]: a camera is for world points")
        return points
    cam = cam or camera()
    if "K" not in cam or "world_from_camera" not in cam:
        raise ConfigError(f"ground truth {name} returned world points [O,3] but camera {cam.get('name')!r} has no K "
                          f"and world_from_camera: return (points, {{'K': ..., 'world_from_camera': ...}}) or "
                          f"pixels [O,2]")
    from vismpc.envs.cameras import project

    pixels = project(points, np.asarray(cam["K"], np.float64), np.asarray(cam["world_from_camera"], np.float64))
    if not np.isfinite(pixels).all():
        raise ConfigError(f"ground truth {name}: world points {points.tolist()} do not project into camera "
                          f"{cam.get('name')!r}")
    return pixels[:, :2]


def follow_objects(designated, objects) -> tuple[np.ndarray, np.ndarray]:
    """Which object each designated pixel `[P,2]` is on (the nearest of `objects [O,2]`, pixels) and
    its offset from that object's pixel `[P,2]`: `tracked` moves it with the object after."""
    designated, objects = np.asarray(designated, float).reshape(-1, 2), np.asarray(objects, float).reshape(-1, 2)
    index = np.argmin(np.linalg.norm(designated[:, None] - objects[None], axis=-1), axis=1)
    return index, designated - objects[index]


def tracked(objects, index: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """The designated pixels `[P,2]` where their objects `[O,2]` are now (`follow_objects`'s index and
    offsets; the offset ignores the object's rotation)."""
    return np.asarray(objects, float).reshape(-1, 2)[index] + offsets


def pixel_task_truth(designated, goals, start_objects, final_objects) -> dict:
    """Ground-truth scores of designated pixels `[P,2]` pushed towards `goals [P,2]`: each follows
    its nearest object (`follow_objects` at the start, `start_objects [O,2]`) to where that object is
    at the end (`final_objects [O,2]`). Returns start_dist_px and final_dist_px `[P]` and final_px
    `[P,2]`, the designated pixels' true end positions."""
    goals = np.asarray(goals, float).reshape(-1, 2)
    index, offsets = follow_objects(designated, start_objects)
    final = tracked(final_objects, index, offsets)
    return {"start_dist_px": np.linalg.norm(tracked(start_objects, index, offsets) - goals, axis=1),
            "final_dist_px": np.linalg.norm(final - goals, axis=1), "final_px": final,
            "object_offset_px": np.linalg.norm(offsets, axis=1)}


def random_object_goal(env, seed: int) -> dict:
    """A task sampler for any env with ground truth: the designated pixel on object 0 (its
    ground-truth pixel) and its goal a quarter of the image's shorter side away, in a random
    direction that stays inside the image."""
    pixels = env.object_pixels()
    if pixels is None:
        raise ConfigError("random_object_goal needs the env's ground truth: give --ground-truth module:function")
    h, w = env.sizes[env.camera_names[0]]
    start, rng, reach = np.asarray(pixels[0], float), np.random.default_rng(seed), 0.25 * min(h, w)
    for _ in range(100):
        angle = rng.uniform(0, 2 * np.pi)
        goal = start + reach * np.array([np.sin(angle), np.cos(angle)])
        if 0 <= goal[0] <= h - 1 and 0 <= goal[1] <= w - 1:
            break
    goal = np.clip(goal, 0, [h - 1, w - 1])
    return {"designated": [start.tolist()], "goals": [goal.tolist()]}
