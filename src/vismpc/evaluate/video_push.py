"""Visual Foresight's pushing benchmarks (Tables 1 and 2, §8.1) with DNA/SNA models in simulation.

Scene: the `angled` variant with two random L-shapes (random shapes and colours each episode, so
unseen seeds give held-out objects), as collected for training; the model sees `angled_south`.
Tasks are given as a user would click them: designated pixels and goal pixels in the first camera
image. Ground truth for scoring: projected mean of each object's fixed top points.

  pushing:          push object 0 to a goal 20-30 px away in the 64x64 image (the paper's Table 1
                    starts ~26 px away; ~20-30 cm here), 15 MPC steps; final distance and improvement
  pushing_short:    the first set: goals 6-9 cm (~8 px) away, 10 MPC steps
  multi-objective:  push object 0 to the far side of object 1, which must stay in place (goal =
                    its own start pixel); going around it, the pusher passes in front of it

Closed loop (§3, §6) through `vismpc.control.run_episode`: CEM over K blocks of an action held
`repeat` steps; after each plan the first block is executed (`repeat` real steps, every
observation joining the model's context), the warm start is the plan shifted by one block, and the
`DesignatedPixelPropagation` hook moves the designated pixels by the model's prediction of the
executed actions. GIF panels are a hook too (`vismpc.methods.video.viz.VideoPanels`). Suites run their configurations on
Ray workers (`workers`, `ray_address`); every configuration's planner has the same seed
(`settings.seed`), so results do not depend on the worker count. User-facing entry points (plan a
clicked task, the demo) are in `vismpc.api`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path

import numpy as np
import torch

from vismpc.actions import ActionSpec
from vismpc.checkpoint import load_checkpoint_meta
from vismpc.control import Hook, MPCController, run_episode
from vismpc.costs import PixelDistanceCost
from vismpc.device import PRECISIONS, resolve_device, resolve_precision
from vismpc.envs import TabletopPushEnv, make_env
from vismpc.envs.reflex import ReflexActions
from vismpc.envs.wrappers import ResetToState, current_observation
from vismpc.errors import ConfigError
from vismpc.evaluate.grasp_tasks import GRASP_SAMPLERS, scripted_episode
from vismpc.evaluate.visual_tasks import Task, object_pixels
from vismpc.methods.video.model import load_video_model
from vismpc.methods.video.tracking import (
    TRACKERS,
    MILTracker,
    OracleTracker,
    RegistrationTracker,
    Relocalisation,
    Tracker,
)
from vismpc.methods.video.viz import VideoPanels
from vismpc.methods.video.world import DesignatedPixelPropagation, VideoWorldModel
from vismpc.metrics import mean_std
from vismpc.parallel import gpu_share, parallel_imap
from vismpc.planning import CEMConfig, CEMPlanner
from vismpc.viz import write_gif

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
    plans: int | None = None   # MPC steps per episode (plans * repeat real steps); None: the suite's (SUITE_PLANS)
    cost: str = "expected"     # expected (eq. 5) | goal_point (eq. 6) | expected_final (eq. 5, last step only)
    seed: int = 0
    precision: str = "auto"    # model rollouts: auto (bf16 where native) | fp32 | bf16 (VideoWorldModel)
    tracker: str = "propagation"  # how designated pixels are found before each plan (vismpc.methods.video.tracking)
    registration: str | None = None  # the registration checkpoint (tracker 'registration')
    compile: bool = False      # torch.compile the model's core (VideoWorldModel): faster, equal to 1e-5
    planner: str = "cem"       # cem | random (uniformly random actions: the floor of a table)
    run_reflex: bool = False   # gripper: the robot keeps the grasp reflex and the rollouts apply it (envs.reflex)


QUICK = PlanSettings(population=64, elites=6, iterations=2, blocks=5, repeat=3)


@dataclass
class TaskResult:
    start_dist_px: list[float]     # per designated pixel, ground truth
    final_dist_px: list[float]
    plan_times_s: list[float]
    tracking_error_px: list[float]  # per designated pixel at the end: model-propagated mean vs ground truth
    frames: np.ndarray | None = None
    belief_px: list[list[float]] | None = None  # [P,2] where the tracker (or propagation) puts each pixel at the end
    final_dist_cm: float | None = None  # tasks with a goal_point: the object's centre to it at the end
    grasped: bool | None = None         # gripper tasks: the object was lifted while held at some step
    lift_cm: float | None = None        # gripper tasks: the object's final height above its start
    moved_at_step: int | None = None    # gripper tasks: the first real step with the object 1 cm or more
                                        # from its start (None: never)

    @property
    def improvement_px(self) -> list[float]:
        return [s - f for s, f in zip(self.start_dist_px, self.final_dist_px, strict=True)]


# ---- scene and ground truth -------------------------------------------------------------------
def make_benchmark_env(**overrides) -> TabletopPushEnv:
    """The benchmark scene (same distribution as the training data)."""
    return make_env(ENV_NAME, **{**ENV_OVERRIDES, **overrides})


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


# ---- closed loop ------------------------------------------------------------------------------
def load_world(checkpoint: str | Path, settings: PlanSettings, device: str = "cpu",
               obs_size: tuple[int, int] = (64, 64)) -> VideoWorldModel:
    """The video world model of a DNA/SNA checkpoint, each planned action held `settings.repeat`
    steps, for observation images of `obs_size` (the benchmark scene's 64x64 by default)."""
    dev = resolve_device(device)
    return VideoWorldModel(load_video_model(checkpoint, dev), obs_size=obs_size, repeat=settings.repeat, device=dev,
                           precision=settings.precision, compile=settings.compile)


PIXEL_COSTS = ("expected", "goal_point", "expected_final")


def pixel_cost(name: str, weights) -> PixelDistanceCost:
    """The designated-pixel cost `name` (PIXEL_COSTS; PlanSettings.cost) with per-pixel `weights`."""
    if name not in PIXEL_COSTS:
        raise ConfigError(f"unknown pixel cost {name!r}: choose from {', '.join(PIXEL_COSTS)}")
    return PixelDistanceCost(weights=list(weights), kind=name.removesuffix("_final"),
                             final_only=name.endswith("_final"))


def make_controller(world: VideoWorldModel, settings: PlanSettings, weights, spec: ActionSpec,
                    device="cpu", cost=None) -> MPCController:
    """CEM over `blocks` actions within the action bounds `spec` (the env's), with the §6 warm start;
    the cost is the designated pixels' (`settings.cost`, `weights`) unless `cost` is given (e.g. a
    goal classifier's)."""
    if settings.planner == "random":  # one uniform sample per plan: random actions
        from vismpc.planning import RandomShootingConfig, RandomShootingPlanner

        planner = RandomShootingPlanner(spec, RandomShootingConfig(horizon=settings.blocks, samples=1), device=device,
                                        seed=settings.seed)
        return MPCController(world, cost or PixelDistanceCost(weights=list(weights)), planner,
                             context=world.config.context, warm_start=False)
    if settings.planner != "cem":
        raise ConfigError(f"unknown planner {settings.planner!r}: cem or random")
    cfg = CEMConfig(horizon=settings.blocks, population=settings.population, elites=settings.elites,
                    iterations=settings.iterations)
    planner = CEMPlanner(spec, cfg, device=device, seed=settings.seed)
    cost = cost or pixel_cost(settings.cost, weights)
    return MPCController(world, cost, planner, context=world.config.context, warm_start=True)


def run_task(env: TabletopPushEnv, task: Task, world: VideoWorldModel, settings: PlanSettings,
             record: bool = False, hooks: Sequence[Hook] = (), tracker: Tracker | None = None,
             goal_obs: dict | None = None) -> TaskResult:
    """One closed-loop episode from `task.state` in the bare benchmark `env`; scores with projected
    ground truth from the env's info. `record`: keep the `VideoPanels` GIF frames. tracker: None
    for predictor propagation, else a `vismpc.methods.video.tracking.Tracker` that re-localises the
    designated pixels from the real image before every plan (retrying), given the goal image
    `goal_obs` (an observation, e.g. `{"rgb": {camera: [h,w,3] uint8}}`) or else `task.goal_state`'s."""
    controller = make_controller(world, settings, task.weights, ActionSpec.from_space(env.action_space),
                                 world.device)
    world.set_designated(task.designated)
    goals = world.to_model(task.goals).to(world.device)
    panels = VideoPanels(world, task.goals, getattr(tracker, "panels", None)) if record else None
    if tracker is None:
        belief, goal_fn = DesignatedPixelPropagation(world), None
    else:
        if goal_obs is None and task.goal_state is not None:
            env.set_state(task.goal_state)
            goal_obs = current_observation(env)
        belief = Relocalisation(world, tracker, controller.cost, task.designated, task.goals, task.weights, goal_obs)
        goal_fn = belief.goal
    hooks = [belief, *([panels] if panels else []), *hooks]
    plans = PAPER_PLANS if settings.plans is None else settings.plans
    runner_env = ResetToState(env)
    world.action_map = None
    if settings.run_reflex:
        runner_env = ReflexActions(runner_env)
        world.action_map = runner_env.reflex.plan
    episode = run_episode(runner_env, controller, goals, plans * settings.repeat, repeat=settings.repeat,
                          options={"state": task.state}, hooks=hooks, goal_fn=goal_fn)
    start = np.linalg.norm(task.tracked_pixels(env, episode.initial_info["object_points"]) - task.goals, axis=1)
    truth = task.tracked_pixels(env, episode.final_info["object_points"])
    final = np.linalg.norm(truth - task.goals, axis=1)
    belief_now = world.designated_mean().numpy() if tracker is None else belief.final
    tracking = np.linalg.norm(belief_now - truth, axis=1)
    result = TaskResult(start.tolist(), final.tolist(), episode.plan_times_s.tolist(), tracking.tolist(),
                        np.stack(panels.frames) if panels else None, np.asarray(belief_now).tolist())
    if task.goal_point is None:
        return result
    return gripper_outcome(result, task, episode.initial_info, [s.info for s in episode.steps])


def gripper_outcome(result: TaskResult, task: Task, initial_info: dict, infos: Sequence[dict]) -> TaskResult:
    """`result` with a gripper task's ground-truth scores from the env infos of the episode's steps:
    object 0's centre to `task.goal_point` (cm), its height gained (cm), whether it was ever lifted
    while held, the first step it had moved 1 cm."""
    k = task.objects[0]
    centre, first = (np.asarray(i["object_pose"])[k, :3] for i in (infos[-1], initial_info))
    lifted = any(bool(i["object_lifted"][k]) for i in infos if "object_lifted" in i)
    moved = next((t + 1 for t, i in enumerate(infos)
                  if np.linalg.norm(np.asarray(i["object_pose"])[k, :3] - first) >= 0.01), None)
    return replace(result, final_dist_cm=float(100 * np.linalg.norm(centre - task.goal_point)), grasped=lifted,
                   lift_cm=float(100 * (centre[2] - first[2])), moved_at_step=moved)


def run_scripted_task(env: TabletopPushEnv, task: Task, steps: int, record: bool = False) -> TaskResult:
    """A gripper task done by `ScriptedPickPlace` from the simulator's true state in `steps` real
    steps (the planners' budget): whether the task can be done in that time, the upper bound of the
    gripper benchmark. `record`: GIF frames, the views side by side `[T+1,h,V*w,3]`."""
    _, observations, infos = scripted_episode(env, task, steps)
    frames = np.stack([np.concatenate(list(o["rgb"].values()), axis=1) for o in observations]) if record else None
    start = np.linalg.norm(task.tracked_pixels(env, infos[0]["object_points"]) - task.goals, axis=1)
    final = np.linalg.norm(task.tracked_pixels(env, infos[-1]["object_points"]) - task.goals, axis=1)
    result = TaskResult(start.tolist(), final.tolist(), [], [0.0] * len(final), frames)
    return gripper_outcome(result, task, infos[0], infos[1:])


def nearest_objects(env: TabletopPushEnv, task: Task) -> list[int]:
    """For ground-truth scoring of clicked pixels: the object whose projected point is nearest each."""
    pix = object_pixels(env)
    return [int(np.argmin(np.linalg.norm(pix - d, axis=1))) for d in task.designated]


# ---- benchmark suites -------------------------------------------------------------------------
SAMPLERS = {"pushing": sample_pushing_task, "pushing_short": partial(sample_pushing_task, distance="short"),
            "multi": sample_multi_task,
            # VF Table 3 (retrying): short 15 cm and long 30 cm pushes given by a goal image, and the
            # appendix's threshold curve: paper-distance pushes with up to 120 real steps
            "push_15cm": partial(sample_pushing_task, distance="15cm", goal_image=True),
            "push_30cm": partial(sample_pushing_task, distance="30cm", goal_image=True),
            "curve": partial(sample_pushing_task, distance="paper", goal_image=True),
            **GRASP_SAMPLERS}  # the gripper scene's (SCENES)
# the gripper scene's suites (VF §8.2.2, `vismpc.evaluate.grasp_tasks`): object relocation, 3-D lifts
SCENES = {kind: "grasp" for kind in GRASP_SAMPLERS}  # relocate, lift and their gripper-near forms
# MPC steps when settings.plans is None (each executes `repeat` = 3 real steps)
SUITE_PLANS = {"pushing": PAPER_PLANS, "pushing_short": 10, "multi": 10, "push_15cm": 12, "push_30cm": 20,
               "curve": 40,
               **{kind: 10 for kind in GRASP_SAMPLERS}}  # gripper: 30 real steps, the training episodes' length
# (the scripted upper bound, `run_scripted_task`, lifts 10 of 10 in 30 steps and 2 of 10 in 18)


def sampler(kind: str):
    """The task sampler `(env, seed) -> Task` of suite `kind`."""
    if kind not in SAMPLERS:
        raise ConfigError(f"unknown suite {kind!r}: {', '.join(SAMPLERS)}")
    return SAMPLERS[kind]


def suite_seed(seed: int, index: int) -> int:
    """The scene seed of configuration `index` of a suite run with `seed`."""
    return TEST_SEED_OFFSET + 1000 * seed + index


class SuiteRunner:
    """One worker's share of the suites: the benchmark env and a world model per checkpoint, built
    once; `runner((kind, checkpoint, settings, seed, index, record))` runs configuration `index` of
    suite `kind` run with `seed` (see `run_suite`)."""

    def __init__(self, device: str = "cpu") -> None:
        self.device, self.worlds, self.registrations, self.envs = device, {}, {}, {}

    def __call__(self, job: tuple[str, str, PlanSettings, int, int, bool], hooks: Sequence[Hook] = ()) -> TaskResult:
        """Runs the job's episode (`hooks`: more `run_episode` hooks, e.g. a `StoreRecorder`)."""
        kind, checkpoint, settings, seed, index, record = job
        key = (str(checkpoint), settings.repeat, settings.precision, settings.compile)
        if key not in self.worlds:
            self.worlds[key] = load_world(checkpoint, settings, self.device)
        torch.manual_seed(settings.seed)
        scene = SCENES.get(kind, ENV_NAME)
        if scene not in self.envs:
            self.envs[scene] = make_benchmark_env() if scene == ENV_NAME else make_env(scene)
        env = self.envs[scene]
        task = sampler(kind)(env, suite_seed(seed, index))
        world = self.worlds[key]
        tracker = make_tracker(settings, task, env, world.config.camera, self.device, self.registrations)
        return run_task(env, task, world, settings, record=record, hooks=hooks, tracker=tracker)


def make_tracker(settings: PlanSettings, task: Task, env: TabletopPushEnv, camera: str, device="cpu",
                 loaded: dict | None = None) -> Tracker | None:
    """The `settings.tracker` for one task in `env` (None: predictor propagation); `loaded` caches
    registration networks by path between tasks."""
    name = settings.tracker
    if name == "propagation":
        return None
    if name == "registration":
        if settings.registration is None:
            raise ConfigError("tracker 'registration' needs a registration checkpoint (settings.registration)")
        loaded = {} if loaded is None else loaded
        if settings.registration not in loaded:
            from vismpc.methods.video.registration import Registration

            loaded[settings.registration] = Registration.load(settings.registration, device)
        return RegistrationTracker(loaded[settings.registration], camera)
    if name == "mil":
        return MILTracker(camera)
    if name == "oracle":
        return OracleTracker(lambda info: task.tracked_pixels(env, info["object_points"]))
    raise ConfigError(f"unknown tracker {name!r}: choose one of {', '.join(TRACKERS)}")


def suite_jobs(kind: str, checkpoint: str | Path, n: int, settings: PlanSettings, seed: int = 0,
               gif: bool = False) -> list[tuple]:
    """The `SuiteRunner` jobs of `n` configurations of suite `kind` (`gif`: record the first)."""
    sampler(kind)  # fails on an unknown suite
    if settings.plans is None:
        settings = replace(settings, plans=SUITE_PLANS[kind])
    return [(kind, str(checkpoint), settings, seed, i, gif and i == 0) for i in range(n)]


def job_key(job: tuple, device: str = "cpu") -> str:
    """A `suite_jobs` job as a cache key: suite, the checkpoint's weights (SHA-256 from its meta.json,
    so a retrained model never reuses results), planner settings with the precision the rollouts
    really use on `device` ('auto' resolved: bf16 and fp32 plans differ, so a cache filled on a CPU
    without native bf16 is not extended by one with it), suite seed and configuration index."""
    kind, checkpoint, settings, seed, index, _ = job
    weights = [_weights_digest(checkpoint)]
    if settings.tracker == "registration" and settings.registration is not None:
        weights.append(_weights_digest(settings.registration))
    fields = {k: v for k, v in asdict(settings).items() if k not in _LATER_DEFAULTS or v != _LATER_DEFAULTS[k]}
    fields["precision"] = resolve_precision(settings.precision, resolve_device(device))
    return json.dumps([kind, *weights, fields, seed, index], sort_keys=True)



def add_cost_option(parser) -> None:
    """`--cost` of the closed-loop benchmarks (an argparse parser): PlanSettings.cost, part of the cache keys."""
    parser.add_argument("--cost", choices=PIXEL_COSTS, default="expected", help="designated-pixel cost: expected "
                        "(eq. 5, summed over the plan's steps: the paper's), goal_point (eq. 6) or expected_final "
                        "(eq. 5 at the last predicted step only: judges a plan by where it leaves the object, not "
                        "how soon the object moves)")


def add_precision_option(parser) -> None:
    """`--precision` of the closed-loop benchmarks (an argparse parser): part of their cache keys as
    resolved (`job_key`), so a cache written in fp32 is extended on a CPU with native bf16 only with
    `--precision fp32`."""
    parser.add_argument("--precision", choices=PRECISIONS, default="auto", help="the model rollouts' precision "
                        "(auto: bf16 where the CPU has it natively, else fp32); cached results are keyed on it as "
                        "resolved, and the committed caches are fp32: pass fp32 to extend or rebuild them on a CPU "
                        "with native bf16")

# settings added after caches were written: at their defaults they leave the key as it was
_LATER_DEFAULTS = {"tracker": "propagation", "registration": None, "compile": False, "planner": "cem",
                   "run_reflex": False}


def _weights_digest(checkpoint) -> str:
    weights = load_checkpoint_meta(checkpoint).get("files_sha256", {}).get("model.safetensors")
    if weights is None:
        raise ConfigError(f"{checkpoint}: meta.json has no weights hash; cannot key cached results on it")
    return weights


class JobCache:
    """Finished configurations of a long benchmark run, one JSON line each (key, `TaskResult` without
    frames), appended and fsynced as each finishes, so a stopped run resumes where it was. A torn
    last line (killed mid-write) is cut off; lines of other keys are kept."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.results: dict[str, TaskResult] = {}
        lines = self.path.read_text().splitlines() if self.path.is_file() else []
        for n, line in enumerate(lines, 1):
            try:
                row = json.loads(line)
                self.results[row["key"]] = TaskResult(**row["result"])
            except (json.JSONDecodeError, KeyError, TypeError) as exc:
                if n < len(lines):
                    raise ConfigError(f"{self.path}:{n}: not a cached result ({exc}); "
                                      f"move the file away to start afresh") from exc
                with self.path.open("r+") as f:  # the torn last line: cut it so appends stay whole lines
                    f.truncate(len("".join(x + "\n" for x in lines[:-1]).encode()))

    def add(self, key: str, result: TaskResult) -> None:
        row = {k: v for k, v in asdict(result).items() if k != "frames"}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as f:
            f.write(json.dumps({"key": key, "result": row}) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.results[key] = replace(result, frames=None)


def run_jobs(jobs: Sequence[tuple], device: str = "cpu", workers: int = 1, ray_address: str | None = None,
             progress: bool = True, cache: str | Path | None = None) -> list[TaskResult]:
    """Runs `suite_jobs` (of any suites and checkpoints) on `workers` Ray workers (1: in this process).
    cache: a `JobCache` file; configurations found there are not rerun (except those that record a
    GIF), each finished one is added."""
    store = JobCache(cache) if cache is not None else None
    keys = [job_key(j, device) for j in jobs] if store else [None] * len(jobs)
    todo = [i for i, (j, k) in enumerate(zip(jobs, keys, strict=True))
            if store is None or j[5] or k not in store.results]
    out: list[TaskResult | None] = [None if i in todo else store.results[keys[i]] for i in range(len(jobs))]
    it = parallel_imap(partial(SuiteRunner, device), [jobs[i] for i in todo], workers, ray_address,
                       progress="video configurations" if progress else None,
                       gpus_per_worker=gpu_share(device, workers), done=len(jobs) - len(todo))
    try:
        for i, result in zip(todo, it, strict=True):
            out[i] = result
            if store is not None:
                store.add(keys[i], result)
    finally:
        it.close()
    return out


def run_suite(kind: str, checkpoint: str | Path, n: int, settings: PlanSettings, seed: int = 0,
              device: str = "cpu", progress: bool = True, gif: str | Path | None = None, workers: int = 1,
              ray_address: str | None = None) -> dict:
    """Runs `n` configurations of 'pushing' or 'multi'; returns per-task and aggregate figures.
    `gif`: also writes the first configuration's episode there (`VideoPanels`). Configuration i's
    scene seed derives from (`seed`, i); every planner is seeded with `settings.seed`."""
    jobs = suite_jobs(kind, checkpoint, n, settings, seed, gif is not None)
    results = run_jobs(jobs, device, workers, ray_address, progress)
    if gif is not None:
        write_gif(gif, results[0].frames, fps=4)
    return summarize_suite(kind, results)


def summarize_suite(kind: str, results: Sequence[TaskResult]) -> dict:
    """Per-task and aggregate figures of one suite's results."""
    imp = np.array([r.improvement_px for r in results])  # [n,P]
    final = np.array([r.final_dist_px for r in results])
    times = [t for r in results for t in r.plan_times_s]
    track = np.array([r.tracking_error_px for r in results])
    out = {"plan_time_s": mean_std(times),
           "tracking_error_px": [mean_std(track[:, p]) for p in range(track.shape[1])],
           "tasks": [{"start": r.start_dist_px, "final": r.final_dist_px, "tracking_error": r.tracking_error_px}
                     for r in results]}
    if kind.startswith("pushing"):
        out.update(start_dist_px=mean_std(np.array([r.start_dist_px for r in results])[:, 0]),
                   final_dist_px=mean_std(final[:, 0]), improvement_px=mean_std(imp[:, 0]))
    else:
        out.update(moved_improvement_px=mean_std(imp[:, 0]), stationary_improvement_px=mean_std(imp[:, 1]))
    return out
