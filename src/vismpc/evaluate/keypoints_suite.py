"""The keypoint paper's simulated pushing benchmark (Table 1), end to end.

collect (random policy) -> train descriptors (self-supervised, two views) -> pick reference
descriptors per method -> localise keypoints in every frame -> train the dynamics per method ->
closed-loop MPPI + latent L2 on the same init/goal pairs for every method -> table, JSON, GIFs.
Every stage is cached under `models_dir` and reused when present.

The paper's latent-state baselines (Table 2) run on request (`methods`): Transporter 2D / 3D (a
Transporter trained on the same dataset, `models_dir/transporter`, frozen; its 6 keypoints ->
the same dynamics) and the Autoencoder (trained jointly with the dynamics, `models_dir/Autoencoder`).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vismpc.checkpoint import load_checkpoint_meta
from vismpc.data.collect import collect
from vismpc.data.store import EpisodeStore
from vismpc.device import resolve_precision
from vismpc.envs import EnvConfig, make_env
from vismpc.envs.tasks import TASK_STARTS, PushTask, check_task_start, sample_task
from vismpc.errors import ConfigError
from vismpc.evaluate.keypoints_push import KeypointModelFactory, evaluate_method, gt3d_factory
from vismpc.evaluate.report import write_report, write_text_atomic
from vismpc.methods.keypoints.keypoint_sets import KeypointSetConfig, keypoint_dims
from vismpc.methods.keypoints.training import KEYPOINT_METHODS, TRANSPORTER_METHODS, train_keypoint_method
from vismpc.mpc import KEYPOINT, KEYPOINT_STEPS, PoseTaskResult, planner_config
from vismpc.train import describe_training

SUCCESS_CM, SUCCESS_DEG = 3.0, 30.0  # the paper's hardware success criterion
AUTOENCODER = "Autoencoder"
BASELINES = (*TRANSPORTER_METHODS, AUTOENCODER)  # the paper's Table 2 baselines, run when asked for
ALL_METHODS = tuple(m for m in KEYPOINT_METHODS if m not in BASELINES)  # run by default
SUITE_METHODS = (*ALL_METHODS, *BASELINES)
SUITE_TASKS = ("top-down", "angled", "occlusions", "mugs")
# The category task (paper §4 and Appendix, "mugs"): trained on mug models 0-6 (the env's default),
# evaluated on the shapes held out of training (7-9) with the paper's larger goal rotations (its
# average trajectory is 56°, the single-object tasks' 32°): goals at least 30° from the start.
EVAL_ENV = {"mugs": {"mug_models": (7, 8, 9)}}
SCENE_IMAGE_SIZE = EnvConfig.height  # the scenes' default camera images (64 x 64)
GOAL_RULES = {"mugs": {"min_angle_deg": 30.0}}


def method_label(name: str) -> str:
    """A method as the suite's tables name it (the registry's label: 'sds' and 'SDS' are 'SDS');
    names the registry does not know are kept, for the suite's own one-line error."""
    from vismpc.registry import get_method

    try:
        return get_method(name).label
    except ConfigError:
        return name


