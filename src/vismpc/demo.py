"""The main job's closed-loop part: a small SDS keypoint model pushes the box to a goal image.

Uses the small models shipped in `assets/demo/top-down-sds` (trained by this project's benchmark,
`benchmarks/keypoints_push.py`) or, when they are missing or `retrain` is set, trains small ones
(about 5 minutes on 2 cores) under the output folder and reuses them on the next run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vismpc.viz import upscale, write_gif

SHIPPED = Path(__file__).resolve().parents[2] / "assets" / "demo" / "top-down-sds"
SHIPPED_VIDEO = SHIPPED.parent / "sna-angled"  # the "small" preset SNA (32x32) trained on the benchmark scene


def _has_models(folder: Path) -> bool:
    return all((folder / p / "model.safetensors").exists() for p in ("descriptors", "keypoints", "dynamics"))


def train_small_sds(folder: Path, data: Path, progress: bool = True) -> Path:
    """Collects 150 episodes, trains descriptors and SDS dynamics with short time caps, into folder."""
    from vismpc.data.collect import collect
    from vismpc.evaluate.keypoints_suite import train_method
    from vismpc.methods.keypoints.descriptors import DescriptorTrainConfig, load_descriptor_net, train_descriptors
    from vismpc.methods.keypoints.dynamics import DynamicsConfig

    store = collect("top-down", data, 150, 40, workers=2, seed=0, progress=progress)
    train_descriptors(data, folder / "descriptors", train_config=DescriptorTrainConfig(time_limit_s=150.0),
                      progress=progress)
    net, cfg = load_descriptor_net(folder / "descriptors")
    train_method(store, "SDS", folder, DynamicsConfig.cpu_preset(max_time_s=150.0), net, cfg["train"]["eta"],
                 progress=progress)
    return folder


def keypoint_demo(out: Path, models: Path | None = None, seed: int = 0, steps: int = 30, retrain: bool = False,
                  progress: bool = True) -> dict:
    """Runs one init/goal task with MPPI on SDS keypoints; writes keypoints_mpc.gif; returns errors."""
    from vismpc.actions import ActionSpec
    from vismpc.control import MPCController
    from vismpc.envs import make_env
    from vismpc.envs.tasks import sample_task
    from vismpc.evaluate.keypoint_viz import record_episode
    from vismpc.methods.keypoints.descriptors import load_descriptor_net
    from vismpc.methods.keypoints.world import KeypointWorldModel
    from vismpc.methods.keypoints.keypoint_sets import DescriptorKeypointEncoder, ReferenceDescriptors
    from vismpc.planning import MPPIConfig, MPPIPlanner

    folder = models or (SHIPPED if _has_models(SHIPPED) and not retrain else out / "models")
    if not _has_models(folder):
        train_small_sds(folder, out / "train_data.zarr", progress)
    net, _ = load_descriptor_net(folder / "descriptors")
    ref = ReferenceDescriptors.load(folder / "keypoints")
    env = make_env("top-down")
    model = KeypointWorldModel.from_checkpoint(folder / "dynamics", DescriptorKeypointEncoder(net, ref, env.camera_params()),
                                               precision="bf16")
    task = sample_task(env, seed=20_000 + seed, start="reset")  # a short push: the demo's 30 steps
    planner = MPPIPlanner(ActionSpec.from_space(env.action_space), MPPIConfig(), seed=seed)
    controller = MPCController(model, model.default_cost(), planner, context=model.context)
    frames, final = record_episode(env, model, controller, task, steps)
    goal = upscale(np.asarray(task.goal_obs["rgb"][env.camera_names[0]]), frames.shape[1] // env.config.height)
    gap = np.full((frames.shape[1], 4, 3), 255, np.uint8)
    frames = np.stack([np.concatenate([f, gap, goal], axis=1) for f in frames])
    gif = write_gif(out / "keypoints_mpc.gif", frames)
    env.close()
    return {"gif": str(gif), "models": str(folder), "initial_error": task.displacement(), "final_error": final,
            "plan_ms": 1000 * float(np.mean(controller.plan_times_s if hasattr(controller, "plan_times_s")
                                           else [s.plan_time_s for s in controller.steps]))}


def video_demo_models(out: Path, retrain: bool = False, progress: bool = True) -> Path:
    """The SNA checkpoint for the video demo: the shipped one, or a small one trained under out."""
    if (SHIPPED_VIDEO / "model.safetensors").exists() and not retrain:
        return SHIPPED_VIDEO
    folder = out / "models" / "sna"
    if not (folder / "model.safetensors").exists():
        from vismpc.data.collect import collect
        from vismpc.evaluate.video_push import ENV_NAME, ENV_OVERRIDES
        from vismpc.methods.video.model import VideoConfig, train_video

        collect(ENV_NAME, out / "video_data.zarr", 200, 30, workers=2, env_overrides=ENV_OVERRIDES, progress=progress)
        train_video(out / "video_data.zarr", folder, VideoConfig.preset("small", model="sna", steps=600), progress=progress)
    return folder
