"""The keypoint paper's simulated pushing benchmark (Table 1), end to end.

collect (random policy) -> train descriptors (self-supervised, two views) -> pick reference
descriptors per method -> localise keypoints in every frame -> train the dynamics per method ->
closed-loop MPPI + latent L2 on the same init/goal pairs for every method -> table, JSON, GIFs.
Every stage is cached under `models_dir` and reused when present.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vismpc.data.collect import collect
from vismpc.data.store import EpisodeStore
from vismpc.envs import make_env
from vismpc.envs.tasks import TASK_STARTS, PushTask, check_task_start, sample_task
from vismpc.errors import ConfigError
from vismpc.evaluate.keypoints_push import evaluate_method, gt3d_factory
from vismpc.methods.keypoints.dynamics import DynamicsConfig, TrajectoryArrays, gt3d_arrays, make_latent_map, save_dynamics, \
    train_dynamics
from vismpc.methods.keypoints.keypoint_sets import METHODS, DescriptorKeypointEncoder, KeypointSetConfig, ReferenceDescriptors, \
    build_reference_descriptors, dataset_keypoints
from vismpc.planning import MPPIConfig

ALL_METHODS = ("GT-3D", "DS", "SDS", "WDS", "WSDS")
SUCCESS_CM, SUCCESS_DEG = 3.0, 30.0  # the paper's hardware success criterion


@dataclass
class KeypointsPushSuite:
    """Settings of one run; defaults are the CPU budget configuration (paper: 1000 dynamics epochs)."""

    task: str = "top-down"
    data: str | None = None            # default runs/data/<task>.zarr
    models_dir: str | None = None      # default runs/models/<task>
    episodes: int = 500
    length: int = 40
    workers: int = 2
    n_pairs: int = 200
    mpc_steps: int = 30
    task_start: str = "contact"        # where init states are taken (`vismpc.envs.tasks.sample_task`)
    methods: tuple[str, ...] = ALL_METHODS
    seed: int = 0
    precision: str = "bf16"            # MPPI rollouts; bf16 plans match fp32 within 0.1% (planner benchmark)
    descriptor_steps: int = 3000
    descriptor_time_s: float = 600.0
    dynamics_epochs: int = 300
    dynamics_time_s: float = 540.0     # 10 min descriptors + 5 x 9 min dynamics: the issue's ~1 h budget
    keypoints: KeypointSetConfig = field(default_factory=KeypointSetConfig)
    gifs: int = 3
    device: str = "auto"

    def __post_init__(self) -> None:
        unknown = [m for m in self.methods if m not in ALL_METHODS]
        if unknown:
            raise ConfigError(f"unknown method(s) {unknown}: choose from {', '.join(ALL_METHODS)}")
        if self.n_pairs < 1 or self.mpc_steps < 1:
            raise ConfigError("need n_pairs >= 1 and mpc_steps >= 1")
        check_task_start(self.task_start)  # before any collection or training

    @property
    def torch_device(self) -> str:
        from vismpc.device import resolve_device

        return str(resolve_device(self.device))

    @property
    def data_path(self) -> Path:
        return Path(self.data or f"runs/data/{self.task}.zarr")

    @property
    def models_path(self) -> Path:
        return Path(self.models_dir or f"runs/models/{self.task}")

    @property
    def mode(self) -> str:
        return "full" if self.n_pairs >= 200 else "quick"


def ensure_dataset(suite: KeypointsPushSuite, progress: bool = True) -> EpisodeStore:
    """The training dataset, collected (or resumed) with the random policy if needed."""
    return collect(suite.task, suite.data_path, suite.episodes, suite.length, workers=suite.workers, seed=suite.seed,
                   progress=progress)


def ensure_descriptors(suite: KeypointsPushSuite, progress: bool = True):
    """(network, config) of the descriptor model, trained on the dataset if not cached."""
    from vismpc.methods.keypoints.descriptors import DescriptorTrainConfig, load_descriptor_net, train_descriptors

    path = suite.models_path / "descriptors"
    if not (path / "model.safetensors").exists():
        cfg = DescriptorTrainConfig(steps=suite.descriptor_steps, time_limit_s=suite.descriptor_time_s,
                                    seed=suite.seed, device=suite.torch_device)
        train_descriptors(suite.data_path, path, train_config=cfg, progress=progress)
    return load_descriptor_net(path, suite.torch_device)


def _dynamics_config(suite: KeypointsPushSuite) -> DynamicsConfig:
    return DynamicsConfig.cpu_preset(epochs=suite.dynamics_epochs, max_time_s=suite.dynamics_time_s,
                                     seed=suite.seed, device=suite.torch_device)


def selected_keypoints(store: EpisodeStore, net, method: str, eta: float, config: KeypointSetConfig,
                       camera: str | None, cache_dir: Path, progress: bool = True
                       ) -> tuple[ReferenceDescriptors, np.ndarray]:
    """Reference descriptors and dataset keypoints `[N,K,3]` of a method's selection. DS/WDS and
    SDS/WSDS share a selection (same seed), so each is computed once and cached in cache_dir."""
    folder = cache_dir / f"keypoints-{METHODS[method][0]}"
    if (folder / "model.safetensors").exists() and (folder / "keypoints.npy").exists():
        meta = json.loads((folder / "meta.json").read_text())
        if meta.get("dataset") == store.fingerprint():
            return ReferenceDescriptors.load(folder), np.load(folder / "keypoints.npy", allow_pickle=False)
    ref = build_reference_descriptors(net, store, camera or store.camera_names[0], method, eta, config,
                                      progress=progress)
    kp, _ = dataset_keypoints(net, store, ref, progress=progress)
    ref.save(folder, meta={"dataset": store.fingerprint()})
    np.save(folder / "keypoints.npy", kp.astype(np.float32), allow_pickle=False)
    return ref, kp


def train_method(store: EpisodeStore, method: str, folder: str | Path, config: DynamicsConfig, net=None,
                 eta: float = 1.0, keypoints: KeypointSetConfig = KeypointSetConfig(), camera: str | None = None,
                 progress: bool = True) -> dict:
    """Picks a method's reference descriptors (not GT-3D), localises them in every frame, trains the
    dynamics (with the latent map of eq. 3 for WDS/WSDS) and saves both under `folder`."""
    if method not in ALL_METHODS:
        raise ConfigError(f"unknown method {method!r}: choose from {', '.join(ALL_METHODS)}")
    folder = Path(folder)
    paths = {"dynamics": folder / "dynamics", "keypoints": folder / "keypoints"}
    if method == "GT-3D":
        data, latent_map = gt3d_arrays(store), None
    else:
        if net is None:
            raise ConfigError(f"method {method} needs a descriptor network (--descriptors)")
        ref, kp = selected_keypoints(store, net, method, eta, keypoints, camera, folder.parent, progress)
        ref.save(paths["keypoints"], meta={"dataset": store.fingerprint()})
        data = TrajectoryArrays(kp.astype(np.float32), store.array("robot")[:, :2].astype(np.float32),
                                store.array("action").astype(np.float32), np.asarray(store.episode_ends),
                                store.fingerprint())
        latent_map = make_latent_map(METHODS[method][1], kp.shape[1])
    model, latent_map, metrics = train_dynamics(data.keypoints, data.pusher, data.actions, data.episode_ends,
                                                latent_map, config, progress=progress,
                                                log_dir=folder / "tensorboard")
    summary = {k: v for k, v in metrics.items() if k != "history"}
    save_dynamics(paths["dynamics"], model, latent_map, config,
                  meta={"dataset_fingerprint": data.fingerprint, "method": method, "metrics": summary})
    return paths


def ensure_method(suite: KeypointsPushSuite, method: str, store: EpisodeStore, net=None, eta: float = 1.0,
                  progress: bool = True) -> dict:
    """One method's models under models_dir/<method>, trained first if not cached."""
    folder = suite.models_path / method
    if (folder / "dynamics" / "model.safetensors").exists():
        return {"dynamics": folder / "dynamics", "keypoints": folder / "keypoints"}
    return train_method(store, method, folder, _dynamics_config(suite), net, eta, suite.keypoints, progress=progress)