@dataclass
class KeypointsPushSuite:
    """Settings of one run; defaults are the CPU budget configuration (paper: 1000 dynamics epochs)."""

    task: str = "top-down"
    data: str | None = None            # default runs/data/<task>.zarr
    models_dir: str | None = None      # default runs/models/<task>
    episodes: int = 500
    length: int = 40
    workers: int = 2                   # Ray workers for collection, training (CPU) and the closed-loop episodes
    ray_address: str | None = None     # run them on this Ray cluster
    n_pairs: int = 200
    mpc_steps: int = KEYPOINT_STEPS
    task_start: str = "contact"        # where init states are taken (`vismpc.envs.tasks.sample_task`)
    methods: tuple[str, ...] = ALL_METHODS
    seed: int = 0                      # the data, the init/goal pairs and the planners
    train_seed: int | None = None      # every training and the keypoint selection (None: `seed`, and the keypoint
                                       # set's own seed): retrain the same configuration on the same data and pairs
    precision: str = "auto"            # MPPI rollouts: bf16 where native (plans match fp32 within 0.1%), else fp32
    descriptor_steps: int = 1400       # ~10 min on the quiet 2-core CPU (the first wave's 600 s cap stopped near 1300)
    dynamics_epochs: int = 120         # ~9 min per method for SDS on one quiet core (the first wave's cap: 86-196)
    transporter_steps: int = 1500      # Transporter 2D / 3D: the Transporter's (1.3 s a step on one busy core)
    autoencoder_steps: int = 1500      # Autoencoder, jointly with its dynamics (its `cpu` preset's budget)
    autoencoder_patience: int = 0      # > 0: its training stops at a plateau (`TrainConfig.patience`, evaluations
                                       # of its preset's 250 steps each), `autoencoder_steps` the most it trains
    keypoints: KeypointSetConfig = field(default_factory=KeypointSetConfig)
    image_size: int = SCENE_IMAGE_SIZE  # camera images (height = width) of training data and evaluation alike
    gifs: int = 3
    device: str = "auto"
    record: str | None = None          # a .rrd path: pair 0 of each method recorded to <stem>_<method>.rrd (Rerun)
    planner: str = "mppi"              # a registered planner (vismpc.planning.PLANNERS): the paper's MPPI
    planner_options: tuple = ()        # (field, value) pairs of its config, e.g. (("samples", 500),)

    def __post_init__(self) -> None:
        self.planner_settings = KEYPOINT.with_planner(self.planner, dict(self.planner_options))  # fails early
        if self.task not in SUITE_TASKS:
            raise ConfigError(f"unknown task {self.task!r} for keypoints-push: {', '.join(SUITE_TASKS)}")
        self.methods = tuple(method_label(m) for m in self.methods)
        unknown = [m for m in self.methods if m not in SUITE_METHODS]
        if unknown:
            raise ConfigError(f"unknown method(s) {unknown}: choose from {', '.join(SUITE_METHODS)}")
        budgets = {"n_pairs": self.n_pairs, "mpc_steps": self.mpc_steps, "dynamics_epochs": self.dynamics_epochs,
                   "descriptor_steps": self.descriptor_steps, "transporter_steps": self.transporter_steps,
                   "autoencoder_steps": self.autoencoder_steps, "image_size": self.image_size}
        empty = [name for name, value in budgets.items() if value < 1]
        if empty:
            raise ConfigError(f"need {', '.join(empty)} >= 1")
        check_task_start(self.task_start)  # before any collection or training

        if self.record is not None and not str(self.record).endswith(".rrd"):
            raise ConfigError(f"{self.record}: a recording file ends in .rrd")

    @property
    def training_seed(self) -> int:
        """The seed of every training (`train_seed`, else `seed`)."""
        return self.seed if self.train_seed is None else self.train_seed

    @property
    def keypoint_set(self) -> KeypointSetConfig:
        """The keypoint selection's settings, seeded by `train_seed` when one is given."""
        return self.keypoints if self.train_seed is None else replace(self.keypoints, seed=self.train_seed)

    @property
    def torch_device(self) -> str:
        from vismpc.device import resolve_device

        return str(resolve_device(self.device))

    @property
    def _size_suffix(self) -> str:
        return "" if self.image_size == SCENE_IMAGE_SIZE else f"-{self.image_size}px"

    @property
    def data_path(self) -> Path:
        return Path(self.data or f"runs/data/{self.task}{self._size_suffix}.zarr")

    @property
    def models_path(self) -> Path:
        return Path(self.models_dir or f"runs/models/{self.task}{self._size_suffix}")

    @property
    def scene(self) -> dict:
        """Env overrides of training data and evaluation alike (another image size; none by default)."""
        return {} if self.image_size == SCENE_IMAGE_SIZE else {"height": self.image_size, "width": self.image_size}

    @property
    def eval_env(self) -> dict:
        """Env overrides of the evaluation episodes: `scene`, and the task's held-out objects (mugs)."""
        return {**self.scene, **EVAL_ENV.get(self.task, {})}

    @property
    def goal_rule(self) -> dict:
        """`sample_task` thresholds of the evaluation pairs (mugs: larger rotations)."""
        return dict(GOAL_RULES.get(self.task, {}))

    @property
    def mode(self) -> str:
        return "full" if self.n_pairs >= 200 else "quick"


