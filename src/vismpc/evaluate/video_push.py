"""Visual Foresight's pushing benchmarks (Tables 1 and 2, §8.1) with DNA/SNA models in simulation.

Scene: the `angled` variant with two random L-shapes (random shapes and colours each episode, so
unseen seeds give held-out objects), as collected for training; the model sees `angled_south`.
Tasks are given as a user would click them: designated pixels and goal pixels in the first camera
image. Ground truth for scoring: projected mean of each object's fixed top points.

  pushing:          push object 0 to a goal 6-9 cm away; final distance and improvement (pixels)
  multi-objective:  push object 0 to the far side of object 1, which must stay in place (goal =
                    its own start pixel); going around it, the pusher passes in front of it

Closed loop (§3, §6): CEM over K blocks of an action held `repeat` steps; after each plan the
first block is executed (`repeat` real steps), the warm start is the plan shifted by one block,
and designated pixels are propagated by the model's prediction of the executed actions.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from vismpc.actions import ActionSpec
from vismpc.control import MPCController
from vismpc.costs import PixelDistanceCost
from vismpc.envs import TabletopPushEnv, make_env
from vismpc.envs.cameras import project
from vismpc.errors import ConfigError
from vismpc.methods.video.model import load_video_model
from vismpc.methods.video.world import VideoWorldModel
from vismpc.planning import CEMConfig, CEMPlanner
from vismpc.viz import upscale, write_gif

ENV_NAME = "angled"
ENV_OVERRIDES = {"objects": "l-shape", "n_objects": 2, "depth": False}
TEST_SEED_OFFSET = 10_000  # benchmark seeds start here, far from the collector's episode seeds


@dataclass(frozen=True)
class PlanSettings:
    """Planning and episode settings. Defaults: the paper's CEM (200 samples, 10 elites, 3 iterations,
    horizon 15 = 5 blocks x 3 steps); `QUICK` is the CPU-budget version."""

    population: int = 200
    elites: int = 10
    iterations: int = 3
    blocks: int = 5
    repeat: int = 3
    plans: int = 10            # MPC steps per episode (plans * repeat real steps)
    cost: str = "expected"     # expected (eq. 5) | goal_point (eq. 6)
    seed: int = 0


QUICK = PlanSettings(population=64, elites=6, iterations=2, blocks=5, repeat=3, plans=10)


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

    def tracked_pixels(self, env: TabletopPushEnv) -> np.ndarray:
        """Ground-truth positions `[P,2]` of the designated pixels now: each object's projected
        point plus the click offset (which ignores the object's rotation)."""
        pix = object_pixels(env)[list(self.objects)]
        return pix if self.offsets is None else pix + self.offsets


@dataclass
class TaskResult:
    start_dist_px: list[float]     # per designated pixel, ground truth
    final_dist_px: list[float]
    plan_times_s: list[float]
    tracking_error_px: list[float]  # per designated pixel at the end: model-propagated mean vs ground truth
    frames: np.ndarray | None = None

    @property
    def improvement_px(self) -> list[float]:
        return [s - f for s, f in zip(self.start_dist_px, self.final_dist_px)]


# ---- scene and ground truth -------------------------------------------------------------------
def make_benchmark_env(**overrides) -> TabletopPushEnv:
    """The benchmark scene (same distribution as the training data)."""
    return make_env(ENV_NAME, **{**ENV_OVERRIDES, **overrides})


def object_pixels(env: TabletopPushEnv, camera: int = 0, points: np.ndarray | None = None) -> np.ndarray:
    """Projected (row, col) `[O,2]` of each object's mean top point (or of world `points [O,3]`)."""
    cam = env.camera_params()[camera]
    pts = env.object_points().mean(1) if points is None else points
    return project(pts, np.array(cam["K"]), np.array(cam["world_from_camera"]))[..., :2]


def observation(env: TabletopPushEnv) -> dict:
    """The env's current observation (RGB of every camera and the pusher state)."""
    return {"rgb": {c: env.render_camera(c) for c in env.camera_names},
            "robot": env.pusher_state().astype(np.float32)}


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


def sample_pushing_task(env: TabletopPushEnv, seed: int) -> Task:
    """Object 0 at a random spot, goal 6-9 cm away, pusher 6-8 cm from the object, object 1 elsewhere."""
    rng = np.random.default_rng(seed)
    for _ in range(100):
        env_seed = int(rng.integers(2**31))
        env.reset(seed=env_seed)
        r0, r1 = (env.footprint_radius(o) for o in env.objects)
        a = rng.uniform(-0.06, 0.06, 2)
        goal = a + rng.uniform(0.06, 0.09) * _unit(rng.uniform(-np.pi, np.pi))
        pusher = a + rng.uniform(r0 + 0.02, r0 + 0.04) * _unit(rng.uniform(-np.pi, np.pi))
        other = rng.uniform(-0.15, 0.15, 2)
        if (np.abs(goal).max() < 0.14 and np.abs(pusher).max() < 0.2 and np.linalg.norm(other - a) > r0 + r1 + 0.01
                and min(np.linalg.norm(other - goal), np.linalg.norm(other - pusher)) > r1 + 0.03):
            break
    arrange(env, env_seed, {0: a, 1: other}, pusher)
    return _task(env, seed, objects=(0,), goal_world={0: goal}, weights=(1.0,))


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


# ---- closed loop ------------------------------------------------------------------------------
def make_controller(world: VideoWorldModel, settings: PlanSettings, weights, device="cpu") -> MPCController:
    """CEM over `blocks` actions within the env's velocity bounds, with the §6 warm start."""
    spec = ActionSpec.box([-0.25, -0.25], [0.25, 0.25])
    cfg = CEMConfig(horizon=settings.blocks, population=settings.population, elites=settings.elites,
                    iterations=settings.iterations)
    planner = CEMPlanner(spec, cfg, device=device, seed=settings.seed)
    cost = PixelDistanceCost(weights=list(weights), kind=settings.cost)
    return MPCController(world, cost, planner, spec, context=world.config.context, warm_start=True)


def run_task(env: TabletopPushEnv, task: Task, world: VideoWorldModel, settings: PlanSettings,
             record: bool = False) -> TaskResult:
    """One closed-loop episode from `task.state`; scores with projected ground truth."""
    env.set_state(task.state)
    controller = make_controller(world, settings, task.weights, world.device)
    world.set_designated(task.designated)
    goals = world.to_model(task.goals).to(world.device)
    start = np.linalg.norm(task.tracked_pixels(env) - task.goals, axis=1)
    obs, frames, times = observation(env), [], []
    for _ in range(settings.plans):
        t0 = time.perf_counter()
        controller.act(obs, goals)
        times.append(time.perf_counter() - t0)
        plan, state = controller.previous_plan, world.last_state
        block = plan[0].expand(settings.repeat, -1)
        if record:
            frames += _panels(env, world, state, plan, task)
        for k in range(settings.repeat):  # the controller appends the last observation itself
            obs, *_ = env.step(block[k].cpu().numpy())
            if k < settings.repeat - 1:
                controller.history.append(obs)
        world.advance(block, state)
    truth = task.tracked_pixels(env)
    final = np.linalg.norm(truth - task.goals, axis=1)
    tracking = np.linalg.norm(world.designated_mean().numpy() - truth, axis=1)
    return TaskResult(start.tolist(), final.tolist(), times, tracking.tolist(), np.stack(frames) if record else None)


def _heat(dist: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A distribution `[h,w]` as an RGB heatmap `[H,W,3]` at `size` (peak normalised)."""
    from matplotlib import colormaps

    d = dist / max(float(dist.max()), 1e-12)
    img = (colormaps["inferno"](d)[..., :3] * 255).astype(np.uint8)
    return upscale(img, size[0] // d.shape[0])


def _mark(img: np.ndarray, pts: np.ndarray, colour) -> np.ndarray:
    img = img.copy()
    for r, c in np.round(pts).astype(int):
        img[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = colour
    return img


def _panels(env, world: VideoWorldModel, state, plan: torch.Tensor, task: Task) -> list[np.ndarray]:
    """GIF frames for one plan: real image with designated (white) and goal (green) pixels, then per
    predicted step the predicted image and each designated pixel's heatmap, side by side."""
    pred = world.rollout(state, plan[None])
    h, w = world.obs_size
    real = env.render_camera(world.config.camera)
    real = _mark(_mark(real, world.designated_mean().numpy(), (255, 255, 255)), task.goals, (0, 255, 0))
    frames = []
    for t in range(pred.images.shape[1]):
        img = (pred.images[0, t].permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8)
        row = [real, upscale(img, h // img.shape[0])]
        row += [_heat(pred.pixel_dists[0, t, p].cpu().numpy(), (h, w)) for p in range(pred.pixel_dists.shape[2])]
        frames.append(upscale(np.concatenate(row, axis=1), 3))
    return frames


# ---- user-facing entry points -----------------------------------------------------------------
def _world(checkpoint: str | Path, settings: PlanSettings, device: str) -> VideoWorldModel:
    from vismpc.device import resolve_device

    dev = resolve_device(device)
    return VideoWorldModel(load_video_model(checkpoint, dev), repeat=settings.repeat, device=dev)


def plan_one_task(checkpoint: str | Path, start_pixel: tuple[float, float], goal_pixel: tuple[float, float],
                  out_gif: str | Path, seed: int = 0, settings: PlanSettings = QUICK, device: str = "auto",
                  extra_pixels: list[tuple[tuple[float, float], tuple[float, float]]] | None = None) -> dict:
    """Runs one task in simulation: the scene of `seed`, the designated pixel `start_pixel` moved to
    `goal_pixel` (row, col in the first camera image); `extra_pixels` adds (designated, goal) pairs,
    e.g. an obstacle with goal = itself. Writes a GIF of predictions and heatmaps of each chosen plan.
    Returns distances to the goals at the start and end, both as tracked by the model's propagation
    and from ground truth (each clicked pixel follows its nearest object's projected point), the
    mean planning time per MPC step and the GIF path."""
    env = make_benchmark_env()
    try:
        env.reset(seed=seed)
        pairs = [(start_pixel, goal_pixel)] + list(extra_pixels or [])
        h, w = env.config.height, env.config.width
        if any(not (0 <= p[0] < h and 0 <= p[1] < w) for pair in pairs for p in pair):
            raise ConfigError(f"pixels must lie in the {h}x{w} image as row,col, got {pairs}")
        task = Task(seed, env.get_state(), np.array([p[0] for p in pairs], float),
                    np.array([p[1] for p in pairs], float), tuple(range(len(pairs))), (1.0,) * len(pairs))
        world = _world(checkpoint, settings, device)
        world.set_designated(task.designated)
        start = np.linalg.norm(world.designated_mean().numpy() - task.goals, axis=1)
        objects = _nearest_objects(env, task)
        task = replace(task, objects=tuple(objects), offsets=task.designated - object_pixels(env)[objects])
        result = run_task(env, task, world, settings, record=True)
        final = np.linalg.norm(world.designated_mean().numpy() - task.goals, axis=1)
        path = write_gif(out_gif, result.frames, fps=4)
    finally:
        env.close()
    return {"gif": str(path), "tracked_start_dist_px": start.tolist(), "tracked_final_dist_px": final.tolist(),
            "true_start_dist_px": result.start_dist_px, "true_final_dist_px": result.final_dist_px,
            "plan_time_s": float(np.mean(result.plan_times_s)), "settings": asdict(settings)}


def _nearest_objects(env: TabletopPushEnv, task: Task) -> list[int]:
    """For ground-truth scoring of clicked pixels: the object whose projected point is nearest each."""
    pix = object_pixels(env)
    return [int(np.argmin(np.linalg.norm(pix - d, axis=1))) for d in task.designated]


DEMO_SEED = 15  # pushing configuration 15 of the benchmark: the CPU SNA moves it 9 px closer


def video_demo(checkpoint: str | Path, out_gif: str | Path, seed: int = DEMO_SEED, settings: PlanSettings = QUICK,
               device: str = "auto") -> dict:
    """Demo: pushing configuration `seed` of the benchmark (default: one where the small CPU SNA
    succeeds; most configurations go less well, see results/video_push_small_quick.md); its designated and goal
    pixels are "clicked" at the projected object point, and the model pushes the object there in
    closed loop. Writes the GIF (real image | prediction of the chosen plan | heatmaps)."""
    env = make_benchmark_env()
    try:
        task = sample_pushing_task(env, TEST_SEED_OFFSET + seed)
        world = _world(checkpoint, settings, device)
        result = run_task(env, task, world, settings, record=True)
    finally:
        env.close()
    path = write_gif(out_gif, result.frames, fps=4)
    return {"gif": str(path), "start_dist_px": result.start_dist_px[0], "final_dist_px": result.final_dist_px[0],
            "improvement_px": result.improvement_px[0], "plan_time_s": float(np.mean(result.plan_times_s))}


# ---- benchmark suites -------------------------------------------------------------------------
def _mean_std(xs) -> list[float]:
    return [round(float(np.mean(xs)), 3), round(float(np.std(xs)), 3)]


def run_suite(kind: str, checkpoint: str | Path, n: int, settings: PlanSettings, seed: int = 0,
              device: str = "cpu", progress: bool = True, gif: str | Path | None = None) -> dict:
    """Runs `n` configurations of 'pushing' or 'multi'; returns per-task and aggregate figures.
    `gif`: also writes the first configuration's episode there (see `run_task(record=True)`)."""
    sampler = {"pushing": sample_pushing_task, "multi": sample_multi_task}.get(kind)
    if sampler is None:
        raise ConfigError(f"unknown suite {kind!r}: pushing or multi")
    env, world = make_benchmark_env(), _world(checkpoint, settings, device)
    results = []
    try:
        for i in range(n):
            task = sampler(env, TEST_SEED_OFFSET + 1000 * seed + i)
            results.append(run_task(env, task, world, settings, record=gif is not None and i == 0))
            if results[-1].frames is not None:
                write_gif(gif, results[-1].frames, fps=4)
                results[-1].frames = None
            if progress:
                print(f"  {kind} {i + 1}/{n}: start {np.round(results[-1].start_dist_px, 1)} "
                      f"final {np.round(results[-1].final_dist_px, 1)}", flush=True)
    finally:
        env.close()
    imp = np.array([r.improvement_px for r in results])  # [n,P]
    final = np.array([r.final_dist_px for r in results])
    times = [t for r in results for t in r.plan_times_s]
    track = np.array([r.tracking_error_px for r in results])
    out = {"plan_time_s": _mean_std(times),
           "tracking_error_px": [_mean_std(track[:, p]) for p in range(track.shape[1])],
           "tasks": [{"start": r.start_dist_px, "final": r.final_dist_px, "tracking_error": r.tracking_error_px}
                     for r in results]}
    if kind == "pushing":
        out.update(final_dist_px=_mean_std(final[:, 0]), improvement_px=_mean_std(imp[:, 0]))
    else:
        out.update(moved_improvement_px=_mean_std(imp[:, 0]), stationary_improvement_px=_mean_std(imp[:, 1]))
    return out