def world_model_factory(suite: KeypointsPushSuite, method: str, paths: dict, net=None):
    """env -> KeypointWorldModel of `method` (GT-3D reads simulator points; the rest see pixels)."""
    from vismpc.methods.keypoints.world import KeypointWorldModel

    if method == "GT-3D":
        return gt3d_factory(paths["dynamics"], suite.precision, suite.torch_device)
    ref = ReferenceDescriptors.load(paths["keypoints"])
    return lambda env: KeypointWorldModel.from_checkpoint(
        paths["dynamics"], DescriptorKeypointEncoder(net, ref, env.camera_params()), suite.precision, suite.torch_device)


def sample_tasks(suite: KeypointsPushSuite) -> list[PushTask]:
    """The init/goal pairs every method is evaluated on (seeds disjoint from the training data's)."""
    env = make_env(suite.task)
    tasks = [sample_task(env, seed=10_000 + suite.seed * 1_000_003 + i, start=suite.task_start)
             for i in range(suite.n_pairs)]
    env.close()
    return tasks


def _row(results) -> dict:
    final = np.array([r.final_error for r in results])
    return {"pos_cm": float(final[:, 0].mean()), "angle_deg": float(final[:, 1].mean()),
            "success_rate": float(np.mean((final[:, 0] < SUCCESS_CM) & (final[:, 1] < SUCCESS_DEG))),
            "pos_cm_median": float(np.median(final[:, 0])), "angle_deg_median": float(np.median(final[:, 1])),
            "plan_ms": 1000 * float(np.mean([r.plan_time_s for r in results]))}