def ensure_dataset(suite: KeypointsPushSuite, progress: bool = True) -> EpisodeStore:
    """The training dataset, collected (or resumed) with the random policy if needed."""
    return collect(suite.task, suite.data_path, suite.episodes, suite.length, workers=suite.workers, seed=suite.seed,
                   ray_address=suite.ray_address, env_overrides=suite.scene, progress=progress)


def ensure_descriptors(suite: KeypointsPushSuite, progress: bool = True):
    """(network, config) of the descriptor model, trained on the dataset unless already finished."""
    from vismpc.config import override
    from vismpc.methods.keypoints.descriptors import PRESETS, load_descriptor_net, train_descriptors

    path = suite.models_path / "descriptors"
    training = override(PRESETS.make("small"), {"train.steps": suite.descriptor_steps,
                                                "train.seed": suite.training_seed, "train.device": suite.torch_device})
    train_descriptors(suite.data_path, path, training, progress=progress)
    return load_descriptor_net(path, suite.torch_device)


def needs_descriptors(method: str) -> bool:
    """Whether a method localises descriptor keypoints (all but GT-3D and the baselines)."""
    return method != "GT-3D" and method not in BASELINES


def ensure_transporter(suite: KeypointsPushSuite, store: EpisodeStore, progress: bool = True) -> Path:
    """The Transporter of Transporter 2D / 3D (`models_dir/transporter`): its `cpu` preset with
    `transporter_steps` steps on the dataset's first camera at its image size, unless finished."""
    from vismpc.methods.transporter.model import PRESETS, train_transporter

    path = suite.models_path / "transporter"
    training = PRESETS.make("cpu", {"train.steps": suite.transporter_steps, "train.seed": suite.training_seed,
                                    "train.device": suite.torch_device, "model.camera": store.camera_names[0]})
    train_transporter(suite.data_path, path, training, progress=progress)
    return path


def ensure_autoencoder(suite: KeypointsPushSuite, store: EpisodeStore, progress: bool = True) -> dict:
    """The Autoencoder baseline (`models_dir/Autoencoder`: autoencoder and dynamics in one
    checkpoint), its `cpu` preset with `autoencoder_steps` steps on the first camera (to a plateau with
    `autoencoder_patience`), unless finished."""
    from vismpc.methods.autoencoder.model import PRESETS, train_autoencoder

    path = suite.models_path / AUTOENCODER
    training = PRESETS.make("cpu", {"train.steps": suite.autoencoder_steps, "train.seed": suite.training_seed,
                                    "train.patience": suite.autoencoder_patience,
                                    "train.device": suite.torch_device, "model.camera": store.camera_names[0]})
    train_autoencoder(suite.data_path, path, training, progress=progress)
    return {"dynamics": path}  # the joint checkpoint holds the dynamics (and its training record)


def dynamics_training(suite: KeypointsPushSuite, method: str | None = None):
    """The suite's dynamics budget: the `cpu` preset with `dynamics_epochs` epochs (for image
    keypoints, SDS-2D and Transporter 2D, without SE(2) augmentation)."""
    from vismpc.methods.keypoints.dynamics import PRESETS

    image = method is not None and TRANSPORTER_METHODS.get(method, keypoint_dims(method)) == 2
    return PRESETS.make("cpu", {"train.epochs": suite.dynamics_epochs, "train.seed": suite.training_seed,
                                "train.device": suite.torch_device, **({"model.augment": False} if image else {})})


def ensure_method(suite: KeypointsPushSuite, method: str, store: EpisodeStore, net=None, eta: float = 1.0,
                  progress: bool = True, transporter: Path | None = None) -> dict:
    """One method's models under models_dir/<method>, trained unless already finished (Transporter
    2D / 3D on the frozen Transporter at `transporter`; the Autoencoder: `ensure_autoencoder`)."""
    if method == AUTOENCODER:
        return ensure_autoencoder(suite, store, progress)
    return train_keypoint_method(store, method, suite.models_path / method, dynamics_training(suite, method), net, eta,
                                 suite.keypoint_set, progress=progress, transporter=transporter)


