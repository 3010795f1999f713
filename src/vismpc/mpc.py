"""MPC setup shared by every entry point (`vismpc plan`, the demo, the page, the suites, the
benchmarks): plan settings, a checkpoint -> world model through the method registry, a planner by
name through the planner registry, the controller, and one task's closed-loop episode.

    world = load_world("assets/demo/sna-angled", QUICK)              # registry: method_of -> world_model
    controller = make_controller(world, QUICK, weights, spec)        # planner registry: QUICK.planner
    result = run_pixel_task(env, task, world, QUICK)                 # one Visual Foresight episode

Two kinds of task, one runner (`vismpc.control.run_episode`) under both:
- pixel tasks (Visual Foresight, `run_pixel_task` -> `PixelTaskResult`): designated pixels pushed
  to goal pixels with a video model, scored by the projected ground truth (`vismpc.envs.visual_tasks`);
- pose tasks (Keypoints into the Future, `run_pose_task` -> `PoseTaskResult`): an object pushed to
  the pose of a goal image with a goal-conditioned world model, scored by its pose error.

Closed loop (VF §3, §6): the planner optimises K blocks of an action held `repeat` steps; after
each plan the first block is executed (`repeat` real steps, every observation joining the model's
context), the warm start is the plan shifted by one block, and the `DesignatedPixelPropagation`
hook moves the designated pixels by the model's prediction of the executed actions (or a `Tracker`
re-localises them before each plan: retrying).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vismpc.actions import ActionSpec
from vismpc.control import Cost, FrameRecorder, GoalConditionedWorldModel, Hook, MPCController, run_episode
from vismpc.costs import PixelDistanceCost, ReachingPixelCost
from vismpc.envs import TabletopPushEnv
from vismpc.envs.adapters import env_action_spec, find_pixel_env
from vismpc.envs.grasp_tasks import scripted_episode
from vismpc.envs.reflex import ReflexActions
from vismpc.envs.tasks import PushTask, pose_error
from vismpc.envs.visual_tasks import PAPER_PLANS, Task, object_pixels
from vismpc.envs.wrappers import GroundTruthPoints, ResetToState, current_observation
from vismpc.errors import ConfigError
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
from vismpc.planning import get_planner
from vismpc.registry import method_of

BUDGET_FIELDS = ("population", "elites", "iterations")  # PlanSettings fields given to planners that have them
KEYPOINT_STEPS = 30  # real MPC steps of a pose task (Keypoints into the Future §9.2: 30)
GOAL_IMAGE_PLANS = 10  # MPC steps towards goal images (VF §8.3.1)
REACH_OFFSET_PX = 6.0  # the reach term's pushing spot behind the object, pixels of the 64x64 image (~6 cm:
                       # an L-shape's footprint radius plus the pusher's)


@dataclass(frozen=True)
class PlanSettings:
    """Planning and episode settings. Defaults: Visual Foresight's CEM (200 samples, 10 elites,
    3 iterations, horizon 15 = 5 blocks x 3 steps); `QUICK` is the CPU-budget version and
    `KEYPOINT` the keypoint paper's MPPI (N=1000, M=3, H=10, one real step per action).

    The planner is `planner` (a name in `vismpc.planning.PLANNERS`) with horizon `blocks`;
    `population`, `elites` and `iterations` go to every planner whose config has a field of that
    name, and `planner_options` ((field, value) pairs: `--set planner.x=v`) override any field."""

    population: int = 200
    elites: int = 10
    iterations: int = 3
    blocks: int = 5
    repeat: int = 3
    plans: int | None = None   # MPC steps per episode (plans * repeat real steps); None: the task's (PAPER_PLANS)
    cost: str = "expected"     # expected (eq. 5) | goal_point (eq. 6) | expected_final (eq. 5, last step only)
    seed: int = 0
    precision: str = "auto"    # model rollouts: auto (bf16 where native) | fp32 | bf16
    tracker: str = "propagation"  # how designated pixels are found before each plan (vismpc.methods.video.tracking)
    registration: str | None = None  # the registration checkpoint (tracker 'registration')
    compile: bool = False      # torch.compile the model's core (VideoWorldModel): faster, equal to 1e-5
    planner: str = "cem"       # a registered planner: cem | mppi | random | gradient | uniform (random actions) | ...
    run_reflex: bool = False   # gripper: the robot keeps the grasp reflex and the rollouts apply it (envs.reflex)
    planner_options: tuple[tuple[str, Any], ...] = ()  # the planner config's fields, e.g. (("init_std", 0.3),)
    reach: float = 0.0         # weight of the reach term (ours: `vismpc.costs.reach_cost`, the model's predicted
                               # pusher drawn behind the object); 0: the paper's cost alone

    def with_planner(self, name: str | None, options: dict | None = None) -> PlanSettings:
        """These settings with planner `name` (None: unchanged) and its config `options`; fails
        with one line on an unknown planner or field."""
        settings = replace(self, planner=name or self.planner,
                           planner_options=tuple(sorted({**dict(self.planner_options), **(options or {})}.items())))
        planner_config(settings)  # validates the name and the fields now, before any work
        return settings


QUICK = PlanSettings(population=64, elites=6, iterations=2, blocks=5, repeat=3)
# ours (issue 41): iCEM, 100 -> 80 -> 64 samples (0.41x the paper's CEM rollouts), with the reach term; the
# default of `vismpc plan` and the page in the pusher scene, where it beat the paper's CEM on the anywhere suite
# (touched 1.00 / 0.50, halved 0.45 / 0.30, success 0.30 / 0.15, n = 20: results/reach_push.md)
ANYWHERE = PlanSettings(planner="icem", population=100, reach=1.0)
KEYPOINT = PlanSettings(blocks=10, repeat=1, iterations=3, planner="mppi", plans=KEYPOINT_STEPS)


def plan_settings(checkpoint: str | Path, settings: PlanSettings | None = None, changes: dict | None = None,
                  seed: int = 0):
    """`(method, settings)` to plan with `checkpoint`: its method (`vismpc.registry.method_of`,
    which must be a world model) and `settings` (default: QUICK for video models, else KEYPOINT with
    the method's planner, seeded `seed`) with the PlanSettings fields `changes` (None values
    left as they are), planner and options validated; keypoint models take only the planner, its
    options, the step count and the precision."""
    method = method_of(checkpoint)
    if not method.plans:
        raise ConfigError(f"{checkpoint}: a {method.name} checkpoint is not a world model to plan with "
                          f"(give a dna/sna or keypoint model folder)")
    keypoints = method.family != "video"
    if settings is None:
        settings = QUICK if not keypoints else replace(KEYPOINT, planner=method.planner, seed=seed)
    changes = {k: v for k, v in (changes or {}).items() if v is not None and v is not False}
    unknown = sorted(set(changes) - set(PlanSettings.__dataclass_fields__))
    if unknown:
        raise ConfigError(f"unknown plan setting(s) {', '.join(unknown)}")
    video_only = sorted(set(changes) - {"planner", "planner_options", "plans", "precision"})
    if keypoints and video_only:
        raise ConfigError(f"{', '.join(video_only)}: Visual Foresight settings, not for a keypoint model (its cost "
                          f"is the latent L2)")
    if changes.get("reach", 0) < 0:
        raise ConfigError(f"the reach weight must be >= 0, got {changes['reach']}")
    if "cost" in changes and changes["cost"] not in PIXEL_COSTS:
        raise ConfigError(f"unknown cost {changes['cost']!r}: choose from {', '.join(PIXEL_COSTS)}")
    planner, options = changes.pop("planner", None), changes.pop("planner_options", None)
    return method, replace(settings, **changes).with_planner(planner, options)


def planner_config(settings: PlanSettings):
    """The config of `settings.planner`: its defaults, horizon `blocks`, the budget fields it has
    (BUDGET_FIELDS), then `planner_options`."""
    entry = get_planner(settings.planner)
    budget = {k: getattr(settings, k) for k in BUDGET_FIELDS if k in entry.fields()}
    return entry.config({"horizon": settings.blocks, **budget, **dict(settings.planner_options)})


def make_controller(world, settings: PlanSettings, spec: ActionSpec, cost: Cost, device="cpu",
                    context: int | None = None) -> MPCController:
    """The MPC controller: `world` and `cost`, the planner `settings.planner` over actions `spec`
    (the env's) seeded with `settings.seed`, warm-started as its registration says (§6);
    `context`: observations the model sees (default: the world model's)."""
    entry = get_planner(settings.planner)
    planner = entry.cls(spec, planner_config(settings), device=device, seed=settings.seed)
    context = context or getattr(world, "context", None) or world.config.context
    return MPCController(world, cost, planner, context=context, warm_start=entry.warm_start)


def load_world(checkpoint: str | Path, settings: PlanSettings, device: str = "cpu", env=None):
    """The world model of any registered method's checkpoint folder (`vismpc.registry.method_of`)
    for `env` (video models: each planned action held `settings.repeat` steps; 64x64 images unless
    `env` is a vismpc scene of another size)."""
    method = method_of(checkpoint)
    if not method.plans:
        raise ConfigError(f"{checkpoint}: a {method.name} checkpoint is not a world model to plan with "
                          f"(give a dna/sna or keypoint model folder)")
    options = {"repeat": settings.repeat, "compile": settings.compile} if method.family == "video" else {}
    return method.world_model(checkpoint, env, device, settings.precision, **options)


PIXEL_COSTS = ("expected", "goal_point", "expected_final")


def pixel_cost(name: str, weights) -> PixelDistanceCost:
    """The designated-pixel cost `name` (PIXEL_COSTS; PlanSettings.cost) with per-pixel `weights`."""
    if name not in PIXEL_COSTS:
        raise ConfigError(f"unknown pixel cost {name!r}: choose from {', '.join(PIXEL_COSTS)}")
    return PixelDistanceCost(weights=list(weights), kind=name.removesuffix("_final"),
                             final_only=name.endswith("_final"))


@dataclass
class ProjectedRobot:
    """`pred -> [B,H,2]`: the model's predicted pusher x-y (`pred.robot[..., index:index+2]`, m, kept
    in the workspace) at the pusher's top height, projected through the scene's camera `K [3,3]`,
    `world_from_camera [4,4]` into (row, col) of the model's image (`scale`: model / observation size)."""

    K: torch.Tensor
    world_from_camera: torch.Tensor
    height: float
    workspace: float
    scale: torch.Tensor
    index: int = 0             # where the x-y starts in the robot state (an external env's end effector)

    def __call__(self, pred) -> torch.Tensor:
        from vismpc.ops import project_points

        xy = pred.robot[..., self.index:self.index + 2].float().clamp(-self.workspace, self.workspace)  # [B,H,2]
        pts = torch.cat([xy, torch.full_like(xy[..., :1], self.height)], -1)
        pix, _ = project_points(pts.reshape(1, -1, 3), self.K[None], self.world_from_camera[None])
        return (pix.reshape(*xy.shape[:-1], 2) + 0.5) * self.scale.to(pix) - 0.5


def projected_robot(env: TabletopPushEnv, world: VideoWorldModel) -> ProjectedRobot:
    """The pusher scene's `ProjectedRobot` for the world model's camera."""
    from vismpc.envs.tabletop import PUSHER_HALF_HEIGHT

    if not isinstance(getattr(env, "unwrapped", env), TabletopPushEnv):
        raise ConfigError("the reach term needs a vismpc scene (its camera and the pusher's predicted position); "
                          "this env is not one")
    env = env.unwrapped
    if env.gripper:
        raise ConfigError("the reach term is built for the pusher scenes (the gripper's robot state differs)")
    cam = env.camera_params()[env.camera_names.index(world.config.camera)]
    height = float(env.data.body("pusher").xpos[2]) + PUSHER_HALF_HEIGHT
    return ProjectedRobot(torch.tensor(cam["K"], dtype=torch.float32),
                          torch.tensor(cam["world_from_camera"], dtype=torch.float32), height,
                          float(env.config.workspace),
                          torch.tensor([m / o for m, o in zip(world.size, world.obs_size, strict=True)]))


def reach_pixel_cost(world: VideoWorldModel, settings: PlanSettings, weights, env: TabletopPushEnv):
    """Eq. 5 (or `settings.cost`) with per-pixel `weights` plus `settings.reach` x the reach term
    (`vismpc.costs.reach_cost`): the model's predicted pusher, projected into the image
    (`ProjectedRobot`), towards `REACH_OFFSET_PX` behind the designated pixels that still have a way
    to go (`reach_cost`)."""
    cost = pixel_cost(settings.cost, weights)
    return ReachingPixelCost(cost.weights, cost.kind, final_only=cost.final_only, reach=settings.reach,
                             robot=projected_robot(env, world),
                             offset=REACH_OFFSET_PX * world.size[1] / world.obs_size[1])


def pixel_controller(world, settings: PlanSettings, weights, spec: ActionSpec, device="cpu",
                     cost=None) -> MPCController:
    """`make_controller` with the designated pixels' cost (`settings.cost`, `weights`) unless
    `cost` is given (e.g. a goal classifier's)."""
    return make_controller(world, settings, spec, cost or pixel_cost(settings.cost, weights), device)


# ---- pixel tasks (Visual Foresight) ---------------------------------------------------------------
@dataclass
class PixelTaskResult:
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
    stopped: bool = False               # a hook stopped the episode early (Ctrl-C, the page's stop button)
    moved_cm: float | None = None       # the farthest object objects[0]'s x-y got from its start (None: not measured)
    rollouts: list[int] | None = None   # model rollouts the planner scored for each MPC step (None: not measured)

    @property
    def improvement_px(self) -> list[float]:
        return [s - f for s, f in zip(self.start_dist_px, self.final_dist_px, strict=True)]


def run_pixel_task(env: TabletopPushEnv, task: Task, world: VideoWorldModel, settings: PlanSettings,
                   record: bool = False, hooks: Sequence[Hook] = (), tracker: Tracker | None = None,
                   goal_obs: dict | None = None) -> PixelTaskResult:
    """One closed-loop episode from `task.state` in the bare benchmark `env`; scores with projected
    ground truth from the env's info. `record`: keep the `VideoPanels` GIF frames. tracker: None
    for predictor propagation, else a `vismpc.methods.video.tracking.Tracker` that re-localises the
    designated pixels from the real image before every plan (retrying), given the goal image
    `goal_obs` (an observation, e.g. `{"rgb": {camera: [h,w,3] uint8}}`) or else `task.goal_state`'s."""
    spec = ActionSpec.from_space(env.action_space)
    cost = reach_pixel_cost(world, settings, task.weights, env) if settings.reach > 0 else None
    controller = pixel_controller(world, settings, task.weights, spec, world.device, cost)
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
    k = task.objects[0]
    first = np.asarray(episode.initial_info["object_pose"])[k, :2]
    moved = max((np.linalg.norm(np.asarray(s.info["object_pose"])[k, :2] - first) for s in episode.steps), default=0.0)
    result = PixelTaskResult(start.tolist(), final.tolist(), episode.plan_times_s.tolist(), tracking.tolist(),
                             np.stack(panels.frames) if panels and panels.frames else None,
                             np.asarray(belief_now).tolist(), stopped=episode.stopped, moved_cm=float(100 * moved),
                             rollouts=[r.rollouts for r in episode.plans])
    if task.goal_point is None:
        return result
    return gripper_outcome(result, task, episode.initial_info, [s.info for s in episode.steps])


def env_world(checkpoint: str | Path, settings: PlanSettings, env, device: str = "cpu", seed: int = 0
              ) -> VideoWorldModel:
    """A video checkpoint's world model for an external env with image observations (a `PixelEnv`,
    reset with `seed` here if it never was): its camera one of the env's, pixels in that camera's
    stored image size."""
    pixel = find_pixel_env(env)
    if pixel is None:
        raise ConfigError("an external env needs image observations in vismpc's schema: wrap it in "
                          "vismpc.envs.adapters.PixelEnv")
    if pixel.sizes is None:
        env.reset(seed=seed)  # the sizes of its images come from its first observation
    world = load_world(checkpoint, settings, device)
    camera = world.config.camera
    if camera not in pixel.sizes:
        raise ConfigError(f"the model sees camera {camera!r}; the env has {', '.join(pixel.sizes)}")
    world.obs_size = tuple(pixel.sizes[camera])
    return world


def check_env_pixels(world: VideoWorldModel, designated, goals) -> np.ndarray:
    """The goal pixels as `[P,2]` floats, after checking them against the designated pixels `[P,2]`
    (unless a function) and the model camera's image (`world.obs_size`); one line if wrong."""
    goals = np.asarray(goals, float).reshape(-1, 2)
    h, w = world.obs_size
    if not callable(designated) and np.asarray(designated).shape != goals.shape:
        raise ConfigError(f"give one goal pixel per designated pixel, got {np.shape(designated)} and {goals.shape}")
    if any(not (0 <= r < h and 0 <= c < w) for r, c in goals):
        raise ConfigError(f"goal pixels must lie in the {h}x{w} image as row,col, got {goals.tolist()}")
    return goals


ENV_TRACKERS = ("propagation", "registration", "mil")  # the trackers an external env can use (no simulator truth)


def run_env_pixel_task(env, world: VideoWorldModel, designated, goals, settings: PlanSettings, weights=None,
                       hooks: Sequence[Hook] = (), seed: int | None = None, options: dict | None = None,
                       robot: tuple | None = None, loaded: dict | None = None):
    """One Visual Foresight episode in an external env (`env_world`'s `world`): after
    `env.reset(seed, options)` the designated pixels `[P,2]` are pushed towards `goals [P,2]` (row,
    col in the model camera's image) for `settings.plans` MPC steps (default PAPER_PLANS) of
    `settings.repeat` real steps. `settings.tracker` finds the designated pixels before each plan:
    'propagation' (the model's own prediction; `designated` may be `(obs, info) -> [P,2]`),
    'registration' (retrying, §4.2: the network `settings.registration`, trained on the env's data,
    registers the real image to the start image; an external task has no goal image) or 'mil'.
    `settings.reach > 0` adds the reach term and needs `robot`, the env's `(robot, offset)`: `robot`
    maps the model's prediction to the predicted robot's pixels `[B,H,2]` of the model's image (e.g.
    a `ProjectedRobot`), `offset` the pushing spot's distance behind the designated pixels (model px);
    a robot-pixel hook gives both (`robot_pixel_hook`). `loaded`: registration networks by path, kept
    between tasks. Returns the `EpisodeRecord` and where the tracker (or propagation) believes the
    designated pixels are at the end, `[P,2]` image px."""
    check_env_settings(settings, robot is not None)
    goals = np.asarray(goals, float).reshape(-1, 2)
    weights = (1.0,) * len(goals) if weights is None else tuple(weights)
    cost = pixel_cost(settings.cost, weights)
    if settings.reach > 0:
        projected, offset = robot
        cost = ReachingPixelCost(cost.weights, cost.kind, final_only=cost.final_only, reach=settings.reach,
                                 robot=projected, offset=offset)
    controller = make_controller(world, settings, env_action_spec(env), cost, world.device)
    tracker = make_tracker(settings, None, env, world.config.camera, world.device, loaded)
    goal_fn = None
    if tracker is None:
        belief = DesignatedPixelPropagation(world, designated)
    else:
        if callable(designated):
            raise ConfigError(f"tracker {settings.tracker!r} re-finds given pixels: give the designated pixels as "
                              f"[P,2] (row, col)")
        belief = Relocalisation(world, tracker, controller.cost, designated, goals, weights)
        goal_fn = belief.goal
    plans = PAPER_PLANS if settings.plans is None else settings.plans
    episode = run_episode(env, controller, world.to_model(goals).to(world.device), plans * settings.repeat,
                          repeat=settings.repeat, hooks=[belief, *hooks], seed=seed, options=options, goal_fn=goal_fn)
    return episode, world.designated_mean().numpy() if tracker is None else belief.final


def check_env_settings(settings: PlanSettings, robot: bool) -> None:
    """One line, before any episode, where `settings` cannot run on an external env (`robot`: a
    robot pixel, or its hook, is given)."""
    if settings.tracker not in ENV_TRACKERS:
        raise ConfigError(f"tracker {settings.tracker!r} on an external env: choose one of {', '.join(ENV_TRACKERS)} "
                          f"(oracle is the truth of vismpc's own scenes)")
    if settings.tracker == "registration" and not settings.registration:
        raise ConfigError("tracker 'registration' needs a registration network trained on the env's data "
                          "(`vismpc train registration`, --registration)")
    if settings.reach > 0 and not robot:
        raise ConfigError("the reach term on an external env needs where the robot is in the image: give a "
                          "robot-pixel hook (--robot-pixel module:function), or --reach 0")


def robot_pixel_hook(name: str, env, world: VideoWorldModel) -> tuple:
    """The robot-pixel hook `module:function` for the reach term on an external env, called as
    `hook(env, world) -> (robot, offset)` (see `run_env_pixel_task`; `vismpc.mpc.ProjectedRobot`
    projects a predicted end-effector x-y through a camera); one line naming the hook if its answer
    is not that."""
    from vismpc.envs.ground_truth import load_hook

    try:
        answer = load_hook(name, "robot pixel")(env, world)
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"robot pixel hook {name} raised {type(exc).__name__}: {exc}") from exc
    if not (isinstance(answer, tuple) and len(answer) == 2 and callable(answer[0])):
        raise ConfigError(f"robot pixel hook {name} must return (robot, offset): a function of the model's "
                          f"prediction to pixels [B,H,2] and the pushing spot's offset (px)")
    offset = float(answer[1])
    if not np.isfinite(offset) or offset < 0:
        raise ConfigError(f"robot pixel hook {name}: the offset must be a finite number >= 0, got {answer[1]!r}")
    return answer[0], offset


def gripper_outcome(result: PixelTaskResult, task: Task, initial_info: dict, infos: Sequence[dict]) -> PixelTaskResult:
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


def run_scripted_task(env: TabletopPushEnv, task: Task, steps: int, record: bool = False) -> PixelTaskResult:
    """A gripper task done by `ScriptedPickPlace` from the simulator's true state in `steps` real
    steps (the planners' budget): whether the task can be done in that time, the upper bound of the
    gripper benchmark. `record`: GIF frames, the views side by side `[T+1,h,V*w,3]`."""
    _, observations, infos = scripted_episode(env, task, steps)
    frames = np.stack([np.concatenate(list(o["rgb"].values()), axis=1) for o in observations]) if record else None
    start = np.linalg.norm(task.tracked_pixels(env, infos[0]["object_points"]) - task.goals, axis=1)
    final = np.linalg.norm(task.tracked_pixels(env, infos[-1]["object_points"]) - task.goals, axis=1)
    result = PixelTaskResult(start.tolist(), final.tolist(), [], [0.0] * len(final), frames)
    return gripper_outcome(result, task, infos[0], infos[1:])


def nearest_objects(env: TabletopPushEnv, task: Task) -> list[int]:
    """For ground-truth scoring of clicked pixels: the object whose projected point is nearest each."""
    pix = object_pixels(env)
    return [int(np.argmin(np.linalg.norm(pix - d, axis=1))) for d in task.designated]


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


def run_goal_images_task(world: VideoWorldModel, scorers, settings: PlanSettings, env, state=None, seed: int = 0,
                         hooks: Sequence[Hook] = (), goal_images=None) -> dict:
    """Visual Foresight towards goals given by example images (§5.4, §8.3.1): the planner through
    `world` with the cost of `scorers` (goal scorers, one per task, done one after another: MPC on
    a task until its scorer says the real image shows success) for at most `settings.plans` MPC
    steps in all (default 10), in `env` at `state` (an EnvState) or else reset with `seed`. hooks:
    more runner hooks, or functions `(world, sequence) -> Hook` for hooks that need the loaded
    model or the task sequence (the page's live view). Returns the step at which each task was done
    (None: not reached), the per-step success probabilities, the episode record, the mean planning
    time and GIF frames (the camera image at every real step, beside the current task's
    `goal_images` when given: one uint8 `[K,h,w,3]` array per task)."""
    from vismpc.methods.classifier.sequence import GoalSequence, GoalSequenceCost, goal_images_frames
    from vismpc.viz import upscale

    world.set_designated(np.zeros((0, 2)))  # no designated pixels: the cost reads the predicted images only
    camera = world.config.camera
    controller = make_controller(world, settings, ActionSpec.from_space(env.action_space),
                                 GoalSequenceCost(list(scorers)), world.device)
    sequence = GoalSequence(scorers, camera)
    frames = FrameRecorder(lambda obs: np.asarray(obs["rgb"][camera]))
    extra = [h if isinstance(h, Hook) else h(world, sequence) for h in hooks]
    plans = GOAL_IMAGE_PLANS if settings.plans is None else settings.plans
    episode = run_episode(ResetToState(env), controller, None, plans * settings.repeat, repeat=settings.repeat,
                          hooks=[sequence, frames, *extra], seed=seed,
                          options=None if state is None else {"state": state}, goal_fn=sequence.goal)
    shots = upscale(np.stack(frames.frames), 3)
    if goal_images is not None:
        shots = goal_images_frames(shots, sequence.done_at, goal_images)
    return {"done_at": sequence.done_at, "probs": sequence.probs, "episode": episode, "frames": shots,
            "plan_time_s": float(np.mean(episode.plan_times_s)) if episode.plans else 0.0}


# ---- pose tasks (Keypoints into the Future) -------------------------------------------------------
@dataclass
class PoseTaskResult:
    """One pose task's outcome: errors (cm, deg) of the initial and final object pose to the goal,
    the error after every step `[T,2]`, mean planning time, optional first-camera frames
    `[T+1,h,w,3]` and optional annotated GIF frames (`KeypointOverlay`)."""

    seed: int
    init_error: tuple[float, float]
    final_error: tuple[float, float]
    step_errors: list[tuple[float, float]]
    plan_time_s: float
    frames: list[np.ndarray] = field(default_factory=list)
    overlay: np.ndarray | None = None
    stopped: bool = False  # a hook stopped the episode early (Ctrl-C, the page's stop button)

    def to_dict(self) -> dict:
        return {"seed": self.seed, "init_error": tuple(self.init_error), "final_error": tuple(self.final_error),
                "step_errors": [tuple(e) for e in self.step_errors], "plan_time_s": self.plan_time_s}

    @classmethod
    def from_dict(cls, d: dict) -> PoseTaskResult:
        """The inverse of `to_dict` (no frames, no overlay)."""
        return cls(d["seed"], tuple(d["init_error"]), tuple(d["final_error"]),
                   [tuple(e) for e in d["step_errors"]], d["plan_time_s"])


def wrap_env(env: TabletopPushEnv, ground_truth: bool = False):
    """The evaluation's view of a bare env: exact task starts (`ResetToState`) and, for GT-3D only,
    the simulator's object points in the observation (`GroundTruthPoints`)."""
    env = ResetToState(env)
    return GroundTruthPoints(env) if ground_truth else env


def run_pose_task(env, controller: MPCController, model: GoalConditionedWorldModel, task: PushTask, mpc_steps: int,
                  hooks: Sequence[Hook] = (), record_frames: bool = False, obj: int = 0) -> PoseTaskResult:
    """Encodes the goal from the goal state's observation, then runs MPC from the initial state for
    `mpc_steps` in `env` (a `wrap_env` env); errors of object `obj` from the env's info."""
    goal_obs, _ = env.reset(options={"state": task.goal_state})
    goal = model.encode_goal(goal_obs)
    camera = env.unwrapped.camera_names[0]
    frames = FrameRecorder(lambda obs: obs["rgb"][camera]) if record_frames else None
    record = run_episode(env, controller, goal, mpc_steps, options={"state": task.init_state},
                         hooks=[*hooks, *([frames] if frames else [])])
    errors = [pose_error(s.info["object_pose"][obj], task.goal_pose[obj]) for s in record.steps]
    final = errors[-1] if errors else task.displacement(obj)
    return PoseTaskResult(task.seed, task.displacement(obj), final, errors,
                          float(np.mean(record.plan_times_s)) if record.plans else 0.0,
                          frames.frames if frames else [], stopped=record.stopped)
