"""Closed-loop evaluation of latent-goal pushing (Keypoints into the Future §9.2).

For each task (an init/goal pair from `vismpc.envs.tasks.sample_task`) the env is put in the goal
state to encode the goal latent, reset to the initial state, and MPC (MPPI by default, with the
latent L2 cost) runs for `mpc_steps` real steps. Pose errors come from simulator ground truth.

Observations passed to world models carry the env info under `obs["info"]`; only ground-truth
baselines (GT-3D) may read it. Run the GT-3D baseline end to end with
`python -m vismpc.evaluate.keypoints_push --help`.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from vismpc.actions import ActionSpec
from vismpc.control import Cost, MPCController
from vismpc.costs import LatentL2Cost
from vismpc.envs import TabletopPushEnv, make_env
from vismpc.envs.tabletop import quat_to_mat
from vismpc.envs.tasks import PushTask, pose_error, sample_task
from vismpc.planning import MPPIConfig, MPPIPlanner

WorldModelFactory = Callable[[TabletopPushEnv], object]  # env -> world model with encode_goal(obs)


@dataclass
class TaskResult:
    """One task's outcome: errors (cm, deg) of the initial and final object pose to the goal, the
    error after every step `[T,2]`, mean planning time, and optional first-camera frames."""

    seed: int
    init_error: tuple[float, float]
    final_error: tuple[float, float]
    step_errors: list[tuple[float, float]]
    plan_time_s: float
    frames: list[np.ndarray] = field(default_factory=list)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("frames")
        return d


def observe_env(env: TabletopPushEnv) -> dict:
    """The env's observation of its current state, with the ground-truth info under 'info'
    (built from the env's public sensing API, so it works right after `set_state`)."""
    obs = {"rgb": {c: env.render_camera(c, "rgb") for c in env.camera_names},
           "robot": env.pusher_state().astype(np.float32)}
    if env.config.depth:
        obs["depth"] = {c: env.render_camera(c, "depth") for c in env.camera_names}
    obs["info"] = {"object_pose": env.object_poses(), "object_points": env.object_points(),
                   "pusher": env.pusher_state()[:2].copy()}
    return obs


def _with_info(obs: dict, info: dict) -> dict:
    return {**obs, "info": info}


def run_task(env: TabletopPushEnv, controller: MPCController, goal_fn: Callable[[dict], torch.Tensor],
             task: PushTask, mpc_steps: int, record_frames: bool = False, obj: int = 0) -> TaskResult:
    """Encodes the goal from the goal state, then runs MPC from the initial state for `mpc_steps`."""
    env.set_state(task.goal_state)
    goal = goal_fn(observe_env(env))
    env.set_state(task.init_state)
    obs = observe_env(env)
    controller.reset()
    errors, frames = [], []
    for _ in range(mpc_steps):
        if record_frames:
            frames.append(obs["rgb"][env.camera_names[0]])
        action = controller.act(obs, goal)
        step_obs, _, _, _, info = env.step(action)
        obs = _with_info(step_obs, info)
        errors.append(pose_error(info["object_pose"][obj], task.goal_pose[obj]))
    if record_frames:
        frames.append(obs["rgb"][env.camera_names[0]])
    final = errors[-1] if errors else task.displacement(obj)
    return TaskResult(task.seed, task.displacement(obj), final, errors,
                      float(np.mean([s.plan_time_s for s in controller.steps])) if controller.steps else 0.0, frames)


def evaluate_method(env_name: str, world_model_factory: WorldModelFactory, tasks: Sequence[int | PushTask],
                    mpc_steps: int = 30, planner_config: MPPIConfig | None = None, seed: int = 0,
                    cost: Cost | None = None, record_frames: bool = False, env_overrides: dict | None = None,
                    device: str | torch.device = "cpu", progress: bool = False,
                    task_start: str = "contact") -> list[TaskResult]:
    """Closed-loop MPPI + latent L2 on each task (a `sample_task` seed, sampled with `task_start`,
    or a PushTask).

    world_model_factory(env) -> a WorldModel with `encode_goal(obs) -> [D]` and, optionally,
    `context` (observations per `observe`) and `default_cost()` (used when `cost` is None;
    otherwise LatentL2Cost). The planner of task i is seeded with `seed + i`.
    """
    env = make_env(env_name, **(env_overrides or {}))
    model = world_model_factory(env)
    cost = cost or (model.default_cost() if hasattr(model, "default_cost") else LatentL2Cost())
    spec = ActionSpec.from_space(env.action_space)
    results = []
    for i, task in enumerate(tqdm(tasks, desc=f"mpc {env_name}", unit="task", disable=not progress)):
        task = task if isinstance(task, PushTask) else sample_task(env, int(task), start=task_start)
        planner = MPPIPlanner(spec, planner_config or MPPIConfig(), device=device, seed=seed + i)
        controller = MPCController(model, cost, planner, context=getattr(model, "context", 1))
        results.append(run_task(env, controller, model.encode_goal, task, mpc_steps, record_frames))
    env.close()
    return results


def summarize(results: Sequence[TaskResult]) -> dict:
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
                 ) -> WorldModelFactory:
    """A factory of the GT-3D world model from a dynamics checkpoint."""
    from vismpc.methods.keypoints.world import GroundTruthPointsEncoder, KeypointWorldModel

    return lambda env: KeypointWorldModel.from_checkpoint(checkpoint, GroundTruthPointsEncoder(), precision, device)


def train_gt3d(dataset: str | Path, out: str | Path, config=None, progress: bool = True) -> dict:
    """Trains the GT-3D dynamics on an EpisodeStore and saves it to `out`; returns the metrics."""
    from vismpc.data.store import EpisodeStore
    from vismpc.methods.keypoints.dynamics import DynamicsConfig, gt3d_arrays, save_dynamics, train_dynamics

    config = config or DynamicsConfig.cpu_preset()
    data = gt3d_arrays(EpisodeStore.open(dataset))
    model, latent_map, metrics = train_dynamics(data.keypoints, data.pusher, data.actions, data.episode_ends, None,
                                                config, progress=progress, log_dir=Path(out) / "tensorboard")
    summary = {k: v for k, v in metrics.items() if k != "history"}
    save_dynamics(out, model, latent_map, config, meta={"dataset_fingerprint": data.fingerprint,
                                                       "method": "gt3d", "metrics": summary})
    return metrics


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Train (optional) and evaluate the GT-3D keypoint dynamics in closed loop.")
    p.add_argument("--model", required=True, help="dynamics checkpoint folder")
    p.add_argument("--train", help="dataset to train on first (an EpisodeStore path)")
    p.add_argument("--env", default="top-down")
    p.add_argument("--tasks", type=int, default=10, help="task seeds 0..n-1")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--temperature", type=float, default=MPPIConfig.temperature)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--precision", default="fp32")
    p.add_argument("--out", help="write per-task results and the summary as JSON here")
    a = p.parse_args(argv)
    if a.train:
        train_gt3d(a.train, a.model)
    start = time.perf_counter()
    results = evaluate_method(a.env, gt3d_factory(a.model, a.precision), list(range(a.tasks)), a.steps,
                              MPPIConfig(temperature=a.temperature), a.seed, progress=True)
    summary = {**summarize(results), "wall_s": time.perf_counter() - start}
    print(json.dumps(summary, indent=2))
    if a.out:
        Path(a.out).write_text(json.dumps({"summary": summary, "tasks": [r.to_dict() for r in results]}, indent=2))


if __name__ == "__main__":
    main()
