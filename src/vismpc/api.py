"""What users call from Python; the CLI and the page call it. Plan one task with any checkpoint
(`plan_checkpoint`: the method registry says which method trained it), and the two closed-loop demos. Each
runs one task's episode from `vismpc.mpc` with hooks that draw its GIF while the episode runs.

- `plan_checkpoint`: any registered world model's checkpoint -> the task its method plans (below).
- `plan_clicked_task`: push a clicked pixel to a clicked goal pixel with a DNA/SNA model.
- `plan_gripper_task`, `plan_in_env`, `plan_with_goal_images`: the gripper scene, any pixel env,
  goals given by example images.
- `plan_keypoint_task`: a keypoint model pushes the box to a goal image.
- `evaluate_env`: a video model's planner beside the baselines on an external env's tasks, scored
  by its ground truth (`vismpc evaluate --env gym:<id>`).
- `video_demo`, `keypoint_demo`: the demos, with the small models shipped in `assets/demo/`
  (trained by this project's benchmarks) or, when those are missing or `retrain` is set, small
  ones trained under the output folder and reused on the next run.

The planner is `settings.planner` (any name in `vismpc.planning.PLANNERS`); `progress` shows a
bar per MPC step; a `vismpc.control.StopFlag` among the hooks ends an episode early, and the GIF
and the summary of what ran are still written.
"""

from __future__ import annotations

from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from vismpc.control import Hook, PlanProgress, StopFlag
from vismpc.envs.visual_tasks import random_scene_images
from vismpc.errors import CheckpointError, ConfigError
from vismpc.image_input import check_image
from vismpc.mpc import (
    ANYWHERE,
    KEYPOINT_STEPS,
    QUICK,
    PlanSettings,
    check_env_settings,
    load_world,
    make_controller,
    plan_settings,
    run_goal_images_task,
)
from vismpc.registry import method_of
from vismpc.viz import upscale, write_gif

SHIPPED = Path(__file__).resolve().parents[2] / "assets" / "demo" / "top-down-sds"
SHIPPED_VIDEO = SHIPPED.parent / "sna-angled"  # the "cpu" preset SNA (32x32, 24/48) the video benchmark uses
SHIPPED_REGISTRATION = SHIPPED.parent / "registration-angled"  # the "cpu" preset registration network R
SHIPPED_CLASSIFIER = SHIPPED.parents[1] / "benchmark" / "goals" / "classifier"  # CAML, the goal benchmark's
DEMO_SEED = 5  # paper-distance pushing configuration 5: the first the shipped SNA halves (22.1 -> 4.5 px)


# ---- any checkpoint -----------------------------------------------------------------------------
def plan_checkpoint(checkpoint: str | Path, out_gif: str | Path, *, scene: str = "angled", env=None, seed: int = 5,
         start_pixels=(), goal_pixels=(), task: str = "relocate", tracker: str = "propagation",
         registration: str | Path | None = None, goal_image: np.ndarray | None = None, goal_images=None,
         classifier: str | Path | None = SHIPPED_CLASSIFIER, scorer: str = "caml", settings: PlanSettings | None = None,
         changes: dict | None = None, device: str = "auto", record: str | Path | None = None, hooks=(),
         progress: bool = False, recorded_env: bool = False, robot_pixel: str | None = None) -> dict:
    """Plans one task with `checkpoint`, whichever registered method trained it
    (`vismpc.registry.method_of`), with `settings` (default: the method's, `mpc.plan_settings`):

    - keypoint methods: keypoint task `seed` (`plan_keypoint_task`);
    - video models: with `goal_images` (one uint8 `[K,h,w,3]` array per task), towards them
      (`plan_with_goal_images`); in `scene` 'grasp', the gripper task `task` or the pixels per view
      (`plan_gripper_task`); in `env` (a `PixelEnv` of an external env), the pixels pushed there
      (`plan_in_env`); else in vismpc's benchmark scene of `seed`, the clicked pixels
      (`plan_clicked_task`, default 30,40 -> 24,44).

    Pixels are (row, col): `start_pixels` and `goal_pixels` one each, or one per view for 'grasp'.
    `env` may be a `GymEnvSpec` (made here; `recorded_env`: as the model's dataset was collected,
    `plan_env`, with `env`'s ground truth where it names one; `tracker` propagation, registration or
    mil; `robot_pixel`: the reach term's hook, `vismpc.mpc.robot_pixel_hook`). `changes`: PlanSettings fields to
    change (e.g. plans, cost, planner, planner_options; validated). Returns the task's figures, a one-line `summary` and
    `notes` (what was chosen for the user)."""
    pusher_scene = scene == "angled" and env is None and goal_images is None
    if settings is None and pusher_scene and method_of(checkpoint).family == "video":
        settings = ANYWHERE  # iCEM + reach: it beat the paper's CEM from wherever the scene puts the pusher
    method, settings = plan_settings(checkpoint, settings, changes, seed)
    keypoints = method.family != "video"
    common = {"device": device, "hooks": hooks, "progress": progress}
    if keypoints:
        if goal_images is not None or scene != "angled" or env is not None or start_pixels or tracker != "propagation":
            raise ConfigError(f"{checkpoint}: a {method.label} model plans keypoint task --seed towards its goal "
                              "image in the top-down scene (no pixels, --env, --goal-image(s) or --tracker)")
        return plan_keypoint_task(checkpoint, out_gif, seed, settings.plans or KEYPOINT_STEPS, settings=settings,
                                  record=record, **common)
    if scene == "grasp" and (goal_images is not None or goal_image is not None or tracker != "propagation"):
        raise ConfigError("the grasp scene plans with pixels per view and predictor propagation (no goal images, "
                          "goal image or tracker)")
    if goal_images is not None:
        negatives = random_scene_images(20, seed + 1) if scorer == "scratch" else None
        from vismpc.methods.classifier.sequence import goal_scorer

        scorers = [goal_scorer(scorer, images, classifier, negatives) for images in goal_images]
        return plan_with_goal_images(checkpoint, scorers, out_gif, seed, settings, goal_images=goal_images, **common)
    if scene == "grasp":
        pixels = (start_pixels, goal_pixels) if start_pixels or goal_pixels else None
        return plan_gripper_task(checkpoint, out_gif, seed, task, pixels, settings, record=record, **common)
    if len(start_pixels) > 1 or len(goal_pixels) > 1:
        raise ConfigError("give one start and one goal pixel (several only for the two views of the grasp scene)")
    if env is not None:
        if not start_pixels or not goal_pixels or goal_image is not None:
            raise ConfigError("an external env needs a start and a goal pixel (row,col in its camera image), no "
                              "goal image")
        settings = replace(settings, tracker=tracker,
                           registration=None if registration is None else str(registration))
        check_env_settings(settings, bool(robot_pixel))
        note = None
        if hasattr(env, "make"):  # a GymEnvSpec
            spec, note = plan_env(checkpoint, env, recorded_env)
            env = with_ground_truth(spec, env).make()
        try:
            out = plan_in_env(checkpoint, env, start_pixels, goal_pixels, out_gif, seed, settings, record=record,
                              robot_pixel=robot_pixel, **common)
        finally:
            env.close()
        return {**out, "notes": [note] if note else []}
    start, goal = (tuple(p[0]) if p else d for p, d in ((start_pixels, (30.0, 40.0)), (goal_pixels, (24.0, 44.0))))
    return plan_clicked_task(checkpoint, start, goal, out_gif, seed, settings, tracker=tracker,
                             registration=registration, goal_image=goal_image, record=record, **common)


