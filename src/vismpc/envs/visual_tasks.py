"""Visual Foresight tasks: what a task is (a simulator state with designated and goal pixels in one
or more camera views), where objects project in the camera images, and the pushing scene's task
samplers (Tables 1-3, §8.1). Shared by the MPC setup (`vismpc.mpc`), the pushing suites
(`vismpc.evaluate.video_push`) and the gripper tasks (`vismpc.envs.grasp_tasks`).

The benchmark scene: the `angled` variant with two random L-shapes (random shapes and colours each
episode, so unseen seeds give held-out objects), as collected for training. Tasks are given as a
user would click them: designated pixels and goal pixels in the first camera image. Ground truth
for scoring: the projected mean of each object's fixed top points.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from vismpc.envs import TabletopPushEnv, make_env
from vismpc.envs.cameras import project
from vismpc.errors import ConfigError

ENV_NAME = "angled"
ENV_OVERRIDES = {"objects": "l-shape", "n_objects": 2, "depth": False}
TEST_SEED_OFFSET = 10_000  # benchmark seeds start here, far from the collector's episode seeds


def object_pixels(env: TabletopPushEnv, camera: int = 0, points: np.ndarray | None = None) -> np.ndarray:
    """Projected (row, col) `[O,2]` of each object's mean top point (or of world `points [O,3]`)."""
    cam = env.camera_params()[camera]
    pts = env.object_points().mean(1) if points is None else points
    return project(pts, np.array(cam["K"]), np.array(cam["world_from_camera"]))[..., :2]


def robot_pixel(env: TabletopPushEnv, camera: int = 0) -> np.ndarray:
    """Projected (row, col) `[2]` of the robot's top centre now (the pusher, or the gripper body)."""
    body = env.data.body("gripper" if env.gripper else "pusher")
    top = body.xpos.copy()
    if not env.gripper:
        from vismpc.envs.tabletop import PUSHER_HALF_HEIGHT

        top[2] += PUSHER_HALF_HEIGHT
    return object_pixels(env, camera, top[None])[0]


@dataclass
class Task:
    """A configuration: exact simulator state, designated and goal pixels `[P,2]` (row, col) in the
    first camera image, weights `[P]`, and the object index of each designated pixel."""

    seed: int
    state: object
    designated: np.ndarray
    goals: np.ndarray
    objects: tuple[int, ...]
    weights: tuple[float, ...]
    offsets: np.ndarray | None = None  # [P,2] clicked pixel minus its object's projected point
    goal_state: object = None  # a simulator state showing the goal (the goal image's scene), or None
    views: tuple[int, ...] = (0,)  # cameras; with several, designated pixels and goals are view-major [V*P,2]
    goal_point: np.ndarray | None = None  # [3] world target of object objects[0]'s centre (scored in cm)

    def tracked_pixels(self, env: TabletopPushEnv, object_points: np.ndarray | None = None) -> np.ndarray:
        """Ground-truth positions `[P,2]` of the designated pixels: each object's projected point
        plus the click offset (which ignores the object's rotation), now or for the simulator's
        `object_points [O,4,3]` (e.g. from an env info)."""
        pts = None if object_points is None else np.asarray(object_points).mean(1)
        pix = np.concatenate([object_pixels(env, v, pts)[list(self.objects)] for v in self.views])
        return pix if self.offsets is None else pix + self.offsets


# ---- the pushing scene's tasks -------------------------------------------------------------------
def make_benchmark_env(**overrides) -> TabletopPushEnv:
    """The benchmark scene (same distribution as the training data)."""
    return make_env(ENV_NAME, **{**ENV_OVERRIDES, **overrides})


def random_scene_images(n: int, seed: int = 0) -> np.ndarray:
    """Camera images `[n,h,w,3]` of `n` random benchmark scenes (e.g. a classifier's negatives)."""
    env = make_benchmark_env()
    try:
        return np.stack([env.reset(seed=seed * 100_000 + i)[0]["rgb"][env.camera_names[0]] for i in range(n)])
    finally:
        env.close()


def arrange(env: TabletopPushEnv, seed: int, xy: dict[int, np.ndarray], pusher: np.ndarray) -> None:
    """Reset with `seed` (objects' shapes, colours, yaws), then place objects `xy {k: [2]}` and the
    pusher, and let everything settle."""
    import mujoco  # after vismpc.envs has chosen the GL backend

    env.reset(seed=seed)
    for k, p in xy.items():
        adr = env.model.jnt_qposadr[env.model.joint(f"{env.objects[k].name}_joint").id]
        env.data.qpos[adr:adr + 2] = p
    env.data.qpos[:2] = pusher
    env.data.qvel[:] = 0.0
    mujoco.mj_forward(env.model, env.data)
    for _ in range(2):
        env.step(np.zeros(2))