def training_phases(methods: tuple[str, ...]) -> list[list[str]]:
    """The suite's training jobs in phases whose jobs are independent (`train_in_parallel`): first
    what needs nothing trained (the descriptor network, the Transporter, GT-3D, the Autoencoder),
    then one method per keypoint selection (each localises its own), then the methods sharing a
    selection localised in the phase before (DS/WDS share one, SDS/WSDS another)."""
    from vismpc.methods.keypoints.keypoint_sets import METHODS

    first = [*(["descriptors"] if any(map(needs_descriptors, methods)) else []),
             *(["transporter"] if any(m in TRANSPORTER_METHODS for m in methods) else []),
             *(m for m in methods if not needs_descriptors(m) and m not in TRANSPORTER_METHODS)]
    seen, second, third = set(), [], []
    for m in (m for m in methods if needs_descriptors(m) or m in TRANSPORTER_METHODS):
        selection = (m if m in TRANSPORTER_METHODS else METHODS[m][0], keypoint_dims(m))
        (third if selection in seen else second).append(m)
        seen.add(selection)
    return [phase for phase in (first, second, third) if phase]


class SuiteTrainer:
    """One worker's share of a suite's training: `trainer(job)` trains `job` (a `training_phases`
    name) unless finished, as `run_suite` would in process."""

    def __init__(self, suite: KeypointsPushSuite) -> None:
        self.suite = suite

    def __call__(self, job: str) -> str:
        suite = self.suite
        if job == "descriptors":
            ensure_descriptors(suite, progress=False)
            return job
        store = EpisodeStore.open(suite.data_path)
        if job == "transporter":
            ensure_transporter(suite, store, progress=False)
            return job
        net, cfg = ensure_descriptors(suite, progress=False) if needs_descriptors(job) else (None, {})
        transporter = suite.models_path / "transporter" if job in TRANSPORTER_METHODS else None
        ensure_method(suite, job, store, net, float(cfg.get("loss", {}).get("eta", 1.0)), False, transporter)
        return job


def train_in_parallel(suite: KeypointsPushSuite, progress: bool = True) -> None:
    """Trains the suite's models on `suite.workers` Ray workers (one core and thread each), phase by
    phase (`training_phases`), into the same folders as the in-process path, which then finds them
    finished. The models do not depend on the worker count (each training is seeded alone)."""
    from functools import partial

    from vismpc.parallel import parallel_imap

    for k, phase in enumerate(training_phases(suite.methods)):
        for _ in parallel_imap(partial(SuiteTrainer, suite), phase, suite.workers, suite.ray_address,
                               progress=f"training, phase {k + 1}: {', '.join(phase)}" if progress else None,
                               unit="model"):
            pass


def world_model_factory(suite: KeypointsPushSuite, method: str, paths: dict, descriptors: str | Path | None = None):
    """The factory of `method`'s world model from its checkpoint folders (GT-3D reads simulator
    points; the rest see pixels through the descriptor network at `descriptors`, by default
    `models_dir/descriptors`, through the Transporter at `paths["transporter"]`, or through the
    autoencoder). Each evaluation worker loads the models from these paths."""
    if method == "GT-3D":
        return gt3d_factory(paths["dynamics"], suite.precision, suite.torch_device)
    if method == AUTOENCODER:
        from vismpc.methods.autoencoder.model import AutoencoderModelFactory

        return AutoencoderModelFactory(Path(paths["dynamics"]), suite.precision, suite.torch_device)
    if method in TRANSPORTER_METHODS:
        return KeypointModelFactory(Path(paths["dynamics"]), precision=suite.precision, device=suite.torch_device,
                                    transporter=Path(paths["transporter"]))
    return KeypointModelFactory(Path(paths["dynamics"]), Path(paths["keypoints"]),
                                Path(descriptors or suite.models_path / "descriptors"), suite.precision,
                                suite.torch_device)