def plan_env(checkpoint: str | Path, spec, recorded: bool = True):
    """The external env `spec` (a `GymEnvSpec`) to plan in with `checkpoint`: with `recorded`, the
    one its dataset was collected with (same env id; the dataset found by `checkpoint_dataset`, from
    any working directory), so `plan` runs the env as it was collected; returns (spec, a note saying
    so or None). A recorded dataset that is not found is a one-line error: its options are unknown."""
    from vismpc.checkpoint import checkpoint_dataset
    from vismpc.data.store import EpisodeStore
    from vismpc.envs.adapters import GymEnvSpec
    from vismpc.errors import DatasetError

    if not recorded:
        return spec, None
    try:
        dataset = checkpoint_dataset(checkpoint)
    except DatasetError as exc:
        raise ConfigError(f"{exc}: the env options it was collected with are unknown; give them (--env-kwargs "
                          f"'{{}}' for none) or run from where it was trained") from exc
    found = EpisodeStore.open(dataset).attrs.get("gym") if dataset is not None else None
    if not found or found.get("id") != spec.id:
        return spec, None
    found = GymEnvSpec.from_dict(found)
    return found, f"{found.name}: the options the model's dataset was collected with ({found.to_dict()})"


def with_ground_truth(spec, given):
    """`spec` (e.g. the recorded one) with the ground truth of `given` (a `GymEnvSpec`) where it
    names one (`--ground-truth` or `--ground-truth-bodies`), else as it is."""
    if not (given.ground_truth or given.ground_truth_bodies):
        return spec
    return replace(spec, ground_truth=given.ground_truth, ground_truth_bodies=given.ground_truth_bodies)


def evaluate_env(checkpoint: str | Path, spec, out: str | Path, *, sampler: str | None = None, start_pixels=(),
                 goal_pixels=(), tasks: int = 10, seed: int = 0, changes: dict | None = None,
                 success_px: float | None = None, workers: int = 1, ray_address: str | None = None,
                 device: str = "auto", recorded_env: bool = False, robot_pixel: str | None = None) -> dict:
    """`vismpc evaluate --env gym:<id>`: the video `checkpoint`'s planner and the random,
    collection_policy and hold baselines in closed loop on the same tasks of the external env
    `spec` (a `GymEnvSpec` with a ground-truth hook; `recorded_env`: as the model's dataset was
    collected, its ground truth replaced by `spec`'s where given), scored from ground truth
    (`vismpc.evaluate.external`). Tasks: `tasks` from the sampler hook `module:function` (seeds
    `seed`..), or the (row, col) pixel pairs in the scene of `seed`. `changes`: PlanSettings fields
    (e.g. plans, planner, planner_options); `success_px`: the success distance where the env reports
    no success (default: a tenth of the image's shorter side); `robot_pixel`: the reach term's hook
    (`vismpc.mpc.robot_pixel_hook`). Writes `<out>.json` and `<out>.md`;
    returns the report with `notes` and the paths written (`written`)."""
    from vismpc.evaluate.external import (
        SUCCESS_FRACTION,
        ExternalSuite,
        make_tasks,
        run_external_suite,
        write_external_report,
    )

    method, settings = plan_settings(checkpoint, None, {"seed": seed, **(changes or {})}, seed)
    if method.family != "video":
        raise ConfigError(f"{checkpoint}: a {method.label} model; evaluate --env gym:<id> pushes designated pixels "
                          f"with a video model (dna, sna)")
    if success_px is not None and not success_px > 0:
        raise ConfigError(f"--success-px must be > 0, got {success_px}")
    check_env_settings(settings, bool(robot_pixel))
    if robot_pixel:
        from vismpc.envs.ground_truth import load_hook

        load_hook(robot_pixel, "robot pixel")  # importable, before any episode
    env, note = plan_env(checkpoint, spec, recorded_env)
    env = with_ground_truth(env, spec)
    task_list, (h, w) = make_tasks(env, sampler, start_pixels, goal_pixels, tasks, seed)
    suite = ExternalSuite(env, str(checkpoint), method.name, settings, tuple(task_list),
                          success_px if success_px is not None else round(SUCCESS_FRACTION * min(h, w), 2),
                          device=device, workers=workers, ray_address=ray_address, robot_pixel=robot_pixel)
    result = run_external_suite(suite)
    written = write_external_report(result, out)
    return {**result, "notes": [note] if note else [], "written": [str(p) for p in written]}


