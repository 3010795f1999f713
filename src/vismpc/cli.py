"""The `vismpc` command. Thin: parses options, calls library functions, prints results.

Bad input raises VismpcError (or a usage error); `main` prints one line and exits non-zero.
`vismpc --debug ...` shows the traceback instead.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from typer.exceptions import Abort, Exit, TyperException

from vismpc.errors import VismpcError

app = typer.Typer(help="vismpc: visual model-based control of robot manipulation (Visual Foresight and "
                       "Keypoints into the Future) in MuJoCo pushing scenes.",
                  no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False)
dataset_app = typer.Typer(help="Inspect episode datasets written by `vismpc collect`.", no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")
_DEBUG = {"on": False}
DeviceOption = Annotated[str, typer.Option(help="auto (CUDA when present), cpu, cuda or cuda:N.")]
SeedOption = Annotated[int, typer.Option(help="Seed (runs are reproducible on CPU).")]
RecordOption = Annotated[Path | None, typer.Option(help="Also write the episode as a Rerun recording (FILE.rrd: camera "
                                                       "images, predictions, heatmaps or keypoints, plans and costs "
                                                       "on a timeline; pip install 'vismpc[record]'; open it with "
                                                       "`rerun FILE.rrd`).")]


@app.callback()
def _root(debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks on errors.")] = False) -> None:
    _DEBUG["on"] = debug


def _parse_overrides(items: list[str] | None) -> dict:
    """`key=value` pairs -> dict, values read as YAML scalars or lists (`vismpc.config.parse_sets`)."""
    from vismpc.config import parse_sets

    return parse_sets(items)


@app.command()
def envs() -> None:
    """List the environment variants and their Gymnasium ids."""
    from vismpc.envs import ENV_IDS, VARIANTS

    for name, cfg in VARIANTS.items():
        cams = ", ".join(c.name for c in cfg.cameras)
        typer.echo(f"{name:14s} {ENV_IDS[name]:28s} objects={cfg.objects:12s} cameras={cams}")


_EXTERNAL = "External Gymnasium envs (--env gym:<id>)"


def _gym_options(env: str, env_kwargs: str | None, image: str, proprio: str | None, success_key: str | None,
                 distance_key: str | None, ground_truth_bodies: str | None, absolute_actions: bool,
                 ground_truth: str | None = None):
    """A `GymEnvSpec` for `--env gym:<id>` and its options (None for vismpc's own scenes, where
    the options must be left at their defaults)."""
    from vismpc.envs.adapters import GymEnvSpec, is_gym_name
    from vismpc.errors import ConfigError

    given = [n for n, v in (("--env-kwargs", env_kwargs), ("--proprio", proprio), ("--distance-key", distance_key),
                            ("--ground-truth-bodies", ground_truth_bodies), ("--ground-truth", ground_truth)) if v]
    if not is_gym_name(env):
        if given or image != "auto" or absolute_actions:
            raise ConfigError(f"{', '.join(given) or 'the external-env options'}: only for --env gym:<id>")
        return None
    try:
        kwargs = json.loads(env_kwargs) if env_kwargs else {}
    except json.JSONDecodeError as exc:
        raise ConfigError(f"--env-kwargs is not JSON ({exc.msg} at character {exc.pos}): {env_kwargs!r}") from exc
    if not isinstance(kwargs, dict):
        raise ConfigError(f"--env-kwargs must be a JSON object, got {env_kwargs!r}")
    split = lambda text: tuple(t for t in (text or "").split(",") if t)  # noqa: E731
    return GymEnvSpec.parse(env, kwargs=kwargs, images=split(image), proprio=proprio, success_key=success_key or None,
                            distance_key=distance_key, ground_truth_bodies=split(ground_truth_bodies),
                            absolute_actions=absolute_actions, ground_truth=ground_truth or None)


def _uses_recorded_env(env_kwargs: str | None, image: str, proprio: str | None, distance_key: str | None,
                       absolute_actions: bool) -> bool:
    """Whether `--env gym:<id>` came without env options, so the model's dataset's are used (its
    ground truth may still be given: it is for scoring only)."""
    return not (env_kwargs or proprio or distance_key or absolute_actions) and image == "auto"


EnvKwargsOption = Annotated[str | None, typer.Option(rich_help_panel=_EXTERNAL, help="gym.make keyword arguments as "
                            "JSON, e.g. '{\"width\": 64, \"height\": 64}'.")]
ImageOption = Annotated[str, typer.Option(rich_help_panel=_EXTERNAL, help="Where images come from: auto (the "
                        "env's image observations where it has them, else render), render (env.render() in "
                        "rgb_array mode), observation (the observation is the image) or comma-separated keys of a "
                        "Dict observation (one camera each).")]
ProprioOption = Annotated[str | None, typer.Option(rich_help_panel=_EXTERNAL, help="Proprioceptive vector: a slice of "
                          "a Box observation (0:14), a Dict key (qpos) or both (state[0:7]); default: the last "
                          "action.")]
SuccessKeyOption = Annotated[str, typer.Option(rich_help_panel=_EXTERNAL, help="The env's info key of success.")]
DistanceKeyOption = Annotated[str | None, typer.Option(rich_help_panel=_EXTERNAL, help="The env's info key of its "
                              "distance to the goal; a leading - negates (Pusher: -reward_dist).")]
BodiesOption = Annotated[str | None, typer.Option(rich_help_panel=_EXTERNAL, help="MuJoCo envs: comma-separated "
                         "bodies whose positions are ground truth for scoring (metres, projected through the "
                         "env's camera), e.g. object,goal.")]
GroundTruthOption = Annotated[str | None, typer.Option(rich_help_panel=_EXTERNAL, help="Ground-truth hook "
                              "module:function, (env) -> object positions (not the robot): [O,2] row,col pixels of "
                              "the first camera's image, [O,3] world points (projected through the env's camera, "
                              "or return (points, {'K': ..., 'world_from_camera': ...})) or {name: position}. For "
                              "scoring only (evaluate, plan, dataset info's object motion); models never see it.")]
AbsoluteOption = Annotated[bool, typer.Option(rich_help_panel=_EXTERNAL, help="Actions are position targets (the "
                           "planner's warm start holds the last target; holding still is the current position, "
                           "read from --proprio when it has as many values as the action).")]


@app.command()
def collect(
    env: Annotated[str, typer.Option(help="Env variant (see `vismpc envs`), its Gymnasium id, or gym:<id> for any "
                                          "Gymnasium env with image observations (gym:namespace/Env-v0 imports "
                                          "the module of its namespace when nothing registered it; "
                                          "gym:module:<id> names the module).")] = "top-down",
    episodes: Annotated[int, typer.Option(min=1, help="Total episodes the dataset should hold.")] = 500,
    length: Annotated[int, typer.Option(min=2, help="Frames per episode (10 Hz in vismpc's scenes; an external "
                                                    "env's own rate).")] = 40,
    out: Annotated[Path, typer.Option(help="Dataset folder (zarr v3); an existing one is resumed.")] = Path(
        "runs/data/top-down.zarr"),
    workers: Annotated[int, typer.Option(min=1, help="Parallel workers (Ray actors when > 1).")] = 1,
    seed: Annotated[int, typer.Option(help="Seed; episode i's seed derives from it.")] = 0,
    ray_address: Annotated[str | None, typer.Option(help="Connect to this Ray cluster instead of a local one.")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="Env option override key=value, e.g. "
                                                                 "height=32.")] = None,
    grasp_reflex: Annotated[bool | None, typer.Option(
        "--grasp-reflex/--no-grasp-reflex", help="Gripper envs (grasp): the gripper closes by itself when its "
        "fingertips come near the table (VF §7; default on). Without it, the close command is random.")] = None,
    env_kwargs: EnvKwargsOption = None,
    image: ImageOption = "auto",
    proprio: ProprioOption = None,
    success_key: SuccessKeyOption = "success",
    distance_key: DistanceKeyOption = None,
    ground_truth_bodies: BodiesOption = None,
    ground_truth: GroundTruthOption = None,
    absolute_actions: AbsoluteOption = False,
    policy: Annotated[str, typer.Option(help="random: the env's random policy (vismpc's scripted pusher or "
                                             "gripper; correlated noise for gym:<id>); seeking: interaction-seeking "
                                             "MPC with --model, preferring actions the model predicts to move "
                                             "things other than the robot (vismpc.seeking; its options as --set "
                                             "policy.FIELD=VALUE, e.g. policy.population=64).")] = "random",
    model: Annotated[Path | None, typer.Option(help="--policy seeking: the video model (dna/sna) it plans with, "
                                                    "trained on this env's data (e.g. random episodes); the robot's "
                                                    "region is learned from that model's dataset.")] = None,
    device: DeviceOption = "auto",
) -> None:
    """Collect episodes into a crash-safe dataset (re-run the same command to resume).

    vismpc's scenes use their scripted random pusher or gripper; an external env (gym:<id>) gets
    temporally correlated random actions (with --ground-truth, the objects' pixels are recorded
    too, for `dataset info` and evaluation only). --policy seeking --model CKPT collects data that
    touches things instead, for any env."""
    from vismpc.data.collect import collect as run_collect

    spec = _gym_options(env, env_kwargs, image, proprio, success_key, distance_key, ground_truth_bodies,
                        absolute_actions, ground_truth)
    sets = _parse_overrides(set_)
    chosen = _collection_policy(policy, model, {k: v for k, v in sets.items() if k.startswith("policy.")}, device)
    store = run_collect(spec or env, out, episodes, length, workers, seed, ray_address,
                        {k: v for k, v in sets.items() if not k.startswith("policy.")}, grasp_reflex=grasp_reflex,
                        policy=chosen)
    _print_info(store.info())


def _collection_policy(name: str, model: Path | None, sets: dict, device: str):
    """The policy `collect` takes for `--policy NAME` (None: the env's random one), or one line on
    options that do not go with it."""
    from vismpc.errors import ConfigError

    if name == "random":
        given = [n for n, v in (("--model", model), ("--set policy.*", sets)) if v]
        if given:
            raise ConfigError(f"{' and '.join(given)}: only for --policy seeking")
        return None
    if name != "seeking":
        raise ConfigError(f"unknown collection policy {name!r}: choose random or seeking")
    if model is None:
        raise ConfigError("--policy seeking plans with a video model: give --model CKPT (e.g. an sna trained on "
                          "this env's random data)")
    from vismpc.seeking import seeking_config

    return seeking_config(model, {k.removeprefix("policy."): v for k, v in sets.items()}, device)


_MOTION_FROM = {"object_pose": "ground truth: the objects' poses",
                "object_pixels": "ground truth: the objects' pixels from the env's ground-truth hook"}


def _print_info(info: dict) -> None:
    cams = ", ".join(f"{c['name']} {c['height']}x{c['width']}" for c in info["cameras"])
    typer.echo(f"dataset   {info['path']}\nenv       {info['env']}\nepisodes  {info['episodes']}\n"
               f"steps     {info['steps']} ({info['episode_length']} per episode)\ncameras   {cams}\n"
               f"arrays    " + ", ".join(f"{k} {v}" for k, v in info["arrays"].items()) + "\n"
               + (f"motion    an object moves in {100 * info['object_motion_fraction']:.1f}% of steps "
                  f"({_MOTION_FROM.get(info.get('object_motion_from'), 'ground truth')}; the robot's own motion "
                  f"does not count)\n"
                  if "object_motion_fraction" in info else
                  f"motion    the image changes in {100 * info['image_motion_fraction']:.1f}% of steps (no ground "
                  f"truth: the robot's own motion counts; collect with --ground-truth module:function to count "
                  f"the objects' motion)\n")
               + (f"grasps    an object is lifted in {100 * info['grasp_episode_fraction']:.1f}% of episodes\n"
                  if "grasp_episode_fraction" in info else "") +
               f"disk      {info['disk_mb']} MB")


@dataset_app.command("info")
def dataset_info(
    path: Annotated[Path, typer.Argument(help="Dataset folder.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of text.")] = False,
    verify: Annotated[bool, typer.Option(help="Read every chunk to check for corruption.")] = False,
) -> None:
    """Episodes, steps, cameras, sizes and the fraction of steps in which an object moves (from ground
    truth: object poses, or the pixels of an external env's --ground-truth hook; without it, how often
    the image changes)."""
    from vismpc.data.store import EpisodeStore

    store = EpisodeStore.open(path)
    if verify:
        store.verify()
    info = store.info()
    typer.echo(json.dumps(info, indent=2)) if as_json else _print_info(info)


def _lerobot():
    """The LeRobot converter module, or one line on how to install its dependency."""
    try:
        from vismpc.data import lerobot
    except ImportError as exc:
        from vismpc.errors import ConfigError

        raise ConfigError(f"LeRobot datasets need pyarrow ({exc.name} is missing): "
                          f"pip install 'vismpc[lerobot]'") from exc
    return lerobot


@dataset_app.command("export")
def dataset_export(
    path: Annotated[Path, typer.Argument(help="Dataset folder written by `vismpc collect`.")],
    out: Annotated[Path, typer.Option(help="The new LeRobot dataset folder (must not exist).")],
    format_: Annotated[str, typer.Option("--format", help="Export format: lerobot (LeRobotDataset v3.0, images as "
                                                          "PNG in parquet).")] = "lerobot",
    fps: Annotated[int, typer.Option(min=1, help="Frames per second recorded in the dataset (vismpc's scenes: "
                                                 "10).")] = 10,
    task: Annotated[str, typer.Option(help="The task description every episode gets.")] =
        "push the objects to their goal positions",
) -> None:
    """Export an episode store as a LeRobot dataset (simulator ground truth and depth are not exported)."""
    from vismpc.errors import ConfigError

    if format_ != "lerobot":
        raise ConfigError(f"unknown export format {format_!r}: lerobot")
    typer.echo(f"wrote {_lerobot().export_lerobot(path, out, fps=fps, task=task)}")


@dataset_app.command("import")
def dataset_import(
    source: Annotated[Path, typer.Argument(help="A LeRobot dataset folder (v3.0, camera frames as images).")],
    out: Annotated[Path, typer.Option(help="The new episode store folder (must not exist).")],
) -> None:
    """Import a LeRobot dataset into an episode store (cameras, observation.state as robot, action)."""
    store = _lerobot().import_lerobot(source, out)
    _print_info(store.info())


@dataset_app.command("goals")
def dataset_goals(
    out: Annotated[Path, typer.Option(help="The .npz file to write (atomically).")],
    split: Annotated[str, typer.Option(help="train (the classifier's meta-training objects) or eval (novel "
                                            "shapes and colours).")] = "train",
    pairs: Annotated[int, typer.Option(min=1, help="Object pairs (ordered; 10 objects per split).")] = 40,
    scenes: Annotated[int, typer.Option(min=1, help="Random placements rendered per pair.")] = 150,
    seed: SeedOption = 0,
) -> None:
    """Goal examples for the few-shot goal classifier (VF §8.3.1): object pairs placed in many relative
    arrangements, the pusher anywhere, distractors in a third of the images, labelled from the simulator."""
    from vismpc.methods.classifier.goals import RELATIONS, make_goal_examples

    if out.suffix != ".npz":
        raise typer.BadParameter(f"{out}: goal examples are written as .npz", param_hint="--out")
    examples = make_goal_examples(split, pairs, scenes, seed)
    path = examples.save(out)
    counts = ", ".join(f"{r} {int((examples.labels[:, i] == 1).sum())}" for i, r in enumerate(RELATIONS))
    typer.echo(f"wrote {path}: {len(examples.images)} images of {pairs} pairs ({examples.distractors.mean():.0%} with "
               f"distractors); positives per relation: {counts}")


@dataset_app.command("view")
def dataset_view(
    path: Annotated[Path, typer.Argument(help="Dataset folder.")],
    episode: Annotated[int, typer.Option(help="Episode index.")] = 0,
    out: Annotated[Path | None, typer.Option(help="GIF path (default: runs/view/<name>_ep<K>.gif).")] = None,
    scale: Annotated[int, typer.Option(min=1, max=16, help="Pixel upscaling factor.")] = 3,
) -> None:
    """Write a GIF of one episode: every camera side by side, RGB above depth."""
    from vismpc.data.store import EpisodeStore
    from vismpc.viz import check_gif_path, tile_episode, write_gif

    if out is not None:
        check_gif_path(out)
    store = EpisodeStore.open(path)
    frames = tile_episode(store.episode(episode), store.camera_names, scale)
    out = out or Path("runs/view") / f"{path.name.removesuffix('.zarr')}_ep{episode}.gif"
    typer.echo(f"wrote {write_gif(out, frames)} ({len(frames)} frames)")


def _methods_help() -> str:
    from vismpc.registry import METHODS, method_names

    method_names()
    rows = "\n".join(f"  {m.name:12s} {m.summary} (presets: {', '.join(m.presets.names)}; default "
                     f"{m.default_preset})" for m in METHODS.values())
    return ("Train a method through the shared trainer (resumable: re-run the same command after a stop).\n\n"
            f"Methods:\n{rows}\n\nEvery setting can be changed with --set, e.g. --set train.steps=500 "
            "--set model.channels=[16,32]; see the method's config in its checkpoint's config.json.")


@app.command("train", help=_methods_help(), no_args_is_help=True)
def train_cmd(
    method: Annotated[str, typer.Argument(help="Method name (see above), e.g. sna, descriptors, sds.")],
    data: Annotated[Path, typer.Option(help="Dataset folder written by `vismpc collect` (classifier: the .npz of "
                                            "`vismpc dataset goals`).")],
    out: Annotated[Path, typer.Option(help="Checkpoint folder (keypoint methods: a folder with keypoints/ and "
                                           "dynamics/).")],
    preset: Annotated[str | None, typer.Option(help="Size/budget preset (default: the method's CPU one).")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="Config override key=value (dotted keys, e.g. "
                                                                    "train.steps=500).")] = None,
    steps: Annotated[int | None, typer.Option(min=1, help="Budget in optimiser steps (= --set train.steps).")] = None,
    epochs: Annotated[int | None, typer.Option(min=1, help="Budget in epochs (= --set train.epochs).")] = None,
    precision: Annotated[str | None, typer.Option(help="auto (bf16 where the hardware has it natively: AMX, "
                                                       "AVX512-BF16, CUDA; else fp32), fp32 or bf16.")] = None,
    descriptors: Annotated[Path | None, typer.Option(help="Descriptor checkpoint (ds, sds, wds, wsds).")] = None,
    camera: Annotated[str | None, typer.Option(help="The camera a video model or R sees (= --set model.camera; "
                                                    "the dataset's cameras: `vismpc dataset info`).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace a finished checkpoint of another configuration in --out "
                                                 "(kept until the new run finishes).")] = False,
    device: DeviceOption = "auto",
    seed: SeedOption = 0,
    old_model: Annotated[str | None, typer.Option("--model", hidden=True)] = None,
    old_method: Annotated[str | None, typer.Option("--method", hidden=True)] = None,
    old_time_limit: Annotated[float | None, typer.Option("--time-limit", hidden=True)] = None,
    old_loss: Annotated[str | None, typer.Option("--loss", hidden=True)] = None,
) -> None:
    from vismpc.config import parse_sets
    from vismpc.errors import ConfigError
    from vismpc.registry import get_method
    from vismpc.train import describe_training

    renamed = {"--model": (old_model, f"`vismpc train {old_model} ...`"),
               "--method": (old_method, f"`vismpc train {str(old_method).lower().replace('-', '')} ...`"),
               "--time-limit": (old_time_limit, "a budget in steps or epochs (--steps/--epochs; a safety cap is "
                                                "--set train.max_time_s=...)"),
               "--loss": (old_loss, f"--set loss.loss={old_loss}")}
    for option, (value, new) in renamed.items():
        if value is not None:
            raise ConfigError(f"`vismpc train {method} {option}` was renamed: use {new}")
    get_method(method)  # a renamed or unknown name fails before anything else
    overrides = {"train.device": device, "train.seed": seed, **parse_sets(set_)}
    if steps is not None:
        overrides.update({"train.steps": steps, "train.epochs": 0})
    if epochs is not None:
        overrides.update({"train.epochs": epochs, "train.steps": 0})
    if precision is not None:
        overrides["train.precision"] = precision
    if camera is not None:
        if method not in ("dna", "sna", "sna_all", "registration"):
            raise ConfigError(f"--camera is for the video models (dna, sna, sna_all) and registration, not {method}")
        overrides["model.camera"] = camera
    from vismpc.api import train_method

    result = train_method(method, data, out, preset, overrides, descriptors, overwrite=overwrite)
    typer.echo(f"wrote {result.path} ({describe_training(result.meta)}; TensorBoard: {result.path}/tensorboard)")
    metrics = {k: v for k, v in result.metrics.items() if isinstance(v, (int, float))}
    if metrics:
        typer.echo("best on validation: " + ", ".join(f"{k} {v:.4g}" for k, v in list(metrics.items())[:6]))
    if "foresight" in result.metrics:
        from vismpc.methods.video.foresight import describe_foresight

        typer.echo(describe_foresight(result.metrics["foresight"]))


def _pixel(text: str, name: str) -> tuple[float, float]:
    try:
        r, c = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise typer.BadParameter(f"{text!r} is not row,col", param_hint=name) from exc
    return r, c


@app.command()
def plan(
    model: Annotated[Path, typer.Option(help="Checkpoint folder of any world model: a video model (DNA or SNA) or a "
                                             "keypoint model (gt3d, ds, sds, wds, wsds, sds2d, transporter2d/3d, "
                                             "autoencoder).")] = Path("assets/demo/sna-angled"),
    start_pixel: Annotated[list[str] | None, typer.Option(help="Video models: designated pixel row,col in the model "
                                                               "camera's image (default for vismpc's scene: 30,40); "
                                                               "in the grasp scene once per view, front then side.")
                           ] = None,
    goal_pixel: Annotated[list[str] | None, typer.Option(help="Where that pixel should go, row,col (default for "
                                                              "vismpc's scene: 24,44); in the grasp scene once per "
                                                              "view.")] = None,
    out: Annotated[Path, typer.Option(help="GIF of the episode (video: predictions and designated-pixel heatmaps; "
                                           "keypoints: keypoints beside the goal image); with --show the PNG.")
                   ] = Path("runs/plan.gif"),
    seed: Annotated[int, typer.Option(help="Scene seed (keypoint models: keypoint task seed).")] = 5,
    planner: Annotated[str | None, typer.Option(help="Planner by name: cem, icem (ours: iCEM), mppi, random (random "
                                                     "shooting), gradient, uniform (random actions) or any "
                                                     "registered one; default: the method's (video: cem, "
                                                     "keypoints: mppi).")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="planner.FIELD=VALUE: a field of the planner's "
                                                                 "config (e.g. planner.population=100, "
                                                                 "planner.temperature=5); repeatable.")] = None,
    tracker: Annotated[str, typer.Option(help="How the designated pixel is found before each plan: propagation "
                                              "(the model's own prediction), registration (the registration "
                                              "network, to the start and the goal image: retrying), mil (OpenCV's "
                                              "tracker) or oracle (the simulator's truth).")] = "propagation",
    registration: Annotated[Path | None, typer.Option(help="Registration checkpoint (`vismpc train registration`; "
                                                          "default for vismpc's scene: the shipped "
                                                          "assets/demo/registration-angled; gym:<id>: one trained "
                                                          "on its data).")] = None,
    robot_pixel: Annotated[str | None, typer.Option(help="gym:<id>: the reach term's hook module:function, (env, "
                                                         "world) -> (robot, offset): the model's predicted robot "
                                                         "in pixels and the pushing spot's offset (see "
                                                         "docs/own_env.md).")] = None,
    goal_image: Annotated[Path | None, typer.Option(help="A PNG of the camera's view with the object at its goal; "
                                                         "--goal-pixel is clicked in it (registration uses "
                                                         "both images).")] = None,
    env: Annotated[str, typer.Option(help="vismpc's benchmark scene (angled), the gripper scene (grasp: a "
                                          "two-view model, `vismpc train sna --preset grasp`), or gym:<id> for "
                                          "any Gymnasium env with image observations (without options: those "
                                          "the model's dataset was collected with, found from any folder; an "
                                          "error if it is gone).")
                   ] = "angled",
    task: Annotated[str, typer.Option(help="grasp scene without pixels: the benchmark task sampled from --seed, "
                                           "relocate (object 0 to a table target 10-18 cm away) or lift (10 cm "
                                           "up); relocate_near / lift_near start the gripper beside object 0 "
                                           "(easier).")] = "relocate",
    plans: Annotated[int | None, typer.Option(min=1, help="MPC steps (video: each runs the plan's first action for 3 "
                                                          "real steps); default: the task's.")] = None,
    cost: Annotated[str | None, typer.Option(help="Video models' designated-pixel cost: expected (eq. 5, summed over "
                                                  "the plan; the default), goal_point (eq. 6) or expected_final (eq. "
                                                  "5 at the plan's last step only; ours, the gripper's benchmarks "
                                                  "use it).")] = None,
    reach: Annotated[float | None, typer.Option(min=0.0, help="Video models in vismpc's pusher scene (gym:<id>: "
                                                    "with --robot-pixel): weight of "
                                                    "the reach term (ours; 0: the paper's cost alone): the model's "
                                                    "predicted pusher is drawn to a spot behind the object, away "
                                                    "from its goal, so a pusher far from the object still plans a "
                                                    "way to it.")] = None,
    run_reflex: Annotated[bool, typer.Option(help="grasp scene: the robot keeps the grasp reflex while planned "
                                                  "(closes below 1.2 cm whatever the plan says; the rollouts "
                                                  "apply the same rule, as in the reflex data).")] = False,
    env_kwargs: EnvKwargsOption = None,
    image: ImageOption = "auto",
    proprio: ProprioOption = None,
    success_key: SuccessKeyOption = "success",
    distance_key: DistanceKeyOption = None,
    absolute_actions: AbsoluteOption = False,
    ground_truth: GroundTruthOption = None,
    ground_truth_bodies: BodiesOption = None,
    show: Annotated[bool, typer.Option(help="Only write the first camera image of the scene (--seed; both "
                                            "cameras for --env grasp) with a (row, col) grid to pick pixels "
                                            "from, as --out with .png (a .gif suffix becomes .png), and exit.")
                    ] = False,
    goal_images: Annotated[list[Path] | None, typer.Option(help="A folder of ~5 PNG/JPEG images of the camera "
                                                               "showing success (VF §5.4): plan with the goal "
                                                               "classifier instead of pixels; repeat for tasks done "
                                                               "one after another.")] = None,
    classifier: Annotated[Path, typer.Option(help="Goal classifier checkpoint (`vismpc train classifier`; default: "
                                                 "the shipped one, meta-trained on the benchmark's goal data).")
                          ] = Path("assets/benchmark/goals/classifier"),
    goal_scorer: Annotated[str, typer.Option(help="With --goal-images: caml (the meta-learned classifier, "
                                                  "adapted), scratch (trained from scratch on them) or distance "
                                                  "(pixel distance).")] = "caml",
    record: RecordOption = None,
    device: DeviceOption = "auto",
) -> None:
    """Plan one task in closed loop with any world model: Visual Foresight pushes a clicked pixel to a
    clicked goal; a keypoint model pushes the box to a goal image. A progress bar shows each MPC
    step; Ctrl-C or SIGTERM stops after the current step and still writes the GIF and the summary.
    In an external env with ground truth (--ground-truth, or recorded with the model's dataset) the
    summary gives the designated pixel's true distance beside the model's belief."""
    from vismpc import api
    from vismpc.api import SHIPPED_REGISTRATION
    from vismpc.viz import check_gif_path

    if run_reflex and env != "grasp":
        raise typer.BadParameter("the grasp reflex needs the gripper scene (--env grasp)", param_hint="--run-reflex")
    if show:
        out = out.with_suffix(".png") if out.suffix.lower() in (".gif", ".png", "") else out
        if out.suffix.lower() != ".png":
            raise typer.BadParameter(f"{out}: the --show picture is a PNG (end --out in .png or .gif)",
                                     param_hint="--out")
    else:
        check_gif_path(out)  # before the episode runs
    _check_record(record)
    spec = _gym_options(env, env_kwargs, image, proprio, success_key, distance_key, ground_truth_bodies,
                        absolute_actions, ground_truth)
    recorded = _uses_recorded_env(env_kwargs, image, proprio, distance_key, absolute_actions)
    if show:
        r = api.show_plan_scene(model, out, seed, env, spec, recorded)
        for note in r["notes"]:
            typer.echo(note)
        typer.echo(f"wrote {r['png']} (camera{'s' if len(r['cameras']) > 1 else ''} {', '.join(r['cameras'])}, "
                   f"{r['size'][0]}x{r['size'][1]}: give --start-pixel and --goal-pixel as row,col in it"
                   f"{', once per camera' if len(r['cameras']) > 1 else ''})")
        return
    options = _planner_options(set_)
    if goal_images:
        from vismpc.methods.classifier.sequence import GOAL_SCORERS

        if goal_scorer not in GOAL_SCORERS:  # before reading any image
            raise typer.BadParameter(f"unknown goal scorer {goal_scorer!r}: {', '.join(GOAL_SCORERS)}",
                                     param_hint="--goal-scorer")
    if env not in ("angled", "grasp") and spec is None:
        raise typer.BadParameter(f"{env!r}: plan runs vismpc's benchmark scene (angled), the gripper scene (grasp) "
                                 "or gym:<id>", param_hint="--env")
    start = [_pixel(p, "--start-pixel") for p in start_pixel or []]
    goal = [_pixel(p, "--goal-pixel") for p in goal_pixel or []]
    if len(start) != len(goal) and (env == "grasp" or spec is not None):
        raise typer.BadParameter("give as many --goal-pixel as --start-pixel", param_hint="--goal-pixel")
    camera = None  # goal images are of the benchmark scene's camera, checked against its size
    if (goal_image or goal_images) and env == "angled":
        from vismpc.serve.app import scene_size

        camera = scene_size()
    stop = _StopOnSignals()
    with stop:
        r = api.plan_checkpoint(
            model, out, scene=env if spec is None else "gym", env=spec, seed=seed, start_pixels=start,
            goal_pixels=goal, task=task, tracker=tracker,
            registration=registration if registration or spec is not None else SHIPPED_REGISTRATION,
            robot_pixel=robot_pixel,
            goal_image=None if goal_image is None else _read_rgb(goal_image, "--goal-image", camera),
            goal_images=[_read_goal_folder(f, camera) for f in goal_images] if goal_images else None,
            classifier=classifier, scorer=goal_scorer, device=device, record=record, hooks=[stop.flag],
            progress=True, recorded_env=recorded,
            changes={"plans": plans, "cost": cost, "run_reflex": run_reflex, "reach": reach, "planner": planner,
                     "planner_options": options or None})
    for note in r.get("notes", []):
        typer.echo(note)
    for warning in r.get("warnings", []):
        typer.echo(f"vismpc: warning: {warning}", err=True)
    typer.echo(r["summary"])
    if r.get("gif"):
        typer.echo(f"wrote {r['gif']}")
    if record is not None:
        typer.echo(f"wrote {record} (open it with `rerun {record}`)")
    if r.get("stopped"):
        print(f"vismpc: stopped by {r['stopped']} after {r.get('plans', 0)} MPC steps; the GIF and the figures "
              f"above are of the steps that ran", file=sys.stderr)
        sys.exit(130 if r["stopped"] == "SIGINT" else 143)


def _planner_options(items: list[str] | None) -> dict:
    """`--set planner.FIELD=VALUE` items -> {FIELD: value}; anything else is a usage error."""
    bad = [s for s in items or [] if not s.startswith("planner.")]
    if bad:
        raise typer.BadParameter(f"{bad[0]!r}: this command takes planner.FIELD=VALUE", param_hint="--set")
    return {k.removeprefix("planner."): v for k, v in _parse_overrides(items).items()}


class _StopOnSignals:
    """While entered, SIGINT and SIGTERM ask the running episode to stop after its current step
    (`flag`, a `vismpc.control.StopFlag` hook); a second signal interrupts at once."""

    def __init__(self) -> None:
        from vismpc.control import StopFlag

        self.flag, self.saved = StopFlag(), {}

    def _handle(self, signum, frame) -> None:
        import signal

        if self.flag.reason is not None:  # asked twice: stop now
            raise KeyboardInterrupt
        self.flag.stop(signal.Signals(signum).name)

    def __enter__(self):
        import signal

        for sig in (signal.SIGINT, signal.SIGTERM):
            self.saved[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        import signal

        for sig, handler in self.saved.items():
            signal.signal(sig, handler)


def _read_goal_folder(folder: Path, size: tuple[int, int] | None = None):
    """The images of a --goal-images folder as uint8 [K,h,w,3] (sorted by name), each of the camera's
    `size` when given, or a one-line error."""
    import numpy as np

    if not folder.is_dir():
        raise typer.BadParameter(f"{folder}: no such folder", param_hint="--goal-images")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not files:
        raise typer.BadParameter(f"{folder}: no PNG or JPEG images", param_hint="--goal-images")
    images = [_read_rgb(p, "--goal-images", size) for p in files]
    if len({im.shape for im in images}) > 1:
        raise typer.BadParameter(f"{folder}: the goal images differ in size", param_hint="--goal-images")
    return np.stack(images)


def _check_record(record: Path | None) -> None:
    """A recording path ends in .rrd and the Rerun SDK is installed: checked before any work."""
    if record is None:
        return
    if record.suffix != ".rrd":
        raise typer.BadParameter(f"{record}: a recording file ends in .rrd", param_hint="--record")
    from vismpc.serve.app import recording_available

    if not recording_available():
        raise typer.BadParameter("recordings need the Rerun SDK: pip install 'vismpc[record]'", param_hint="--record")


def _read_rgb(path: Path, name: str, size: tuple[int, int] | None = None):
    """A PNG/JPEG RGB image file as uint8 [h,w,3] of the camera's `size` (h, w) when given, or a
    one-line error: `vismpc.image_input.read_image`, the rule the page's uploads follow too."""
    from vismpc.errors import ConfigError
    from vismpc.image_input import read_image

    try:
        return read_image(path, "the goal image", size)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc), param_hint=name) from None