def sample_tasks(suite: KeypointsPushSuite) -> list[PushTask]:
    """The init/goal pairs every method is evaluated on (seeds disjoint from the training data's)."""
    env = make_env(suite.task, **suite.eval_env)
    tasks = [sample_task(env, seed=10_000 + suite.seed * 1_000_003 + i, start=suite.task_start, **suite.goal_rule)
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
# task columns: top-down, angled and mugs (its 56° average rotation); the occlusions column is missing.
# The baselines' figures are Table 2's (the same 200 pairs).
PAPER_TABLE1 = {
    "top-down": {"avg. trajectory": (11.32, 32.05), "GT-3D": (1.14, 4.01), "SDS": (1.19, 3.88), "WDS": (1.16, 4.43),
                 "DS": (1.12, 4.07), "WSDS": (1.19, 4.00), "Transporter 3D": (2.01, 15.95),
                 "Transporter 2D": (2.08, 13.59), "Autoencoder": (2.18, 14.79)},
    "angled": {"avg. trajectory": (11.32, 32.05), "GT-3D": (1.14, 4.01), "SDS": (1.10, 3.97), "WDS": (1.30, 5.12),
               "DS": (1.45, 5.50), "WSDS": (1.18, 4.86), "Transporter 3D": (4.36, 25.14),
               "Transporter 2D": (3.60, 23.60), "Autoencoder": (2.85, 13.79)},
    # GT-3D is "—" in the paper; SDS is Table 1's (Table 2 prints 1.46 / 6.77 for it)
    "mugs": {"avg. trajectory": (11.28, 56.25), "SDS": (1.20, 15.03), "WDS": (1.00, 13.29), "DS": (1.19, 11.73),
             "WSDS": (1.39, 18.18), "Transporter 3D": (2.81, 61.22), "Transporter 2D": (2.33, 60.18),
             "Autoencoder": (9.05, 56.84)},
}


def paper_line(task: str) -> str:
    """The paper's figures for `task` as one Markdown line."""
    if task not in PAPER_TABLE1:
        return f"Paper ({task}): not in the paper's Table 1 as extracted here."
    return f"Paper ({task}): " + ", ".join(f"{k} {p:.2f} / {a:.2f}" for k, (p, a) in PAPER_TABLE1[task].items()) + "."


def _settings(values: dict | None) -> str:
    return ", ".join(f"{k} = {v}" for k, v in (values or {}).items()) or "as in training"


def markdown_table(report: dict) -> str:
    """The paper's Table 1 layout for one task, plus success rate and planning time."""
    avg = report["avg_trajectory"]
    size = report.get("config", {}).get("image_size", SCENE_IMAGE_SIZE)
    held_out = {k: v for k, v in (report.get("eval_env") or {}).items() if k not in ("height", "width")}
    lines = [f"# Keypoints into the Future, Table 1 in vismpc's simulator: `{report['task']}`", "",
             f"{report['n_pairs']} init/goal pairs ({report['mode']} mode), seed {report['seed']}, "
             f"init states {TASK_STARTS[report.get('task_start', 'reset')]}, "
             f"{report['mpc_steps']} MPC steps, {report.get('planner', 'MPPI N=1000 M=3 H=10')} "
             f"({report['precision']} rollouts), "
             f"on {report['machine']}; this invocation's wall time {report['wall_s'] / 60:.1f} min (cached models "
             f"and results are not run again).", "",
             *([f"Camera images {size} x {size} px (the scenes' default: {SCENE_IMAGE_SIZE}), for training data "
                "and evaluation alike.", ""] if size != SCENE_IMAGE_SIZE else []),
             *([f"Evaluation protocol of this task: {_settings(held_out)} (held out of training); "
                f"goals {_settings(report.get('goal_rule'))}.", ""] if held_out else []),
             *(["SDS / WSDS keypoints: the spread selection (ours: farthest point among the more confident half "
                "of the candidates), not the paper's.", ""]
               if report.get("config", {}).get("keypoints", {}).get("selection", "confidence") != "confidence"
               else []),
             "| method | pos, cm | angle, ° | success (<3 cm, <30°) | median pos, cm | median angle, ° | plan, ms |",
             "|---|---|---|---|---|---|---|",
             f"| avg. trajectory | {avg['pos_cm']:.2f} | {avg['angle_deg']:.2f} | | | | |"]
    for name, row in report["methods"].items():
        lines.append(f"| {name} | {row['pos_cm']:.2f} | {row['angle_deg']:.2f} | {100 * row['success_rate']:.0f}% | "
                     f"{row['pos_cm_median']:.2f} | {row['angle_deg_median']:.2f} | {row['plan_ms']:.0f} |")
    lines += ["", paper_line(report["task"])]
    if report.get("training"):
        lines += ["", "Training (shared trainer, budgets in steps/epochs): " + "; ".join(
            f"{name} {text}" for name, text in report["training"].items()) + "."]
    timed = {name: row.get("eval_s") for name, row in report["methods"].items()}
    if any(v is not None for v in timed.values()):
        lines += ["", f"Closed-loop evaluation ({report['n_pairs']} pairs, wall time): " + "; ".join(
            f"{name} {'not recorded' if v is None else f'{v / 60:.1f} min'}" for name, v in timed.items()) + "."]
    return "\n".join(lines) + "\n"


def method_recording(record: str | None, method: str) -> str | None:
    """Where pair 0 of `method` is recorded: `<stem>_<method>.rrd` beside `record` (absolute, for workers)."""
    if record is None:
        return None
    path = Path(record).resolve()
    return str(path.with_name(f"{path.stem}_{method}.rrd"))


def _planner_key(suite: KeypointsPushSuite) -> dict:
    """The planner's part of a results key or report beyond the paper's MPPI (empty for it, so
    results cached before planners were chosen by name keep their keys)."""
    if suite.planner_settings == KEYPOINT:
        return {}
    return {"planner": f"{suite.planner} {asdict(planner_config(suite.planner_settings))}"}


def _config(suite: KeypointsPushSuite) -> dict:
    """The suite's settings for its report (the planner's only where it is not the paper's MPPI)."""
    config = asdict(suite)
    if not _planner_key(suite):
        del config["planner"], config["planner_options"]
    return config


def results_key(suite: KeypointsPushSuite, method: str, paths: dict) -> str:
    """What makes two closed-loop runs of `method` the same: the pairs (task, count, seed, start),
    MPC steps, planner, rollout precision and device, and the weights of every model it plans with."""
    folders = [paths["dynamics"], *([paths["transporter"]] if "transporter" in paths else []),
               *([suite.models_path / "descriptors"] if needs_descriptors(method) else [])]
    weights = [load_checkpoint_meta(f).get("files_sha256") for f in folders]
    protocol = {k: v for k, v in (("eval_env", suite.eval_env), ("goal_rule", suite.goal_rule)) if v}
    return json.dumps({"method": method, "task": suite.task, "n_pairs": suite.n_pairs, "seed": suite.seed,
                       "task_start": suite.task_start, "mpc_steps": suite.mpc_steps,
                       "mppi": asdict(planner_config(KEYPOINT)), **_planner_key(suite),
                       "precision": resolve_precision(suite.precision, suite.torch_device),
                       "device": suite.torch_device, "weights": weights, **protocol}, sort_keys=True)


def cached_results(path: Path, key: str) -> tuple[list[PoseTaskResult], float | None] | None:
    """A method's finished closed-loop results at `path` and the seconds their evaluation took (None
    in a file written before that was kept) if they were run under `key`, else None (also for a file
    that is not such a record: the method then runs again and replaces it)."""
    try:
        saved = json.loads(path.read_text())
        if saved["key"] != key:
            return None
        return [PoseTaskResult.from_dict(r) for r in saved["results"]], saved.get("eval_s")
    except (OSError, ValueError, KeyError, TypeError):  # json.JSONDecodeError is a ValueError
        return None


def save_results(path: Path, key: str, results: list[PoseTaskResult], eval_s: float) -> None:
    """Writes a method's results under `key` with its evaluation's wall time, atomically (a stop
    mid-write leaves the old file or none)."""
    write_text_atomic(path, json.dumps({"key": key, "eval_s": eval_s,
                                        "results": [r.to_dict() for r in results]}) + "\n")


def train_suite(suite: KeypointsPushSuite, progress: bool = True) -> tuple:
    """The suite's dataset and every model its methods need, collected and trained unless finished
    (on `workers` Ray workers when > 1 on CPU); (descriptor network or None, Transporter folder or
    None, {method: its checkpoint paths})."""
    store = ensure_dataset(suite, progress)
    if suite.workers > 1 and suite.torch_device == "cpu":  # then the in-process path below only loads them
        train_in_parallel(suite, progress)
    net, net_cfg = (ensure_descriptors(suite, progress) if any(map(needs_descriptors, suite.methods)) else (None, {}))
    eta = float(net_cfg.get("loss", {}).get("eta", 1.0))
    transporter = (ensure_transporter(suite, store, progress) if any(m in TRANSPORTER_METHODS for m in suite.methods)
                   else None)
    return net, transporter, {m: ensure_method(suite, m, store, net, eta, progress, transporter)
                              for m in suite.methods}


def run_suite(suite: KeypointsPushSuite, out_dir: str | Path, progress: bool = True) -> dict:
    """Runs the whole benchmark; writes report JSON/Markdown and GIFs to out_dir and returns the report.
    Each method's closed-loop results are kept under models_dir/results/ (`results_key`), so a
    stopped run resumes at the method it was on and a rerun with the same models only reports."""
    import platform

    from vismpc.viz import write_gif

    start = time.perf_counter()
    out_dir = Path(out_dir)
    net, transporter, paths = train_suite(suite, progress)
    train_s = time.perf_counter() - start
    tasks = sample_tasks(suite)
    disp = np.array([t.displacement() for t in tasks])
    report = {"mode": suite.mode, "task": suite.task, "n_pairs": suite.n_pairs, "seed": suite.seed,
              "mpc_steps": suite.mpc_steps, "task_start": suite.task_start,
              "precision": resolve_precision(suite.precision, suite.torch_device), **_planner_key(suite),
              "machine": (f"{platform.machine()} CPU ({os.cpu_count()} cores)" if suite.torch_device == "cpu"
                          else suite.torch_device),
              "avg_trajectory": {"pos_cm": float(disp[:, 0].mean()), "angle_deg": float(disp[:, 1].mean())},
              "eval_env": suite.eval_env, "goal_rule": suite.goal_rule,
              "methods": {}, "config": json.loads(json.dumps(_config(suite), default=str))}
    per_task = {}
    for method in tqdm(suite.methods, desc="methods", disable=not progress):
        key, cache = results_key(suite, method, paths[method]), suite.models_path / "results" / f"{method}.json"
        cached = cached_results(cache, key) if suite.record is None else None
        if cached is not None:
            results, eval_s = cached
        else:
            t0 = time.perf_counter()
            factory = world_model_factory(suite, method, paths[method])
            drawn = method != AUTOENCODER  # an abstract latent has no keypoints to record (its GIFs show decodings)
            results = evaluate_method(suite.task, factory, tasks, suite.mpc_steps, suite.planner_settings, suite.seed,
                                      device=suite.torch_device, progress=progress, gifs=suite.gifs,
                                      env_overrides=suite.eval_env,
                                      workers=suite.workers, ray_address=suite.ray_address,
                                      record=method_recording(suite.record, method) if drawn else None)
            eval_s = round(time.perf_counter() - t0, 1)
            save_results(cache, key, results, eval_s)
            for k, r in enumerate(results[:suite.gifs]):  # drawn while it ran (`episode_overlay`)
                write_gif(out_dir / "gifs" / f"{suite.task}_{method}_pair{k}.gif", r.overlay)
        report["methods"][method] = {**_row(results), "eval_s": eval_s}
        per_task[method] = [r.to_dict() for r in results]
    report["training"] = {m: describe_training(load_checkpoint_meta(paths[m]["dynamics"])) for m in suite.methods}
    if net is not None:
        report["training"]["descriptors"] = describe_training(load_checkpoint_meta(suite.models_path / "descriptors"))
    if transporter is not None:
        report["training"]["transporter"] = describe_training(load_checkpoint_meta(transporter))
    report["train_s"] = train_s
    report["wall_s"] = time.perf_counter() - start
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "per_task.json").write_text(json.dumps(per_task) + "\n")
    return report