def _progress(plans: int, desc: str, enabled: bool, measure=None) -> list[Hook]:
    return [PlanProgress(plans, desc, measure)] if enabled else []


def _stopped(hooks) -> str | None:
    """Why a `StopFlag` among `hooks` stopped the episode (None: it ran to the end)."""
    return next((h.reason for h in hooks if isinstance(h, StopFlag) and h.reason), None)


# ---- Visual Foresight ---------------------------------------------------------------------------
def plan_clicked_task(checkpoint: str | Path, start_pixel: tuple[float, float], goal_pixel: tuple[float, float],
                      out_gif: str | Path, seed: int = 0, settings=None, device: str = "auto",
                      extra_pixels: list[tuple[tuple[float, float], tuple[float, float]]] | None = None,
                      tracker: str = "propagation", registration: str | Path | None = None,
                      goal_image: np.ndarray | None = None, hooks=(), record: str | Path | None = None,
                      progress: bool = False) -> dict:
    """Runs one task in simulation: the video benchmark's scene of `seed`, the designated pixel
    `start_pixel` moved to `goal_pixel` (row, col in the first camera image); `extra_pixels` adds
    (designated, goal) pairs, e.g. an obstacle with goal = itself. `settings`: a
    `vismpc.mpc.PlanSettings` (default QUICK). tracker: how the designated pixels
    are found before each plan, 'propagation' (the model's prediction), 'registration' (the
    registration network `registration` to the start image and, given `goal_image` (uint8 [h,w,3]
    of the camera, in which `goal_pixel` is clicked), to the goal image), 'mil' or 'oracle' (the
    simulator's truth). hooks: more runner hooks, or functions `(world, task, env) -> Hook` for
    hooks that need the loaded model (the browser page's live view). record: a `.rrd` file for the
    episode's Rerun recording. Writes a GIF of predictions and heatmaps of each chosen plan. Returns
    distances to the goals at the start and end, both as the tracker believes them and from ground
    truth (each clicked pixel follows its nearest object's projected point), the mean planning time
    per MPC step and the GIF path."""
    from vismpc.envs.visual_tasks import PAPER_PLANS, Task, make_benchmark_env, object_pixels
    from vismpc.methods.video.tracking import TRACKERS
    from vismpc.mpc import make_tracker, nearest_objects, run_pixel_task

    if tracker not in TRACKERS:
        raise ConfigError(f"unknown tracker {tracker!r}: choose one of {', '.join(TRACKERS)}")
    if tracker == "registration" and registration is None:
        raise ConfigError("tracker 'registration' needs a registration checkpoint (--registration)")
    settings = replace(settings or QUICK, tracker=tracker,
                       registration=None if registration is None else str(registration))
    env = make_benchmark_env()
    try:
        env.reset(seed=seed)
        pairs = [(start_pixel, goal_pixel)] + list(extra_pixels or [])
        check_pixels(env, [p for pair in pairs for p in pair])
        h, w = env.config.height, env.config.width
        off = pixels_off_objects(env, [p[0] for p in pairs])
        warnings = [f"designated pixel {r:g},{c:g} lies on no object in scene seed {seed} (nothing there to "
                    f"push; see `vismpc plan --show --seed {seed}`)" for r, c in off]
        goal_obs = None
        if goal_image is not None:  # the CLI's and the page's rule: the camera's size, never resized
            goal_image = check_image(goal_image, "the goal image", (h, w))
        task = Task(seed, env.get_state(), np.array([p[0] for p in pairs], float),
                    np.array([p[1] for p in pairs], float), tuple(range(len(pairs))), (1.0,) * len(pairs))
        world = load_world(checkpoint, settings, device, env)
        if goal_image is not None:
            goal_obs = {"rgb": {world.config.camera: goal_image}}
        world.set_designated(task.designated)
        start = np.linalg.norm(world.designated_mean().numpy() - task.goals, axis=1)
        objects = nearest_objects(env, task)
        task = replace(task, objects=tuple(objects), offsets=task.designated - object_pixels(env)[objects])
        extra = [h if isinstance(h, Hook) else h(world, task, env) for h in hooks]
        if record is not None:
            extra.append(video_recorder(record, world, task, env))

        def distance(info: dict):  # the designated pixels' mean ground-truth distance to their goals (px)
            if "object_points" not in info:
                return None
            return float(np.linalg.norm(task.tracked_pixels(env, info["object_points"]) - task.goals, axis=1).mean())

        extra += _progress(settings.plans or PAPER_PLANS, "plan", progress, distance)
        result = run_pixel_task(env, task, world, settings, record=True, goal_obs=goal_obs, hooks=extra,
                                tracker=make_tracker(settings, task, env, world.config.camera, world.device))
        final = np.linalg.norm(np.asarray(result.belief_px) - task.goals, axis=1)
        path = write_gif(out_gif, result.frames, fps=4) if result.frames is not None else None
    finally:
        env.close()
    summary = (f"designated pixel to goal (ground truth): {result.start_dist_px[0]:.1f} px -> "
               f"{result.final_dist_px[0]:.1f} px; {tracker} believes {final[0]:.1f} px "
               f"({1000 * np.mean(result.plan_times_s or [0.0]):.0f} ms per plan)")
    return {"gif": None if path is None else str(path), "tracker": tracker, "tracked_start_dist_px": start.tolist(),
            "tracked_final_dist_px": final.tolist(), "true_start_dist_px": result.start_dist_px,
            "true_final_dist_px": result.final_dist_px, "tracking_error_px": result.tracking_error_px,
            "plan_time_s": float(np.mean(result.plan_times_s or [0.0])), "plans": len(result.plan_times_s),
            "settings": asdict(settings), "warnings": warnings, "stopped": _stopped(extra), "summary": summary,
            **({"recording": str(record)} if record is not None else {})}