@app.command()
def evaluate(
    suite: Annotated[str, typer.Option(help="Benchmark suite: keypoints-push (ignored with --env gym:<id>).")] = \
        "keypoints-push",
    task: Annotated[str, typer.Option(help="top-down, angled, occlusions or mugs (the category task: held-out "
                                           "mug shapes).")] = "top-down",
    pairs: Annotated[int | None, typer.Option(min=1, help="Init/goal pairs (keypoints-push; paper: 200, the "
                                                          "default; fewer is labelled quick), or tasks drawn from "
                                                          "--task-sampler (gym:<id>; default 10).")] = None,
    steps: Annotated[int | None, typer.Option(min=1, help="MPC steps per pair (default: the paper's 30; gym:<id>: "
                                                          "15 plans of 3 env steps, the baselines acting the same "
                                                          "number of env steps).")] = None,
    task_start: Annotated[str, typer.Option(help="Init states: contact (once the random pusher reaches the object, "
                                            "the paper's displacement) or reset.")] = "contact",
    methods: Annotated[str, typer.Option(help="Comma-separated subset of GT-3D,DS,SDS,WDS,WSDS,SDS-2D and "
                                              "the baselines Transporter 2D,Transporter 3D,Autoencoder (quoted), "
                                              "or their `vismpc train` names (gt3d,sds,transporter2d,...).")] = \
        "GT-3D,DS,SDS,WDS,WSDS",
    models: Annotated[Path | None, typer.Option(help="Model cache (default runs/models/<task>).")] = None,
    image_size: Annotated[int, typer.Option(min=8, help="Camera images of the data and the evaluation (height = "
                                                         "width); another than 64 collects its own dataset and "
                                                         "models (runs/{data,models}/<task>-<N>px).")] = 64,
    out: Annotated[Path | None, typer.Option(help="Report prefix: writes <out>.json and <out>.md (default "
                                                  "runs/evaluate/keypoints_push; gym:<id>: runs/evaluate/<id>).")
                   ] = None,
    precision: Annotated[str, typer.Option(help="MPPI rollout precision: auto (bf16 where native), fp32 "
                                                "or bf16.")] = "auto",
    merge: Annotated[bool, typer.Option(help="Keep the other tasks already in <out>.json (one table per "
                                             "task).")] = False,
    workers: Annotated[int | None, typer.Option(min=1, help="Ray workers for collection and the closed-loop "
                                                "episodes (1: in this process; default 2, gym:<id> 1: its hooks "
                                                "must be importable by Ray's workers); results do not depend on "
                                                "it.")] = None,
    ray_address: Annotated[str | None, typer.Option(help="Run the workers on this Ray cluster.")] = None,
    record: Annotated[Path | None, typer.Option(help="Rerun recordings of pair 0 of each method: FILE.rrd becomes "
                                                     "FILE_<method>.rrd (keypoints in 2-D and 3-D, the planned "
                                                     "pusher path, costs; pip install 'vismpc[record]').")] = None,
    planner: Annotated[str | None, typer.Option(help="Planner by name (keypoints-push: the paper's mppi; gym:<id>: "
                                                     "the video model's cem; or icem, random, gradient, uniform, "
                                                     "any registered one).")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="planner.FIELD=VALUE: a field of the planner's "
                                                                 "config (e.g. planner.samples=500); repeatable.")
                    ] = None,
    env: Annotated[str | None, typer.Option(rich_help_panel=_EXTERNAL, help="gym:<id>: evaluate on your own env "
                                            "instead of a paper's suite: the --model video planner and the "
                                            "random, collection_policy and hold baselines on the same tasks, "
                                            "scored from its ground truth (--ground-truth). Without env options, "
                                            "those the model's dataset was collected with.")] = None,
    model: Annotated[Path | None, typer.Option(rich_help_panel=_EXTERNAL, help="gym:<id>: the video model "
                                               "checkpoint (`vismpc train sna --preset external`).")] = None,
    task_sampler: Annotated[str | None, typer.Option(rich_help_panel=_EXTERNAL, help="gym:<id>: tasks from a hook "
                                                     "module:function, (env, seed) -> {'designated': [P,2], "
                                                     "'goals': [P,2]} row,col pixels (optional 'options' for "
                                                     "env.reset), called after env.reset(seed); e.g. "
                                                     "vismpc.envs.ground_truth:random_object_goal.")] = None,
    start_pixel: Annotated[list[str] | None, typer.Option(rich_help_panel=_EXTERNAL, help="gym:<id>: a designated "
                                                          "pixel row,col in the scene of --seed (repeatable; each "
                                                          "with its --goal-pixel is one task).")] = None,
    goal_pixel: Annotated[list[str] | None, typer.Option(rich_help_panel=_EXTERNAL, help="gym:<id>: where that "
                                                         "pixel should go, row,col.")] = None,
    success_px: Annotated[float | None, typer.Option(rich_help_panel=_EXTERNAL, help="gym:<id>: success is the "
                                                     "env's info 'success' where it reports one, else the final "
                                                     "distance within this many pixels (default: a tenth of the "
                                                     "image's shorter side).")] = None,
    tracker: Annotated[str, typer.Option(rich_help_panel=_EXTERNAL, help="gym:<id>: how the video row finds the "
                                         "designated pixel before each plan: propagation (the model's own "
                                         "prediction) or registration (retrying: --registration re-finds it in "
                                         "the real image) or mil.")] = "propagation",
    registration: Annotated[Path | None, typer.Option(rich_help_panel=_EXTERNAL, help="gym:<id>: the "
                                                      "registration network for --tracker registration, trained "
                                                      "on the env's data (`vismpc train registration`).")] = None,
    reach: Annotated[float | None, typer.Option(min=0.0, rich_help_panel=_EXTERNAL, help="gym:<id>: weight of the "
                                                "reach term (with --robot-pixel; default 0).")] = None,
    robot_pixel: Annotated[str | None, typer.Option(rich_help_panel=_EXTERNAL, help="gym:<id>: the reach term's "
                                                    "hook module:function, (env, world) -> (robot, offset) (see "
                                                    "docs/own_env.md).")] = None,
    env_kwargs: EnvKwargsOption = None,
    image: ImageOption = "auto",
    proprio: ProprioOption = None,
    success_key: SuccessKeyOption = "success",
    distance_key: DistanceKeyOption = None,
    ground_truth: GroundTruthOption = None,
    ground_truth_bodies: BodiesOption = None,
    absolute_actions: AbsoluteOption = False,
    device: DeviceOption = "auto",
    seed: SeedOption = 0,
) -> None:
    """Run a paper's benchmark end to end (collect, train, closed-loop MPC) and write its table; or,
    with --env gym:<id>, a closed-loop suite on your own env: the --model video planner beside the
    random, collection_policy and hold baselines, each row's success rate, true gain toward the
    goal, the belief's error and plan time from the env's ground truth."""
    from vismpc.errors import ConfigError

    if precision not in ("auto", "fp32", "bf16"):
        raise ConfigError(f"unknown precision {precision!r}: auto, fp32 or bf16")
    if env is not None:
        keypoint_only = [n for n, v in (("--task", task != "top-down"), ("--task-start", task_start != "contact"),
                                        ("--methods", methods != "GT-3D,DS,SDS,WDS,WSDS"), ("--models", models),
                                        ("--image-size", image_size != 64), ("--merge", merge),
                                        ("--record", record)) if v]
        if keypoint_only:
            raise ConfigError(f"{', '.join(keypoint_only)}: only for --suite keypoints-push, not --env {env}")
        _evaluate_env(env, model, out, pairs, steps, planner, set_, precision, task_sampler, start_pixel, goal_pixel,
                      success_px, (env_kwargs, image, proprio, success_key, distance_key, ground_truth_bodies,
                                   absolute_actions, ground_truth), workers or 1, ray_address, device, seed,
                      (tracker, registration, reach, robot_pixel))
        return
    external = [n for n, v in (("--model", model), ("--task-sampler", task_sampler), ("--start-pixel", start_pixel),
                               ("--goal-pixel", goal_pixel), ("--success-px", success_px),
                               ("--tracker", tracker != "propagation"), ("--registration", registration),
                               ("--reach", reach), ("--robot-pixel", robot_pixel)) if v]
    if external:
        raise ConfigError(f"{', '.join(external)}: only with --env gym:<id>")
    _gym_options("keypoints-push", env_kwargs, image, proprio, success_key, distance_key, ground_truth_bodies,
                 absolute_actions, ground_truth)  # env options without --env: one line
    from vismpc.evaluate.keypoints_suite import KeypointsPushSuite, run_suite, write_reports

    if suite != "keypoints-push":
        raise ConfigError(f"unknown suite {suite!r}: keypoints-push")
    _check_record(record)
    out = out or Path("runs/evaluate/keypoints_push")
    cfg = KeypointsPushSuite(task=task, n_pairs=pairs or 200, task_start=task_start,
                             **({"mpc_steps": steps} if steps else {}),
                             methods=tuple(methods.split(",")),
                             models_dir=str(models) if models else None, precision=precision, device=device,
                             seed=seed, workers=workers or 2, ray_address=ray_address, image_size=image_size,
                             record=None if record is None else str(record), planner=planner or "mppi",
                             planner_options=tuple(_planner_options(set_).items()))
    write_reports([run_suite(cfg, out.parent / f"{out.name}_{task}")], out, merge=merge)
    typer.echo(out.with_suffix(".md").read_text())