def read_reports(path: str | Path) -> list[dict]:
    """The per-task reports of a `write_reports` JSON, in order (also the earlier layout: the first
    task at the top level, the others in a list under "tasks")."""
    data = json.loads(Path(path).read_text())
    tasks = data.pop("tasks", [])
    if isinstance(tasks, dict):
        return list(tasks.values())
    return [data, *tasks]


DENSE = ("DS", "SDS", "WDS", "WSDS")  # the paper's methods: keypoints from dense correspondence
K50, SPARSE = ("DS", "WDS"), ("SDS", "WSDS")  # K = 50 descriptors vs the K* = 4-5 spatial ones
TASK_CLAIMS = {"occlusions": {"selection_beats_ds": (("SDS", "WDS", "WSDS"), ("DS",))},
               "mugs": {"k50_best": (K50, SPARSE)}}  # claim: (methods that should be nearer, than these)


def _beats(methods: dict, better: tuple[str, ...], worse: tuple[str, ...]) -> dict | None:
    """Whether each of `better` ends nearer the goal than each of `worse` in both mean position and
    mean angle, with the pairs where it does not; None unless the task ran them all."""
    if not all(m in methods for m in (*better, *worse)):
        return None
    fails = [f"{b} vs {w} ({'pos' if methods[b]['pos_cm'] >= methods[w]['pos_cm'] else 'angle'})"
             for b in better for w in worse
             if methods[b]["pos_cm"] >= methods[w]["pos_cm"] or methods[b]["angle_deg"] >= methods[w]["angle_deg"]]
    return {"holds": not fails, "fails": fails}