def check_pixels(env, pixels) -> None:
    """Raises ConfigError unless every (row, col) of `pixels` lies in the env's camera images."""
    h, w = env.config.height, env.config.width
    bad = [(float(r), float(c)) for r, c in np.asarray(pixels, float).reshape(-1, 2)
           if not (0 <= r < h and 0 <= c < w)]
    if bad:
        listed = ", ".join(f"{r:g},{c:g}" for r, c in bad)
        raise ConfigError(f"pixels must lie in the {h}x{w} image as row,col, got {listed}")


def plan_gripper_task(checkpoint: str | Path, out_gif: str | Path, seed: int = 0, task: str = "relocate",
                      pixels: tuple[np.ndarray, np.ndarray] | None = None, settings=None, device: str = "auto",
                      record: str | Path | None = None, hooks=(), progress: bool = False) -> dict:
    """Visual Foresight with the gripper (VF §7, §8.2.2): the `grasp` scene, mixed continuous +
    discrete planning (x-y-z velocity, close command) through a two-view DNA/SNA (`--preset grasp`),
    the expected-distance cost summed over the views. The task: `pixels` = (designated `[V,2]`,
    goals `[V,2]`), one (row, col) per camera view in the model's order, in the scene of `seed`;
    or else the benchmark's `task` sampled from `seed`: 'relocate' (object 0 to a table target
    10-18 cm away) or 'lift' (object 0 10 cm straight up), or their '_near' forms (the gripper started
    beside object 0). Writes a GIF of both views' predictions
    and heatmaps for each plan (and `record`, a Rerun `.rrd`). Returns the true start and final
    distances per view (px), for sampled tasks the object's final distance to its 3-D target (cm),
    its lift (cm) and success, whether it was grasped, and the mean planning time per MPC step."""
    from vismpc.envs import make_env
    from vismpc.envs.grasp_tasks import GRASP_PLANS, GRASP_SAMPLERS, success
    from vismpc.envs.visual_tasks import Task, object_pixels
    from vismpc.mpc import run_pixel_task

    if task not in GRASP_SAMPLERS:
        raise ConfigError(f"unknown gripper task {task!r}: choose from {', '.join(GRASP_SAMPLERS)}")
    settings = settings or QUICK
    if settings.plans is None:
        settings = replace(settings, plans=GRASP_PLANS)
    env = make_env("grasp")
    try:
        world = load_world(checkpoint, settings, device, env)
        if tuple(world.config.views) != tuple(env.camera_names):
            raise ConfigError(f"{checkpoint}: the model sees {', '.join(world.config.views)}; the grasp scene has "
                              f"{', '.join(env.camera_names)} (train it with `--preset grasp`)")
        if pixels is None:
            goal = GRASP_SAMPLERS[task](env, seed)
        else:
            designated, goals = (np.asarray(p, float).reshape(-1, 2) for p in pixels)
            views = len(env.camera_names)
            if designated.shape != (views, 2) or goals.shape != (views, 2):
                raise ConfigError(f"give one designated and one goal pixel per camera view ({views}: "
                                  f"{', '.join(env.camera_names)}), got {len(designated)} and {len(goals)}")
            check_pixels(env, np.concatenate([designated, goals]))
            env.reset(seed=seed)
            k = int(np.argmin(np.linalg.norm(object_pixels(env) - designated[0], axis=1)))  # the clicked object
            offsets = designated - np.stack([object_pixels(env, v)[k] for v in range(views)])
            goal = Task(seed, env.get_state(), designated, goals, objects=(k,), weights=(1.0,) * views,
                        offsets=offsets, views=tuple(range(views)))
        extra = [*hooks, *([] if record is None else [video_recorder(record, world, goal, env)]),
                 *_progress(settings.plans, "plan", progress)]
        result = run_pixel_task(env, goal, world, settings, record=True, hooks=extra)
        path = write_gif(out_gif, result.frames, fps=4) if result.frames is not None else None
    finally:
        env.close()
    out = {"gif": None if path is None else str(path), "task": task if pixels is None else "pixels",
           "cameras": list(env.camera_names), "true_start_dist_px": result.start_dist_px,
           "true_final_dist_px": result.final_dist_px, "grasped": result.grasped,
           "plan_time_s": float(np.mean(result.plan_times_s or [0.0])), "plans": len(result.plan_times_s),
           "stopped": _stopped(extra)}
    views = " / ".join(f"{a:.1f} -> {b:.1f}" for a, b in zip(result.start_dist_px, result.final_dist_px,
                                                               strict=True))
    line = f"grasp scene, {out['task']}: designated pixel to goal per view ({', '.join(out['cameras'])}) {views} px"
    if goal.goal_point is not None:
        out.update(final_dist_cm=result.final_dist_cm, lift_cm=result.lift_cm,
                   success=success(task, result.final_dist_cm, result.lift_cm))
        line += (f"; object {out['final_dist_cm']:.1f} cm from its target, lifted {out['lift_cm']:.1f} cm, "
                 f"success {out['success']}")
    out["summary"] = f"{line}; grasped {out['grasped']} ({1000 * out['plan_time_s']:.0f} ms per plan)"
    return out