# Table 1 of the paper (pos cm, angle deg; 200 pairs). Its extracted text has three of the four
# task columns: top-down, angled and mugs; the occlusions column is missing.
PAPER_TABLE1 = {
    "top-down": {"avg. trajectory": (11.32, 32.05), "GT-3D": (1.14, 4.01), "SDS": (1.19, 3.88), "WDS": (1.16, 4.43),
                 "DS": (1.12, 4.07), "WSDS": (1.19, 4.00)},
    "angled": {"avg. trajectory": (11.32, 32.05), "GT-3D": (1.14, 4.01), "SDS": (1.10, 3.97), "WDS": (1.30, 5.12),
               "DS": (1.45, 5.50), "WSDS": (1.18, 4.86)},
}


def paper_line(task: str) -> str:
    """The paper's figures for `task` as one Markdown line."""
    if task not in PAPER_TABLE1:
        return f"Paper ({task}): not in the paper's Table 1 as extracted here."
    return f"Paper ({task}): " + ", ".join(f"{k} {p:.2f} / {a:.2f}" for k, (p, a) in PAPER_TABLE1[task].items()) + "."


def markdown_table(report: dict) -> str:
    """The paper's Table 1 layout for one task, plus success rate and planning time."""
    avg = report["avg_trajectory"]
    lines = [f"# Keypoints into the Future, Table 1 in vismpc's simulator: `{report['task']}`", "",
             f"{report['n_pairs']} init/goal pairs ({report['mode']} mode), seed {report['seed']}, "
             f"init states {TASK_STARTS[report.get('task_start', 'reset')]}, "
             f"{report['mpc_steps']} MPC steps, MPPI N=1000 M=3 H=10 ({report['precision']} rollouts), "
             f"wall time {report['wall_s'] / 60:.1f} min on {report['machine']}.", "",
             "| method | pos, cm | angle, ° | success (<3 cm, <30°) | median pos, cm | median angle, ° | plan, ms |",
             "|---|---|---|---|---|---|---|",
             f"| avg. trajectory | {avg['pos_cm']:.2f} | {avg['angle_deg']:.2f} | | | | |"]
    for name, row in report["methods"].items():
        lines.append(f"| {name} | {row['pos_cm']:.2f} | {row['angle_deg']:.2f} | {100 * row['success_rate']:.0f}% | "
                     f"{row['pos_cm_median']:.2f} | {row['angle_deg_median']:.2f} | {row['plan_ms']:.0f} |")
    lines += ["", paper_line(report["task"])]
    return "\n".join(lines) + "\n"