def paper_claims(report: dict) -> dict:
    """The paper's claims checked on one task's means (§4.2, Table 2): `dense_beats_baselines`, every
    dense-correspondence method (DS, SDS, WDS, WSDS) nearer the goal than every baseline (Transporter
    2D / 3D, Autoencoder) in both position and angle; on occlusions `selection_beats_ds`, SDS, WDS
    and WSDS each nearer than DS (§4.2: DS tracks descriptors that become occluded); on mugs
    `k50_best`, DS and WDS (K = 50) each nearer than SDS and WSDS. A claim is left out where its
    methods did not all run."""
    claims = {"dense_beats_baselines": (DENSE, BASELINES), **TASK_CLAIMS.get(report["task"], {})}
    checks = {name: _beats(report["methods"], better, worse) for name, (better, worse) in claims.items()}
    return {name: c for name, c in checks.items() if c is not None}


CLAIM_TEXT = {"dense_beats_baselines": "every dense-correspondence method (DS, SDS, WDS, WSDS) ends nearer the "
                                       "goal than every baseline (Transporter 2D / 3D, Autoencoder), in mean "
                                       "position and angle",
              "selection_beats_ds": "SDS, WDS and WSDS each end nearer the goal than DS, whose descriptors "
                                    "become occluded, in mean position and angle",
              "k50_best": "the K = 50 methods (DS, WDS) each end nearer than the sparse SDS and WSDS"}