def video_recorder(path: str | Path, world, task, env):
    """A `RerunRecorder` of a Visual Foresight task in a vismpc scene: the method's views (predicted
    images, heatmaps, believed and goal pixels) and, as ground truth, the designated pixels' true
    positions and the objects' centres (m)."""
    from vismpc.methods.video.viz import record_views
    from vismpc.recording import RerunRecorder

    views = world.config.views

    def truth(info: dict) -> dict:
        if "object_points" not in info:
            return {}
        points = np.asarray(info["object_points"])
        pixels = task.tracked_pixels(env, points).reshape(len(views), -1, 2)  # view-major [V*P,2]
        return {**{f"camera/{cam}/true_designated": ("points2d", pixels[v]) for v, cam in enumerate(views)},
                "world/true_objects": ("points3d", points.mean(1))}

    return RerunRecorder(path, record_views(world, task.goals), truth, app_id="vismpc-plan")


def plan_with_goal_images(checkpoint: str | Path, scorers, out_gif: str | Path | None = None, seed: int = 0,
                          settings=None, device: str = "auto", env=None, state=None, hooks=(),
                          goal_images=None, progress: bool = False) -> dict:
    """Visual Foresight towards goals given by example images (§5.4, §8.3.1) through the DNA/SNA
    `checkpoint` (a path, or a `VideoWorldModel` loaded once for many episodes) with the cost of
    `scorers` (`vismpc.methods.classifier.sequence.goal_scorer`s, one per task, done one after
    another), in `env` (default: the video benchmark's scene) at `state` or else reset with
    `seed`: `vismpc.mpc.run_goal_images_task`. Writes the GIF (the camera image at every real
    step, beside the current task's `goal_images` when given) and returns the task's figures."""
    from vismpc.envs.visual_tasks import make_benchmark_env
    from vismpc.methods.video.world import VideoWorldModel
    from vismpc.mpc import GOAL_IMAGE_PLANS

    settings = settings or QUICK
    own = env is None
    env = make_benchmark_env() if own else env
    try:
        if own and goal_images is not None:  # the CLI's and the page's rule: the camera's size
            goal_images = [check_image(g, "the goal image", (env.config.height, env.config.width))
                           for g in goal_images]
        world = checkpoint if isinstance(checkpoint, VideoWorldModel) else load_world(checkpoint, settings, device)
        hooks = [*hooks, *_progress(settings.plans or GOAL_IMAGE_PLANS, "plan", progress)]
        out = run_goal_images_task(world, scorers, settings, env, state, seed, hooks, goal_images)
    finally:
        if own:
            env.close()
    frames = out.pop("frames")
    if out_gif is not None:
        out["gif"] = str(write_gif(out_gif, frames, fps=4))
    done = "; ".join(f"task {k + 1} {'done at real step ' + str(s) if s is not None else 'not reached'}"
                     for k, s in enumerate(out["done_at"]))
    out["summary"] = f"{done}; {len(out['episode'].steps)} real steps ({1000 * out['plan_time_s']:.0f} ms per plan)"
    out["stopped"] = _stopped(hooks)
    return out


def show_plan_scene(checkpoint: str | Path, out_png: str | Path, seed: int = 0, scene: str = "angled", env=None,
                    recorded_env: bool = False) -> dict:
    """`vismpc plan --show`: `show_scene` of what `plan_checkpoint` would plan in: `env` (a
    `GymEnvSpec`; `recorded_env` as for `plan_checkpoint`), else vismpc's `scene` ('angled' or
    'grasp', both cameras)."""
    from vismpc.envs import make_env

    note = None
    if env is not None:
        spec, note = plan_env(checkpoint, env, recorded_env)
        env = spec.make()
    elif scene == "grasp":
        env = make_env("grasp")
    return {**show_scene(out_png, seed, env, all_cameras=scene == "grasp"), "notes": [note] if note else []}