def _unit(angle: float) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])


# start-to-goal distance: ("px", lo, hi) of the designated pixel in the 64x64 image, ("m", lo, hi) of the object
# on the table, or None (6-9 cm, the first set's sequence)
PUSH_DISTANCES = {"paper": ("px", 20.0, 30.0), "short": None,
                  "15cm": ("m", 0.14, 0.16), "30cm": ("m", 0.29, 0.31)}  # the last two: VF Table 3's short and long
PAPER_PLANS = 15  # MPC steps (45 real steps) for a paper-distance push: ~25 cm at 1-2 cm per step plus the approach


def sample_pushing_task(env: TabletopPushEnv, seed: int, distance: str = "paper", goal_image: bool = False) -> Task:
    """Object 0 at a random spot and a goal for it; pusher 2-4 cm from the object's footprint, object 1
    elsewhere, off the straight push path. distance 'paper': the goal 20-30 px from the object's point
    in the 64x64 image (mean ~25 px, Visual Foresight Table 1's start distance; ~20-30 cm here);
    'short': 6-9 cm (~8 px); '15cm' / '30cm': the object 15 / 30 cm from its goal (VF Table 3).
    goal_image: also set `goal_state`, the scene with object 0 at its goal and the pusher elsewhere."""
    if distance not in PUSH_DISTANCES:
        raise ConfigError(f"unknown pushing distance {distance!r}: {' or '.join(PUSH_DISTANCES)}")
    band = PUSH_DISTANCES[distance]
    rng = np.random.default_rng(seed)
    for _ in range(100):
        env_seed = int(rng.integers(2**31))
        env.reset(seed=env_seed)
        r0, r1 = (env.footprint_radius(o) for o in env.objects)
        top = env.object_points().mean(1)[0] - np.r_[env.object_poses()[0, :2], 0.0]  # top point - origin (x, y)
        for _ in range(1 if band is None else 200):  # short: one draw per scene (the first set's sequence)
            if band is not None and band[0] == "m":  # a push of a given length: centred on a random midpoint
                half, u = rng.uniform(band[1], band[2]) / 2, _unit(rng.uniform(-np.pi, np.pi))
                mid = rng.uniform(-0.04, 0.04, 2)
                a, goal = mid - half * u - top[:2], mid + half * u  # the object's origin; its mean top point's goal
            else:
                a = rng.uniform(-0.06, 0.06, 2) if band is None else rng.uniform(-0.12, 0.12, 2)
                reach = rng.uniform(0.06, 0.09) if band is None else rng.uniform(0.12, 0.34)
                goal = a + reach * _unit(rng.uniform(-np.pi, np.pi))
            pusher = a + rng.uniform(r0 + 0.02, r0 + 0.04) * _unit(rng.uniform(-np.pi, np.pi))
            other = rng.uniform(-0.15, 0.15, 2)
            ok = (np.abs(goal).max() < 0.14 and np.abs(a).max() < 0.17 and np.abs(pusher).max() < 0.2
                  and np.linalg.norm(other - a) > r0 + r1 + 0.01
                  and min(np.linalg.norm(other - goal), np.linalg.norm(other - pusher)) > r1 + 0.03)
            if ok and band is not None and band[0] == "px":  # designated (top point), goal pixel as `_task` has them
                pix = object_pixels(env, points=np.array([top + np.r_[a, 0.0], np.r_[goal, top[2]]]))
                ok = band[1] + 0.5 <= np.linalg.norm(pix[1] - pix[0]) <= band[2] - 0.5
            elif ok and band is not None:
                ok = band[1] <= np.linalg.norm(goal - a - top[:2]) <= band[2]
            if ok and band is not None:
                ok = _segment_clear(a, goal, other, r0 + r1 + 0.01)
            if ok:
                break
        if ok:
            break
    if band is not None and band[0] == "m" and not ok:
        raise ConfigError(f"no {distance} push fits the table for seed {seed}")
    arrange(env, env_seed, {0: a, 1: other}, pusher)
    task = _task(env, seed, objects=(0,), goal_world={0: goal}, weights=(1.0,))
    if goal_image:
        origin = goal - top[:2]  # the object's origin where its mean top point (the designated pixel) is on the goal
        task = replace(task, goal_state=_goal_scene(env, env_seed, task, {0: origin, 1: other}, (r0, r1), seed))
    return task