def _evaluate_env(env: str, model: Path | None, out: Path | None, tasks: int | None, steps: int | None,
                  planner: str | None, set_: list[str] | None, precision: str, sampler: str | None,
                  start_pixel: list[str] | None, goal_pixel: list[str] | None, success_px: float | None,
                  env_options: tuple, workers: int, ray_address: str | None, device: str, seed: int,
                  video: tuple = ("propagation", None, None, None)) -> None:
    """`vismpc evaluate --env gym:<id>`: parses its options, runs `api.evaluate_env`, prints the table.
    `video`: the video row's tracker, registration network, reach weight and robot-pixel hook."""
    import re

    from vismpc import api
    from vismpc.envs.adapters import is_gym_name

    if not is_gym_name(env):
        raise typer.BadParameter(f"{env!r}: evaluate runs your own env as gym:<id> (vismpc's scenes: --suite)",
                                 param_hint="--env")
    if model is None:
        raise typer.BadParameter("give the video model to evaluate (a `vismpc train sna` checkpoint)",
                                 param_hint="--model")
    env_kwargs, image, proprio, _, distance_key, _, absolute_actions, _ = env_options
    spec = _gym_options(env, *env_options)
    recorded = _uses_recorded_env(env_kwargs, image, proprio, distance_key, absolute_actions)
    start = [_pixel(p, "--start-pixel") for p in start_pixel or []]
    goal = [_pixel(p, "--goal-pixel") for p in goal_pixel or []]
    if len(start) != len(goal):
        raise typer.BadParameter("give as many --goal-pixel as --start-pixel", param_hint="--goal-pixel")
    if tasks is not None and not sampler:
        raise typer.BadParameter("--pairs counts the tasks of --task-sampler (pixel pairs: one task each)",
                                 param_hint="--pairs")
    out = out or Path("runs/evaluate") / re.sub(r"[^A-Za-z0-9_-]+", "_", spec.id)
    tracker, registration, reach, robot_pixel = video
    changes = {"plans": steps, "planner": planner, "planner_options": _planner_options(set_) or None,
               "precision": precision, "tracker": tracker, "reach": reach,
               "registration": None if registration is None else str(registration)}
    r = api.evaluate_env(model, spec, out, sampler=sampler, start_pixels=start, goal_pixels=goal,
                         tasks=tasks or 10, seed=seed, changes=changes, success_px=success_px, workers=workers,
                         ray_address=ray_address, device=device, recorded_env=recorded, robot_pixel=robot_pixel)
    for note in r["notes"]:
        typer.echo(note)
    typer.echo(Path(r["written"][1]).read_text())
    typer.echo(f"wrote {', '.join(r['written'])}")


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/demo"),
    episodes: Annotated[int, typer.Option(min=1, help="Episodes to collect for the dataset part.")] = 8,
    workers: Annotated[int, typer.Option(min=1, help="Parallel collection workers.")] = 2,
    steps: Annotated[int | None, typer.Option(min=1, help="Closed-loop MPC steps of the keypoint demo (default: "
                                                          "the paper's 30).")] = None,
    models: Annotated[Path | None, typer.Option(help="SDS model folder (default: the shipped one).")] = None,
    retrain: Annotated[bool, typer.Option(help="Train small models instead of using the shipped ones.")] = False,
    method: Annotated[str, typer.Option(help="keypoints, video or both.")] = "both",
    tracker: Annotated[str, typer.Option(help="Video demo: how the designated pixel is found before each plan "
                                              "(propagation, registration, mil or oracle; see `vismpc plan`).")
                       ] = "propagation",
    seed: SeedOption = 0,
) -> None:
    """The main job: collect a little data, then push the box to a goal image with SDS keypoints + MPPI."""
    import shutil

    from vismpc.api import check_keypoint_models, keypoint_demo, video_demo, video_demo_models
    from vismpc.data.collect import collect as run_collect
    from vismpc.errors import ConfigError
    from vismpc.viz import tile_episode, write_gif

    if method not in ("keypoints", "video", "both"):
        raise ConfigError(f"unknown demo method {method!r}: keypoints, video or both")
    from vismpc.methods.video.tracking import TRACKERS

    if tracker not in TRACKERS:
        raise ConfigError(f"unknown tracker {tracker!r}: choose one of {', '.join(TRACKERS)}")
    if method in ("keypoints", "both"):
        check_keypoint_models(models)  # before any work: a user's folder is never trained into
    out.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(out / "dataset.zarr", ignore_errors=True)  # the demo's own scratch data: always fresh
    store = run_collect("top-down", out / "dataset.zarr", episodes, 40, workers, seed)
    _print_info(store.info())
    typer.echo(f"wrote {write_gif(out / 'episode0.gif', tile_episode(store.episode(0), store.camera_names))}")
    if method in ("keypoints", "both"):
        result = keypoint_demo(out, models, seed, **({"steps": steps} if steps else {}), retrain=retrain)
        (ic, ia), (fc, fa) = result["initial_error"], result["final_error"]
        typer.echo(f"keypoint MPC ({result['models']}): object pose error {ic:.1f} cm / {ia:.1f} deg -> "
                   f"{fc:.1f} cm / {fa:.1f} deg in {result['plans']} steps ({result['plan_ms']:.0f} ms per plan)\n"
                   f"wrote {result['gif']}")
    if method in ("video", "both"):
        r = video_demo(video_demo_models(out, retrain), out / "video_mpc.gif", tracker=tracker)
        typer.echo(f"video MPC (SNA + CEM, {tracker}): designated pixel {r['start_dist_px']:.1f} px -> "
                   f"{r['final_dist_px']:.1f} px "
                   f"from its goal ({1000 * r['plan_time_s']:.0f} ms per plan)\nwrote {r['gif']}")