def show_scene(out_png: str | Path, seed: int = 0, env=None, all_cameras: bool = False) -> dict:
    """Writes the first camera image of the video benchmark's scene of `seed` (or of `env`, a
    `PixelEnv` or a vismpc scene, after `reset(seed)`; `all_cameras`: every camera side by side, for
    two-view models) with a (row, col) grid, for picking the pixels to give `vismpc plan`. Returns
    the PNG path, the first camera, the cameras drawn and the image size."""
    from vismpc.envs.visual_tasks import make_benchmark_env
    from vismpc.viz import write_grid_image

    scene = make_benchmark_env() if env is None else env
    try:
        obs, _ = scene.reset(seed=seed)
        images = {name: np.asarray(im) for name, im in obs["rgb"].items()}
        camera = next(iter(images))
        images = images if all_cameras else {camera: images[camera]}
        if len(images) > 1:  # each panel's title ends with its camera's name
            path = write_grid_image(out_png, images, f"seed {seed}: (row, col) pixels, camera")
        else:
            path = write_grid_image(out_png, images[camera], f"seed {seed}, camera {camera}: (row, col) pixels")
    finally:
        scene.close()
    return {"png": str(path), "camera": camera, "cameras": list(images), "size": list(images[camera].shape[:2])}


def pixels_off_objects(env, pixels) -> list[tuple[float, float]]:
    """The pixels `[P,2]` (row, col in the first camera) of a vismpc scene that lie on no object
    (the table or the pusher, by the segmentation render): a designated pixel there has nothing to move."""
    seg = env.render_camera(env.camera_names[0], "segmentation")
    h, w = seg.shape
    off = []
    for r, c in np.asarray(pixels, float).reshape(-1, 2):
        if seg[int(np.clip(round(r), 0, h - 1)), int(np.clip(round(c), 0, w - 1))] < 2:  # 0 table, 1 pusher
            off.append((float(r), float(c)))
    return off


def plan_in_env(checkpoint: str | Path, env, designated, goals, out_gif: str | Path | None = None, seed: int = 0,
                settings=None, device: str = "auto", weights=None, hooks=(), gif_steps: int | None = None,
                record: str | Path | None = None, progress: bool = False, robot_pixel: str | None = None) -> dict:
    """Visual Foresight in any env with image observations (`vismpc.envs.adapters.PixelEnv`, e.g.
    `GymEnvSpec("Pusher-v5", ...).make()`): after `env.reset(seed)`, designated pixels `[P,2]`
    (row, col in the model camera's image, or `(obs, info) -> [P,2]`) are pushed towards `goals
    [P,2]` through the DNA/SNA `checkpoint` in closed loop (found before each plan by
    `settings.tracker`; `settings.reach` > 0 with the robot-pixel hook `robot_pixel`: see
    `vismpc.mpc.run_env_pixel_task`), for
    `settings.plans` MPC steps (default 15) of `settings.repeat` real steps. Writes a GIF of the
    predictions and heatmaps when `out_gif` is given. Returns the episode's record, the believed
    final distances (px), the env's distance measure (info "distance") after the first and last
    steps, its success flag, the mean planning time and, where the env has a ground-truth hook
    (`vismpc.envs.ground_truth`), the true distances at the start and the end (`true_dist_px`).
    gif_steps: predicted steps of each plan shown in the GIF (None: all; 1: one frame per plan, a
    small GIF); record: a `.rrd` Rerun recording."""
    from vismpc.envs.visual_tasks import PAPER_PLANS
    from vismpc.methods.video.viz import VideoPanels
    from vismpc.mpc import check_env_pixels, env_world, robot_pixel_hook, run_env_pixel_task

    settings = settings or QUICK
    world = env_world(checkpoint, settings, env, device, seed)
    goals = check_env_pixels(world, designated, goals)
    panels = VideoPanels(world, goals) if out_gif is not None else None
    plans = PAPER_PLANS if settings.plans is None else settings.plans
    hooks = [*([panels] if panels else []), *hooks,
             *_progress(plans, "plan", progress, lambda info: info.get("distance"))]
    if record is not None:
        from vismpc.methods.video.viz import record_views
        from vismpc.recording import RerunRecorder

        hooks.append(RerunRecorder(record, record_views(world, goals), app_id="vismpc-plan"))
    robot = robot_pixel_hook(robot_pixel, env, world) if settings.reach > 0 and robot_pixel else None
    episode, belief = run_env_pixel_task(env, world, designated, goals, settings, weights, hooks, seed=seed,
                                         robot=robot)
    out = {"episode": episode, "believed_final_dist_px": np.linalg.norm(belief - goals, axis=1).tolist(),
           "distance": [episode.steps[0].info.get("distance"), episode.final_info.get("distance")],
           "success": episode.success, "plan_time_s": float(np.mean(episode.plan_times_s)),
           "plans": len(episode.plans), "stopped": _stopped(hooks)}
    if panels is not None and panels.frames:
        per_plan = settings.blocks * settings.repeat  # frames VideoPanels draws per plan
        frames = [f for i, f in enumerate(panels.frames) if gif_steps is None or i % per_plan < gif_steps]
        out["gif"] = str(write_gif(out_gif, np.stack(frames), fps=4 if gif_steps is None else 2))
    d0, d1 = out["distance"]
    measure = "" if d1 is None else f"; the env's distance {d0:.3f} -> {d1:.3f}"
    truth = ""
    if not callable(designated) and "object_pixels" in episode.final_info:  # the env's ground-truth hook
        from vismpc.envs.ground_truth import pixel_task_truth

        scores = pixel_task_truth(designated, goals, episode.initial_info["object_pixels"],
                                  episode.final_info["object_pixels"])
        out["true_dist_px"] = [scores["start_dist_px"].tolist(), scores["final_dist_px"].tolist()]
        truth = (f"designated pixel to goal (ground truth): {scores['start_dist_px'][0]:.1f} px -> "
                 f"{scores['final_dist_px'][0]:.1f} px; ")
    out["summary"] = (f"{truth}the model believes the designated pixel ends {out['believed_final_dist_px'][0]:.1f} "
                      f"px from its goal{measure}; success {out['success']} ({1000 * out['plan_time_s']:.0f} ms "
                      f"per plan)")
    return out