def claims_markdown(report: dict) -> str:
    """The paper's claims on this task, each `holds` or `fails` with the pairs that break it."""
    lines = [f"- Paper's claim, {CLAIM_TEXT[name]}: **{'holds' if c['holds'] else 'fails'}**"
             + ("" if c["holds"] else f" ({', '.join(c['fails'])})") + "."
             for name, c in report.get("claims", {}).items()]
    return "\n".join(["", *lines, ""]) if lines else ""


def write_reports(reports: list[dict], out: str | Path, merge: bool = False) -> dict:
    """Writes `<out>.json`, `{"tasks": {task: report}}` (`tasks.<task>.methods.<method>.pos_cm`;
    `tasks.<task>.claims`, `paper_claims`), and `<out>.md`. `merge` keeps the tasks of an existing
    `<out>.json` that `reports` does not replace."""
    out = Path(out)
    if merge and out.with_suffix(".json").exists():
        by_task = {r["task"]: r for r in read_reports(out.with_suffix(".json"))}
        by_task.update({r["task"]: r for r in reports})  # replaced tasks keep their place
        reports = list(by_task.values())
    reports = [{**r, "claims": paper_claims(r)} for r in reports]
    result = {"tasks": {r["task"]: r for r in reports}}
    write_report(out, result, "\n".join(markdown_table(r) + claims_markdown(r) for r in reports), echo=False)
    return result