def run_suite(suite: KeypointsPushSuite, out_dir: str | Path, progress: bool = True) -> dict:
    """Runs the whole benchmark; writes report JSON/Markdown and GIFs to out_dir and returns the report."""
    import platform

    from vismpc.control import MPCController
    from vismpc.actions import ActionSpec
    from vismpc.evaluate.keypoint_viz import record_episode
    from vismpc.planning import MPPIPlanner
    from vismpc.viz import write_gif

    start = time.perf_counter()
    out_dir = Path(out_dir)
    store = ensure_dataset(suite, progress)
    net, net_cfg = (ensure_descriptors(suite, progress) if any(m != "GT-3D" for m in suite.methods) else (None, {}))
    eta = float(net_cfg.get("train", {}).get("eta", 1.0))
    paths = {m: ensure_method(suite, m, store, net, eta, progress) for m in suite.methods}
    train_s = time.perf_counter() - start
    tasks = sample_tasks(suite)
    disp = np.array([t.displacement() for t in tasks])
    report = {"mode": suite.mode, "task": suite.task, "n_pairs": suite.n_pairs, "seed": suite.seed,
              "mpc_steps": suite.mpc_steps, "task_start": suite.task_start, "precision": suite.precision,
              "machine": (f"{platform.machine()} CPU ({os.cpu_count()} cores)" if suite.torch_device == "cpu"
                          else suite.torch_device),
              "avg_trajectory": {"pos_cm": float(disp[:, 0].mean()), "angle_deg": float(disp[:, 1].mean())},
              "methods": {}, "config": json.loads(json.dumps(asdict(suite), default=str))}
    per_task = {}
    for method in tqdm(suite.methods, desc="methods", disable=not progress):
        factory = world_model_factory(suite, method, paths[method], net)
        results = evaluate_method(suite.task, factory, tasks, suite.mpc_steps, MPPIConfig(), suite.seed,
                                  device=suite.torch_device, progress=progress)
        report["methods"][method] = _row(results)
        per_task[method] = [r.to_dict() for r in results]
        env = make_env(suite.task)
        model = factory(env)
        spec = ActionSpec.from_space(env.action_space)
        for k, task in enumerate(tasks[:suite.gifs]):
            controller = MPCController(model, model.default_cost(), MPPIPlanner(spec, MPPIConfig(), device=suite.torch_device, seed=suite.seed + k),
                                       context=model.context)
            frames, _ = record_episode(env, model, controller, task, suite.mpc_steps)
            write_gif(out_dir / "gifs" / f"{suite.task}_{method}_pair{k}.gif", frames)
        env.close()
    report["train_s"] = train_s
    report["wall_s"] = time.perf_counter() - start
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "per_task.json").write_text(json.dumps(per_task) + "\n")
    return report


def read_reports(path: str | Path) -> list[dict]:
    """The per-task reports of a `write_reports` JSON (top level first, then "tasks")."""
    data = json.loads(Path(path).read_text())
    tasks = data.pop("tasks", [])
    return [data, *tasks]


def write_reports(reports: list[dict], out: str | Path, merge: bool = False) -> dict:
    """Writes `<out>.json` (first task at the top level, the others under "tasks") and `<out>.md`.
    `merge` keeps the tasks of an existing `<out>.json` that `reports` does not replace."""
    out = Path(out)
    if merge and out.with_suffix(".json").exists():
        by_task = {r["task"]: r for r in read_reports(out.with_suffix(".json"))}
        by_task.update({r["task"]: r for r in reports})  # replaced tasks keep their place
        reports = list(by_task.values())
    result = {**reports[0], "tasks": reports[1:]} if len(reports) > 1 else reports[0]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    out.with_suffix(".md").write_text("\n".join(markdown_table(r) for r in reports))
    return result