def video_demo(checkpoint: str | Path, out_gif: str | Path, seed: int = DEMO_SEED, settings=None,
               device: str = "auto", tracker: str = "propagation", registration: str | Path = SHIPPED_REGISTRATION
               ) -> dict:
    """Demo: paper-distance pushing configuration `seed` of the video benchmark (default: the first
    one the shipped SNA brings within half its start distance in quick mode); its designated and
    goal pixels are "clicked" at the projected object point, and the model pushes the object there
    in closed loop, the designated pixel found before each plan by `tracker` (see
    `plan_clicked_task`). Writes the GIF (real image | prediction of the chosen plan | heatmaps)."""
    from vismpc.envs.visual_tasks import PAPER_PLANS, TEST_SEED_OFFSET, make_benchmark_env, sample_pushing_task
    from vismpc.mpc import make_tracker, run_pixel_task

    settings = replace(settings or replace(QUICK, plans=PAPER_PLANS), tracker=tracker,
                       registration=str(registration) if tracker == "registration" else None)
    env = make_benchmark_env()
    try:
        task = sample_pushing_task(env, TEST_SEED_OFFSET + seed)
        world = load_world(checkpoint, settings, device, env)
        result = run_pixel_task(env, task, world, settings, record=True,
                                tracker=make_tracker(settings, task, env, world.config.camera, world.device))
    finally:
        env.close()
    path = write_gif(out_gif, result.frames, fps=4)
    return {"gif": str(path), "start_dist_px": result.start_dist_px[0], "final_dist_px": result.final_dist_px[0],
            "improvement_px": result.improvement_px[0], "plan_time_s": float(np.mean(result.plan_times_s))}


def video_demo_models(out: Path, retrain: bool = False, progress: bool = True) -> Path:
    """The SNA checkpoint for the video demo: the shipped one, or a small one trained under out."""
    if (SHIPPED_VIDEO / "model.safetensors").exists() and not retrain:
        return SHIPPED_VIDEO
    folder = out / "models" / "sna"
    if not (folder / "model.safetensors").exists():
        from vismpc.data.collect import collect
        from vismpc.envs.visual_tasks import ENV_NAME, ENV_OVERRIDES

        collect(ENV_NAME, out / "video_data.zarr", 200, 30, workers=2, env_overrides=ENV_OVERRIDES,
                progress=progress)
        train_method("sna", out / "video_data.zarr", folder, "small", {"train.steps": 600}, progress=progress)
    return folder


# ---- Keypoints into the Future ------------------------------------------------------------------
KEYPOINT_PARTS = ("descriptors", "keypoints", "dynamics")


def missing_keypoint_models(folder: Path) -> list[str]:
    """The parts (descriptors, keypoints, dynamics checkpoints) that `folder` lacks."""
    return [p for p in KEYPOINT_PARTS if not (Path(folder) / p / "model.safetensors").exists()]


def check_keypoint_models(models: Path | None) -> None:
    """A user's keypoint model folder must be complete: it is never trained into (None: the shipped one)."""
    missing = [] if models is None else missing_keypoint_models(models)
    if missing:
        raise CheckpointError(f"{models}: not a keypoint model folder (no {', '.join(missing)} checkpoint); give "
                              f"one made by `vismpc train sds`, or drop --models to use the shipped one or --retrain")


def has_keypoint_models(folder: Path) -> bool:
    """Whether `folder` holds descriptors, keypoints and dynamics checkpoints."""
    return not missing_keypoint_models(folder)


def train_small_sds(folder: Path, data: Path, progress: bool = True) -> Path:
    """Collects 150 episodes, trains descriptors (300 steps) and SDS dynamics (100 epochs) into
    folder: about 2.5 min each on the quiet 2-core CPU (the budgets of the former 150 s caps)."""
    from vismpc.data.collect import collect

    collect("top-down", data, 150, 40, workers=2, seed=0, progress=progress)
    train_method("descriptors", data, folder / "descriptors", overrides={"train.steps": 300}, progress=progress)
    train_method("sds", data, folder, overrides={"train.epochs": 100}, descriptors=folder / "descriptors",
                 progress=progress)
    return folder