@app.command()
def serve(
    port: Annotated[int, typer.Option(min=1, max=65535, help="Port of the page.")] = 8765,
    host: Annotated[str, typer.Option(help="Address to bind: 127.0.0.1 (this machine only). Another address "
                                           "serves the page to the network: only on a network you trust.")
                    ] = "127.0.0.1",
    models: Annotated[list[Path] | None, typer.Option(help="Folders searched for models (repeatable; default: the "
                                                           "project's assets/ and runs/). The page reaches no other "
                                                           "files.")] = None,
    out: Annotated[Path, typer.Option(help="Where each run writes episode.gif, episode.json (and episode.rrd).")
                   ] = Path("runs/serve"),
    record: Annotated[bool, typer.Option(help="Tick 'record a Rerun file' by default (needs vismpc[record]).")
                      ] = True,
    device: DeviceOption = "auto",
) -> None:
    """A browser page: pick a scene, click designated and goal pixels (or pick a keypoint goal image),
    press run and watch the plans, predictions and distances live; download the GIF, JSON and recording."""
    from vismpc.serve import serve as run_server

    for folder in models or []:
        if not folder.is_dir():
            raise typer.BadParameter(f"{folder}: no such folder", param_hint="--models")
    if host not in ("127.0.0.1", "localhost", "::1"):
        typer.echo(f"vismpc: warning: serving on {host}: anyone who reaches it can run episodes", err=True)
    typer.echo(f"vismpc serve: open http://{'127.0.0.1' if host == '0.0.0.0' else host}:{port}/ (Ctrl-C stops)")
    run_server(host, port, [m.resolve() for m in models] if models else None, out.resolve(), device, record)


