"""Closed-loop evaluation of latent-goal pushing (Keypoints into the Future §9.2).

For each task (an init/goal pair from `vismpc.envs.tasks.sample_task`) the env is reset to the goal
state to encode the goal latent from its observation, then `vismpc.control.run_episode` runs MPC
(MPPI by default, with the model's latent L2 cost) for `mpc_steps` real steps from the initial
state. Pose errors come from simulator ground truth in the env's info, which only the evaluation
reads; world models get observations. The GT-3D baseline reads the simulator's object points
through the `GroundTruthPoints` wrapper, which only it gets. Tasks can run on Ray workers
(`workers`, `ray_address`); task i's planner is seeded with `seed + i`, so the results do not
depend on the worker count. Run the GT-3D baseline end to end with
`python -m vismpc.evaluate.keypoints_push --help`. One task's episode is `vismpc.mpc.run_pose_task`.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from vismpc.actions import ActionSpec
from vismpc.control import Cost, GoalConditionedWorldModel
from vismpc.envs import TabletopPushEnv, make_env
from vismpc.envs.tabletop import quat_to_mat
from vismpc.envs.tasks import PushTask, sample_task
from vismpc.methods.keypoints.world import KeypointModelFactory
from vismpc.mpc import KEYPOINT, KEYPOINT_STEPS, PlanSettings, PoseTaskResult, make_controller, run_pose_task, wrap_env
from vismpc.parallel import gpu_share, parallel_map


class WorldModelFactory(Protocol):
    """Builds the world model to evaluate for an env (called once per worker, so it should hold
    checkpoint paths, not loaded models). `ground_truth`: the model reads simulator ground truth
    (GT-3D), so the env is wrapped in `GroundTruthPoints`; False for models that learn from pixels."""

    ground_truth: bool

    def __call__(self, env: TabletopPushEnv) -> GoalConditionedWorldModel: ...


class TaskRunner:
    """One worker's evaluation: an env and the world model, built once; `runner((i, task))` runs
    task i (a PushTask, or a `sample_task` seed sampled with `task_start`) with the planner of
    `settings` seeded `seed + i`. Tasks with i < `gifs` also return the `KeypointOverlay` GIF frames."""

    def __init__(self, env_name: str, factory: WorldModelFactory, mpc_steps: int, settings: PlanSettings,
                 seed: int, cost: Cost | None, record_frames: bool, env_overrides: dict, device: str,
                 task_start: str, gifs: int, record: str | None = None) -> None:
        self.base = make_env(env_name, **env_overrides)
        self.env = wrap_env(self.base, factory.ground_truth)
        self.model = factory(self.base)
        self.cost = cost or self.model.default_cost()
        self.spec = ActionSpec.from_space(self.env.action_space)
        self.mpc_steps, self.settings, self.seed, self.device = mpc_steps, settings, seed, device
        self.record_frames, self.task_start, self.gifs, self.record = record_frames, task_start, gifs, record

    def __call__(self, job: tuple[int, int | PushTask]) -> PoseTaskResult:
        from vismpc.methods.keypoints.viz import episode_overlay

        i, task = job
        task = task if isinstance(task, PushTask) else sample_task(self.base, int(task), start=self.task_start)
        controller = make_controller(self.model, replace(self.settings, seed=self.seed + i), self.spec, self.cost,
                                     self.device)
        overlay = episode_overlay(self.model, self.base.camera_params()[0]) if i < self.gifs else None
        hooks = [overlay] if overlay else []
        if self.record is not None and i == 0:
            from vismpc.methods.keypoints.viz import record_views
            from vismpc.recording import RerunRecorder

            hooks.append(RerunRecorder(self.record, record_views(self.model, self.base.camera_params()[0]),
                                       app_id="vismpc-evaluate"))
        result = run_pose_task(self.env, controller, self.model, task, self.mpc_steps, hooks, self.record_frames)
        result.overlay = overlay.frames if overlay else None
        return result


def evaluate_method(env_name: str, world_model_factory: WorldModelFactory, tasks: Sequence[int | PushTask],
                    mpc_steps: int = KEYPOINT_STEPS, settings: PlanSettings | None = None, seed: int = 0,
                    cost: Cost | None = None, record_frames: bool = False, env_overrides: dict | None = None,
                    device: str | torch.device = "cpu", progress: bool = False, task_start: str = "contact",
                    gifs: int = 0, workers: int = 1, ray_address: str | None = None,
                    record: str | None = None) -> list[PoseTaskResult]:
    """Closed-loop MPC on each task (a `sample_task` seed, sampled with `task_start`, or a PushTask)
    with the model's default cost (or `cost`) and the planner of `settings` (default
    `vismpc.mpc.KEYPOINT`: the paper's MPPI); task i's planner is seeded with `seed + i`.

    world_model_factory(env) -> a GoalConditionedWorldModel (see `WorldModelFactory`); `workers` > 1
    or a `ray_address` runs the tasks on Ray workers, each building its own env and model. `gifs`:
    the first that many tasks also return annotated frames (`TaskResult.overlay`); `record`: a `.rrd`
    file for the Rerun recording of task 0.
    """
    make_runner = partial(TaskRunner, env_name, world_model_factory, mpc_steps, settings or KEYPOINT, seed,
                          cost, record_frames, dict(env_overrides or {}), str(device), task_start, gifs, record)
    return parallel_map(make_runner, list(enumerate(tasks)), workers, ray_address,
                        progress=f"mpc {env_name}" if progress else None, gpus_per_worker=gpu_share(device, workers))


def summarize(results: Sequence[PoseTaskResult]) -> dict:
    """Means over tasks of the initial and final errors (cm, deg) and of planning time."""
    init, final = np.array([r.init_error for r in results]), np.array([r.final_error for r in results])
    return {"tasks": len(results), "init_cm": float(init[:, 0].mean()), "init_deg": float(init[:, 1].mean()),
            "final_cm": float(final[:, 0].mean()), "final_deg": float(final[:, 1].mean()),
            "final_cm_median": float(np.median(final[:, 0])), "final_deg_median": float(np.median(final[:, 1])),
            "plan_time_s": float(np.mean([r.plan_time_s for r in results]))}


def tracking_error_cm(keypoints: np.ndarray, object_pose: np.ndarray) -> np.ndarray:
    """How well keypoints `[N,K,3]` (world, m) follow fixed points of the object whose simulator
    pose is `object_pose [N,7]`: per keypoint, the median distance in cm of its object-frame
    position from its median object-frame position, `[K]`. Evaluation only (reads ground truth)."""
    rot = np.stack([quat_to_mat(q) for q in object_pose[:, 3:7]])  # [N,3,3] world_from_object
    local = np.einsum("nji,nkj->nki", rot, keypoints - object_pose[:, None, :3])
    return 100.0 * np.median(np.linalg.norm(local - np.median(local, axis=0), axis=-1), axis=0)


# ---- GT-3D end to end ---------------------------------------------------------------------------
def gt3d_factory(checkpoint: str | Path, precision: str = "fp32", device: str | torch.device = "cpu"
                 ) -> KeypointModelFactory:
    """A factory of the GT-3D world model from a dynamics checkpoint."""
    return KeypointModelFactory(Path(checkpoint), precision=precision, device=str(device))


def train_gt3d(dataset: str | Path, out: str | Path, training=None, progress: bool = True) -> dict:
    """Trains the GT-3D dynamics on an EpisodeStore into `out` (the `cpu` preset by default); returns meta."""
    from vismpc.data.store import EpisodeStore
    from vismpc.methods.keypoints.dynamics import PRESETS, gt3d_arrays, train_dynamics

    data = gt3d_arrays(EpisodeStore.open(dataset))
    return train_dynamics(data, out, training or PRESETS.make("cpu"), progress=progress,
                          extra_config={"method": "GT-3D"}).meta


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Train (optional) and evaluate the GT-3D keypoint dynamics in closed loop.")
    p.add_argument("--model", required=True, help="dynamics checkpoint folder")
    p.add_argument("--train", help="dataset to train on first (an EpisodeStore path)")
    p.add_argument("--env", default="top-down")
    p.add_argument("--tasks", type=int, default=10, help="task seeds 0..n-1")
    p.add_argument("--steps", type=int, default=KEYPOINT_STEPS)
    p.add_argument("--temperature", type=float, default=10.0, help="MPPI's γ (weights e^{-γ cost})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--precision", default="fp32")
    p.add_argument("--out", help="write per-task results and the summary as JSON here")
    p.add_argument("--workers", type=int, default=1, help="Ray workers for the episodes (1: in this process)")
    p.add_argument("--ray-address", help="run the workers on this Ray cluster")
    a = p.parse_args(argv)
    if a.train:
        train_gt3d(a.train, a.model)
    start = time.perf_counter()
    results = evaluate_method(a.env, gt3d_factory(a.model, a.precision), list(range(a.tasks)), a.steps,
                              KEYPOINT.with_planner("mppi", {"temperature": a.temperature}), a.seed, progress=True,
                              workers=a.workers,
                              ray_address=a.ray_address)
    summary = {**summarize(results), "wall_s": time.perf_counter() - start}
    print(json.dumps(summary, indent=2))
    if a.out:
        Path(a.out).write_text(json.dumps({"summary": summary, "tasks": [r.to_dict() for r in results]}, indent=2))


if __name__ == "__main__":
    main()