def train_method(method: str, data: str | Path, out: str | Path, preset: str | None = None,
                 overrides: dict | None = None, descriptors: str | Path | None = None, progress: bool = True,
                 overwrite: bool = False):
    """Trains a registered method (`vismpc train METHOD`) through the shared trainer: its preset
    (default: the method's CPU one), dotted `overrides` (e.g. {"train.steps": 500}), and for
    ds/sds/wds/wsds the descriptor checkpoint. Returns the `vismpc.train.TrainResult`."""
    from vismpc.registry import get_method

    return get_method(method).train(data, out, preset, overrides, {"descriptors": descriptors}, progress, overwrite)


def keypoint_demo(out: Path, models: Path | None = None, seed: int = 0, steps: int = KEYPOINT_STEPS,
                  retrain: bool = False, progress: bool = True) -> dict:
    """Runs one init/goal task with MPPI on SDS keypoints (`plan_keypoint_task` with the shipped
    models, or small ones trained under `out`); writes keypoints_mpc.gif."""
    check_keypoint_models(models)
    folder = models or (SHIPPED if has_keypoint_models(SHIPPED) and not retrain else out / "models")
    if not has_keypoint_models(folder):
        train_small_sds(folder, out / "train_data.zarr", progress)
    return plan_keypoint_task(folder, out / "keypoints_mpc.gif", seed, steps)


def keypoint_goal_task(seed: int):
    """The top-down scene and the init/goal task of keypoint task `seed` (a short push, the demo's):
    `(env, task)`; `task.goal_obs` is the goal image the keypoints are compared with."""
    from vismpc.envs import make_env
    from vismpc.envs.tasks import sample_task

    env = make_env("top-down")
    return env, sample_task(env, seed=20_000 + seed, start="reset")


def plan_keypoint_task(models: str | Path, out_gif: str | Path, seed: int = 0, steps: int = KEYPOINT_STEPS,
                       hooks=(), record: str | Path | None = None, settings: PlanSettings | None = None,
                       device: str = "cpu", progress: bool = False) -> dict:
    """Keypoints into the Future in closed loop: any keypoint method's model folder `models` (e.g.
    descriptors, keypoints, dynamics of `vismpc train sds`; `vismpc.mpc.plan_settings` says which)
    and the planner of `settings` (default `vismpc.mpc.KEYPOINT`: the paper's MPPI, seeded `seed`)
    push the box of `keypoint_goal_task(seed)` to its goal image for `steps` real steps. hooks:
    more runner hooks, or functions `(model, task, env) -> Hook`; record: a `.rrd` Rerun recording.
    Writes the GIF (annotated frames beside the goal image); returns the initial and final pose
    errors, the planning time and the step count."""
    from vismpc.actions import ActionSpec
    from vismpc.envs.tasks import pose_error
    from vismpc.methods.keypoints.viz import episode_overlay
    from vismpc.mpc import run_pose_task, wrap_env

    folder = Path(models)
    method, settings = plan_settings(folder, settings, seed=seed)
    if method.family == "video":
        raise ConfigError(f"{folder}: a {method.label} video model plans pixels (`plan_clicked_task`), not a "
                          f"keypoint task")
    env, task = keypoint_goal_task(seed)
    try:
        model = load_world(folder, settings, device, env)
        controller = make_controller(model, settings, ActionSpec.from_space(env.action_space), model.default_cost(),
                                     device)
        camera = env.camera_params()[0]
        overlay = episode_overlay(model, camera)
        extra = [h if isinstance(h, Hook) else h(model, task, env) for h in hooks]
        if record is not None:
            from vismpc.methods.keypoints.viz import record_views
            from vismpc.recording import RerunRecorder

            extra.append(RerunRecorder(record, record_views(model, camera), app_id="vismpc-keypoints"))
        cm = lambda info: pose_error(info["object_pose"][task.obj], task.goal_pose[task.obj])[0] \
            if "object_pose" in info else None
        extra += _progress(steps, f"plan ({method.label})", progress, cm)
        result = run_pose_task(wrap_env(env, method.ground_truth), controller, model, task, steps,
                               hooks=[overlay, *extra])
        frames = np.asarray(overlay.frames)
        goal = np.asarray(task.goal_obs["rgb"][env.camera_names[0]])
    finally:
        env.close()
    gif = None
    if len(frames):  # none when stopped before the first plan
        goal = upscale(goal, frames.shape[1] // goal.shape[0])
        gap = np.full((frames.shape[1], 4, 3), 255, np.uint8)
        gif = write_gif(out_gif, np.stack([np.concatenate([f, gap, goal], axis=1) for f in frames]))
    (ic, ia), (fc, fa) = result.init_error, result.final_error
    summary = (f"keypoint MPC ({method.label}, {settings.planner}): object pose error {ic:.1f} cm / {ia:.1f} deg -> "
               f"{fc:.1f} cm / {fa:.1f} deg in {len(result.step_errors)} steps "
               f"({1000 * result.plan_time_s:.0f} ms per plan)")
    return {"gif": None if gif is None else str(gif), "models": str(folder), "method": method.name,
            "initial_error": result.init_error,
            "final_error": result.final_error, "plan_ms": 1000 * result.plan_time_s,
            "plans": len(result.step_errors), "stopped": _stopped(extra), "summary": summary,
            **({"recording": str(record)} if record is not None else {})}