ANYWHERE_STREAM = 41  # the `anywhere` suite's random stream: its scenes are disjoint from every other suite's
ANYWHERE_BAND_PX = (20.0, 30.0)  # its start-to-goal distance in the 64x64 image
ANYWHERE_PLANS = PAPER_PLANS  # 45 real steps at up to 2.5 cm per step and axis: an approach across the table
                              # (<= ~40 cm) and a paper-distance push (~25 cm) both fit


def sample_anywhere_task(env: TabletopPushEnv, seed: int) -> Task:
    """A task as a user sets one up: the scene exactly as `env.reset` makes it (the pusher wherever it
    starts), the designated pixel on a random object's point and its goal 20-30 px away in the 64x64
    image, the object's goal on the table (|x|, |y| < 14 cm) and clear of the other object."""
    rng = np.random.default_rng([seed, ANYWHERE_STREAM])
    lo, hi = ANYWHERE_BAND_PX
    for _ in range(100):
        env.reset(seed=int(rng.integers(2**31)))
        k = int(rng.integers(len(env.objects)))
        pts, pix = env.object_points().mean(1), object_pixels(env)
        radii = [env.footprint_radius(o) for o in env.objects]
        for _ in range(200):
            goal = pts[k].copy()
            goal[:2] = rng.uniform(-0.14, 0.14, 2)
            goal_pix = object_pixels(env, points=goal[None])[0]
            clear = all(np.linalg.norm(goal[:2] - pts[j, :2]) > radii[k] + radii[j] + 0.01
                        for j in range(len(pts)) if j != k)
            if clear and lo + 0.5 <= np.linalg.norm(goal_pix - pix[k]) <= hi - 0.5:
                return Task(seed, env.get_state(), pix[[k]], goal_pix[None], (k,), (1.0,))
    raise ConfigError(f"no anywhere task fits the table for seed {seed}")


def _goal_scene(env: TabletopPushEnv, env_seed: int, task: Task, xy: dict[int, np.ndarray], radii, seed: int):
    """The simulator state of the task's goal image: objects at `xy`, the pusher at a random spot
    clear of them (its own generator, so the task sequence does not change); the env is left in
    the task's start state."""
    rng = np.random.default_rng([seed, 1])
    for _ in range(200):
        pusher = rng.uniform(-0.2, 0.2, 2)
        if all(np.linalg.norm(pusher - p) > r + 0.05 for p, r in zip(xy.values(), radii, strict=True)):
            break
    arrange(env, env_seed, xy, pusher)
    state = env.get_state()
    env.set_state(task.state)
    return state


def _segment_clear(a: np.ndarray, b: np.ndarray, point: np.ndarray, radius: float) -> bool:
    """Whether the segment a-b passes farther than `radius` from `point` (the push path avoids object 1)."""
    d = b - a
    t = np.clip(np.dot(point - a, d) / (np.dot(d, d) + 1e-12), 0.0, 1.0)
    return bool(np.linalg.norm(a + t * d - point) > radius)


def sample_multi_task(env: TabletopPushEnv, seed: int) -> Task:
    """Object 1 (stationary) near the centre, object 0 in front of it (towards the camera), the goal of
    object 0 on the far side of object 1 and the pusher in front of object 0, so that pushing object 0
    around object 1 takes the pusher in front of it (occluding it)."""
    rng = np.random.default_rng(seed)
    env_seed = int(rng.integers(2**31))
    env.reset(seed=env_seed)
    r0, r1 = (env.footprint_radius(o) for o in env.objects)
    b = rng.uniform(-0.03, 0.03, 2)
    u = _unit(-np.pi / 2 + rng.uniform(-0.6, 0.6))  # from object 1 towards object 0 and the camera
    a = b + (r0 + r1 + 0.015) * u
    goal = b - (r1 + 0.05) * u
    pusher = a + (r0 + 0.025) * u
    arrange(env, env_seed, {0: a, 1: b}, pusher)
    return _task(env, seed, objects=(0, 1), goal_world={0: goal}, weights=(1.0, 1.0))


def _task(env: TabletopPushEnv, seed: int, objects: tuple[int, ...], goal_world: dict[int, np.ndarray],
          weights: tuple[float, ...]) -> Task:
    """Designated pixels on the objects; goals projected from world goal x-y (others stay put)."""
    pix = object_pixels(env)
    pts = env.object_points().mean(1)
    goals = []
    for k in objects:
        if k in goal_world:
            g = pts[k].copy()
            g[:2] = goal_world[k]
            goals.append(object_pixels(env, points=g[None])[0])
        else:
            goals.append(pix[k])
    return Task(seed, env.get_state(), pix[list(objects)], np.array(goals), objects, weights)