def _show_warning(message, category, filename, lineno, file=None, line=None, _default=None) -> None:
    """vismpc's own warnings as one line on stderr; others as Python prints them."""
    from vismpc.errors import VismpcWarning

    if issubclass(category, VismpcWarning):
        print(f"vismpc: warning: {message}", file=sys.stderr)
    else:
        _default(message, category, filename, lineno, file, line)


_SIGNALLED = {"name": None}


def _catch_sigterm():
    """Makes SIGTERM stop the command like Ctrl-C (KeyboardInterrupt, noted in `_SIGNALLED`, so that
    `main` prints its one line and exits 143); returns the handler it replaced (None off the main thread)."""
    import signal

    def handle(signum, frame) -> None:
        _SIGNALLED["name"] = "SIGTERM"
        raise KeyboardInterrupt

    _SIGNALLED["name"] = None
    try:
        return signal.signal(signal.SIGTERM, handle)
    except ValueError:  # not the main thread
        return None


def _exit_now(code: int) -> None:
    """Exit with `code` after the exit handlers (Ray's shutdown among them); ends the process, so only
    for the command line's signal paths. Not `sys.exit`: after a KeyboardInterrupt raised inside some
    imports, CPython may end the process by SIGINT instead."""
    import atexit
    import os
    import signal

    try:  # a second Ctrl-C or SIGTERM while the handlers run ends the process at once, quietly
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: os._exit(code))
    except ValueError:  # not the main thread
        pass
    try:
        atexit._run_exitfuncs()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def main() -> None:
    """Entry point: runs the app, turning user errors into one line on stderr and a non-zero exit."""
    import functools
    import warnings

    warnings.showwarning = functools.partial(_show_warning, _default=warnings.showwarning)
    previous = _catch_sigterm()
    try:
        if app(standalone_mode=False) == 130:  # typer's answer to a KeyboardInterrupt in a command
            raise KeyboardInterrupt
    except Exit as exc:
        sys.exit(exc.exit_code)
    except Abort:
        print("vismpc: aborted", file=sys.stderr)
        sys.exit(130)
    except TyperException as exc:  # usage errors: unknown option, bad value, missing argument
        if _DEBUG["on"]:
            raise
        message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
        print(f"vismpc: error: {message}", file=sys.stderr)
        sys.exit(getattr(exc, "exit_code", 2))
    except VismpcError as exc:
        if _DEBUG["on"]:
            raise
        print(f"vismpc: error: {exc}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        if _SIGNALLED["name"] == "SIGTERM":
            print("vismpc: stopped by SIGTERM (finished work so far is kept)", file=sys.stderr)
            _exit_now(143)
        print("vismpc: interrupted", file=sys.stderr)
        _exit_now(130)
    except OSError as exc:  # disk full, permissions, a path under a file: what the system said, about which path
        if _DEBUG["on"]:
            raise
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        print(f"vismpc: error: {where}{exc.strerror or exc} (finished work so far is kept; "
              f"rerun with --debug for the traceback)", file=sys.stderr)
        sys.exit(1)
    except Exception as exc:  # the last resort: never a traceback without --debug
        if _DEBUG["on"]:
            raise
        command = next((a for a in sys.argv[1:] if not a.startswith("-")), "vismpc")
        print(f"vismpc: error: {command} failed unexpectedly: {type(exc).__name__}: {exc} "
              f"(rerun with --debug for the traceback)", file=sys.stderr)
        sys.exit(1)
    finally:
        if previous is not None:  # a second SIGTERM while shutting down ends the process at once
            import signal

            signal.signal(signal.SIGTERM, previous)
