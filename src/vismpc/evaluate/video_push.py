"""Visual Foresight's pushing and gripper suites (Tables 1-3, §8.1, §8.2.2) with DNA/SNA models in
simulation: which task sampler and how many MPC steps each suite has, the suite runner on Ray
workers, a resumable cache of finished configurations, and the figures of a suite.

  pushing:          push object 0 to a goal 20-30 px away in the 64x64 image (the paper's Table 1
                    starts ~26 px away; ~20-30 cm here), 15 MPC steps; final distance and improvement
  pushing_short:    the first set: goals 6-9 cm (~8 px) away, 10 MPC steps
  multi:            push object 0 to the far side of object 1, which must stay in place (goal =
                    its own start pixel); going around it, the pusher passes in front of it
  push_15cm/30cm:   VF Table 3's short and long pushes given by a goal image (retrying)
  relocate, lift:   the gripper scene's tasks (`vismpc.envs.grasp_tasks`)

The scenes and task samplers are `vismpc.envs.visual_tasks`; one task's closed loop is
`vismpc.mpc.run_pixel_task`. Suites run their configurations on Ray workers (`workers`,
`ray_address`); every configuration's planner has the same seed (`settings.seed`), so results do
not depend on the worker count.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, replace
from functools import partial
from pathlib import Path

import numpy as np
import torch

from vismpc.checkpoint import load_checkpoint_meta
from vismpc.control import Hook
from vismpc.device import PRECISIONS, resolve_device, resolve_precision
from vismpc.envs import make_env
from vismpc.envs.grasp_tasks import GRASP_PLANS, GRASP_SAMPLERS
from vismpc.envs.visual_tasks import (
    ANYWHERE_PLANS,
    ENV_NAME,
    PAPER_PLANS,
    TEST_SEED_OFFSET,
    make_benchmark_env,
    sample_anywhere_task,
    sample_multi_task,
    sample_pushing_task,
)
from vismpc.errors import ConfigError
from vismpc.metrics import mean_std
from vismpc.mpc import ANYWHERE, PIXEL_COSTS, PixelTaskResult, PlanSettings, load_world, make_tracker, run_pixel_task
from vismpc.parallel import gpu_share, parallel_imap
from vismpc.viz import write_gif

# ---- benchmark suites -------------------------------------------------------------------------
SAMPLERS = {"pushing": sample_pushing_task, "pushing_short": partial(sample_pushing_task, distance="short"),
            "multi": sample_multi_task,
            # VF Table 3 (retrying): short 15 cm and long 30 cm pushes given by a goal image, and the
            # appendix's threshold curve: paper-distance pushes with up to 120 real steps
            "push_15cm": partial(sample_pushing_task, distance="15cm", goal_image=True),
            "push_30cm": partial(sample_pushing_task, distance="30cm", goal_image=True),
            "curve": partial(sample_pushing_task, distance="paper", goal_image=True),
            # a user's scene: the pusher where env.reset puts it, a goal 20-30 px from an object (issue 41)
            "anywhere": sample_anywhere_task,
            **GRASP_SAMPLERS}  # the gripper scene's (SCENES)
# the gripper scene's suites (VF §8.2.2, `vismpc.evaluate.grasp_tasks`): object relocation, 3-D lifts
SCENES = {kind: "grasp" for kind in GRASP_SAMPLERS}  # relocate, lift and their gripper-near forms
# MPC steps when settings.plans is None (each executes `repeat` = 3 real steps)
SUITE_PLANS = {"pushing": PAPER_PLANS, "pushing_short": 10, "multi": 10, "push_15cm": 12, "push_30cm": 20,
               "curve": 40, "anywhere": ANYWHERE_PLANS,
               **{kind: GRASP_PLANS for kind in GRASP_SAMPLERS}}


# our planner rows beside the paper's CEM (issue 41), as PlanSettings changes: iCEM with 100 -> 80 -> 64
# samples (0.41x the CEM's rollouts), alone and with the reach term (weight 1)
PLANNER_ROWS = {"icem": {"planner": "icem", "population": 100},
                "icem_reach": {"planner": ANYWHERE.planner, "population": ANYWHERE.population, "reach": ANYWHERE.reach}}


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

    def __call__(self, job: tuple[str, str, PlanSettings, int, int, bool],
                 hooks: Sequence[Hook] = ()) -> PixelTaskResult:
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
        return run_pixel_task(env, task, world, settings, record=record, hooks=hooks, tracker=tracker)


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
    if fields.get("planner") in _KEY_NAMES:
        fields["planner"] = _KEY_NAMES[fields["planner"]]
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
                   "run_reflex": False, "planner_options": (), "reach": 0.0}
# planners renamed since caches were written: the planner registry's `uniform` (one random sequence per
# plan) was PlanSettings.planner 'random', so its cached rows keep their keys
_KEY_NAMES = {"uniform": "random"}


def _weights_digest(checkpoint) -> str:
    weights = load_checkpoint_meta(checkpoint).get("files_sha256", {}).get("model.safetensors")
    if weights is None:
        raise ConfigError(f"{checkpoint}: meta.json has no weights hash; cannot key cached results on it")
    return weights


class JobCache:
    """Finished configurations of a long benchmark run, one JSON line each (key, `PixelTaskResult` without
    frames), appended and fsynced as each finishes, so a stopped run resumes where it was. A torn
    last line (killed mid-write) is cut off; lines of other keys are kept."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.results: dict[str, PixelTaskResult] = {}
        lines = self.path.read_text().splitlines() if self.path.is_file() else []
        for n, line in enumerate(lines, 1):
            try:
                row = json.loads(line)
                self.results[row["key"]] = PixelTaskResult(**row["result"])
            except (json.JSONDecodeError, KeyError, TypeError) as exc:
                if n < len(lines):
                    raise ConfigError(f"{self.path}:{n}: not a cached result ({exc}); "
                                      f"move the file away to start afresh") from exc
                with self.path.open("r+") as f:  # the torn last line: cut it so appends stay whole lines
                    f.truncate(len("".join(x + "\n" for x in lines[:-1]).encode()))

    def add(self, key: str, result: PixelTaskResult) -> None:
        row = {k: v for k, v in asdict(result).items() if k != "frames"}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as f:
            f.write(json.dumps({"key": key, "result": row}) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.results[key] = replace(result, frames=None)


def run_jobs(jobs: Sequence[tuple], device: str = "cpu", workers: int = 1, ray_address: str | None = None,
             progress: bool = True, cache: str | Path | None = None) -> list[PixelTaskResult]:
    """Runs `suite_jobs` (of any suites and checkpoints) on `workers` Ray workers (1: in this process).
    cache: a `JobCache` file; configurations found there are not rerun (except those that record a
    GIF), each finished one is added."""
    store = JobCache(cache) if cache is not None else None
    keys = [job_key(j, device) for j in jobs] if store else [None] * len(jobs)
    todo = [i for i, (j, k) in enumerate(zip(jobs, keys, strict=True))
            if store is None or j[5] or k not in store.results]
    out: list[PixelTaskResult | None] = [None if i in todo else store.results[keys[i]] for i in range(len(jobs))]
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


# a task's success: the (moved) object ends within this fraction of its start distance to the goal (the reach
# issue's rule, results/reach_push); on 'multi' also the stationary object within STATIONARY_PX of its start
SUCCESS_FRACTION = 1 / 3
STATIONARY_PX = 2.0


def summarize_suite(kind: str, results: Sequence[PixelTaskResult]) -> dict:
    """Per-task and aggregate figures of one suite's results, with `success` and `halved`: the
    fractions of tasks whose (moved) object ends within 1/3 and 1/2 of its start distance (on
    'multi' with the stationary object's improvement >= -`STATIONARY_PX` as well)."""
    imp = np.array([r.improvement_px for r in results])  # [n,P]
    final = np.array([r.final_dist_px for r in results])
    times = [t for r in results for t in r.plan_times_s]
    track = np.array([r.tracking_error_px for r in results])
    out = {"plan_time_s": mean_std(times),
           "tracking_error_px": [mean_std(track[:, p]) for p in range(track.shape[1])],
           "tasks": [{"start": r.start_dist_px, "final": r.final_dist_px, "tracking_error": r.tracking_error_px}
                     for r in results]}
    start = np.array([r.start_dist_px for r in results])
    kept = imp[:, 1] >= -STATIONARY_PX if kind == "multi" else np.ones(len(results), bool)
    out.update(success=float(np.mean((final[:, 0] <= SUCCESS_FRACTION * start[:, 0]) & kept)),
               halved=float(np.mean((final[:, 0] <= start[:, 0] / 2) & kept)))
    if kind.startswith("pushing"):
        out.update(start_dist_px=mean_std(start[:, 0]),
                   final_dist_px=mean_std(final[:, 0]), improvement_px=mean_std(imp[:, 0]))
    else:
        out.update(moved_improvement_px=mean_std(imp[:, 0]), stationary_improvement_px=mean_std(imp[:, 1]))
    return out
