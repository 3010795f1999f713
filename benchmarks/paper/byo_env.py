"""Bring your own env (issue 43): Visual Foresight on two external envs, Gymnasium's MuJoCo
`Pusher-v5` and panda-gym's PyBullet `PandaPush-v3`, from random data to closed-loop control through
the user-facing path only, scored from each env's ground truth against the random, collection-policy
and hold baselines.

Per env, all resumable (the datasets and the trainings resume; every finished (row, task) is one
cached JSON line, `runs/cache/byo_env.tasks.jsonl`):
  1. `random.zarr`: `--episodes` episodes of `--length` frames of the collector's default policy for
     external envs (temporally correlated noise, `vismpc.data.collect.collect`, what `vismpc collect
     --env gym:<id>` runs), seed 0; an SNA trained on it with the `external` preset at 32x32
     (MODEL_SIZE, below) for `--steps` steps (`vismpc.api.train_method`, what `vismpc train sna
     --preset external --set model.height=32 --set model.width=32` runs);
  2. `seeking.zarr`: as many episodes, the same seeds, collected by the interaction-seeking policy
     over that SNA at its default settings (`vismpc.seeking.compare_collection`, `vismpc collect
     --policy seeking --model`); `object_motion`: the fraction of collected steps that move an
     object, from ground truth, random vs seeking (the issue's goal: seeking >= 3x random);
  3. the final SNA *continues training* (`train.init`; the `external` preset and its cosine schedule
     again) from the step-1 SNA for `--finetune-steps` steps on `mixed.zarr`, the random data with the
     seeking episodes appended (`vismpc.data.aggregate`; the held-out episodes stay the random
     data's); continuing rather than training afresh gives the model more steps for the same time and
     is the next round the seeking policy's docs describe. The registration network R (`vismpc train
     registration`, preset cpu, `--registration-steps` steps) on `mixed.zarr` at the data's 64x64;
  4. `--tasks` held-out tasks: seeds from TASK_SEED = 50,000 on, asserted disjoint from every collected
     episode's seed, a seed skipped if its object starts within MIN_START_M = 0.10 m of its goal (no
     task is done by standing still); the designated pixel on the object, its goal pixel on the env's
     own goal marker (`byo_hooks.object_to_marker`); 15 MPC steps of 3 env steps (45 env steps, every
     row alike). Rows: `video`, the best planner the library has for the env: iCEM
     (`vismpc.mpc.ANYWHERE`: 100 -> 80 -> 64 samples, 3 iterations, 5 blocks of 3 steps) with the
     reach term (the hooks `byo_hooks:panda_robot_pixel` and `byo_hooks:pusher_robot_pixel`: the end
     effector's predicted x-y from the proprio, projected at the object's centre height through the
     env's camera), predictor propagation; `video_retrying`, the same planner with
     `tracker="registration"` (Visual Foresight's retrying: R re-finds the designated pixel in the
     real image before every plan; there is no goal image, so only its start-image source);
     and the baselines `random`, `collection_policy`, `hold`
     (`vismpc.envs.baselines`). Every row runs through `vismpc.evaluate.external.SuiteWorker`, what
     `vismpc evaluate --env gym:<id>` runs (its `--reach 1 --robot-pixel byo_hooks:<env>_robot_pixel`,
     `--tracker registration --registration R`). Each task's scores are
     `vismpc.evaluate.external.score`'s (what it reports: the designated pixel's true distance to its goal at the
     start and the end, the gain, success, the belief's error, plan time), with keys added: the
     object's distance to the goal in metres from the ground truth (`start_dist_m`, `final_dist_m`),
     the distance the model believes is left (`believed_final_dist`, px), and the env's success rule.

The envs (settings fixed before any training; the results will also be checked on envs no benchmark
of ours uses):
- `Pusher-v5`: the top-down free camera at 64x64 (`PUSHER`), the arm's joint positions and velocities
  as proprio, ground truth the MuJoCo bodies object and goal. Success: the env's own distance,
  -info["reward_dist"] (3-D between the body origins, never below their 4.8 cm height offset), below
  SUCCESS_M = 0.10 m after the last step (the env has no success flag; the suite's success_px is not
  used for it).
- `PandaPush-v3` (`PANDA`; `pip install vismpc[panda]`), made as `byo_hooks`'s
  `PandaPushContinuing-v3`: the same env with its episodes run to the 50-step time limit instead of
  ended at success (vismpc's store holds fixed-length episodes, and panda-gym's reset puts about 8% of
  its cubes within the success distance already). Rendered on the CPU by PyBullet's Tiny renderer at
  64x64 from yaw 90, pitch -55, distance 0.6 m, looking at the table's centre [0, 0, 0] (PANDA_VIEW):
  from the front, across the table towards the robot, so the arm comes in from the top of the image
  and stays behind the cube, not in front of it; at -55 degrees the hand at its start height (0.2 m)
  covers the table only ~0.14 m behind its own footprint (a top-down view hides the cube under the
  hand, and panda-gym's default view, 1.4 m at yaw 45, shows the 4 cm cube as ~2 px); the 0.3 m square
  the cube and goal are drawn in spans about 35 px across and 24 px deep, the cube ~4 px. Chosen once,
  from renders of eight reset scenes, before any data was collected. Proprio `observation[0:6]`: the end effector's
  position and velocity; actions: its displacement (x 5 cm). Ground truth `byo_hooks:panda_objects`
  (cube and goal as world points, with the camera from `vismpc.envs.pybullet_truth`). Success: the
  env's own `info["is_success"]` (cube within 5 cm of the goal) after the last step. The Tiny renderer
  draws the translucent goal cube opaque: in the image it looks like a second cube.

The SNA works at 32x32 (MODEL_SIZE; the env's images, the clicks, the scores and R stay at 64x64): at
the data's 64x64 the seeking policy's default planner measured 1.44 CPU-s per env step on one thread
against 0.43 at 32x32 (~1.5 h per seeking dataset against ~25 min on two cores), and iCEM would take
~11 s per MPC step against a measured 5-6 s (estimated from the earlier run's quick CEM at 64x64, 5.8 s
for half iCEM's rollouts), past a 2-3 h budget per env; 32x32 is the library's own `cpu` preset size.
The cost: the ~4 px objects are ~2 px in the model's image.

Pusher-v5's proprio is `0:17`, the joint angles and velocities and the fingertip's position (the
robot's own state, its forward kinematics; the object and goal entries 17:23 are never fed to a model),
so that the reach term has a robot pixel there too. What does not work, said rather than faked:
retrying without a goal image registers to the start image only.

Run:  python benchmarks/paper/byo_env.py --workers 2   (both envs at the defaults below, about 1.7-2 h per
      env on 2 quiet CPU cores with the closed loop on two workers, see --help; `--envs Pusher-v5 --merge`
      one env, keeping the other's entry; `--smoke` runs every step at toy sizes into runs/byo-smoke)
Writes results/byo_env.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/paper/: byo_hooks (also for gym.make ids)

from vismpc.envs.adapters import GymEnvSpec  # noqa: E402
from vismpc.metrics import mean_std  # noqa: E402
from vismpc.mpc import ANYWHERE, PlanSettings  # noqa: E402
from vismpc.parallel import parallel_imap  # noqa: E402

CAMERA = {"distance": 1.4, "elevation": -89.0, "azimuth": 90.0, "lookat": [0.25, -0.25, -0.3]}
PUSHER = GymEnvSpec("Pusher-v5", kwargs={"width": 64, "height": 64, "default_camera_config": CAMERA},
                    proprio="0:17", distance_key="-reward_dist", ground_truth_bodies=("object", "goal"))
PANDA_VIEW = {"render_distance": 0.6, "render_yaw": 90, "render_pitch": -55, "render_target_position": [0, 0, 0]}
PANDA = GymEnvSpec("byo_hooks:PandaPushContinuing-v3",
                   kwargs={"renderer": "Tiny", "render_width": 64, "render_height": 64, **PANDA_VIEW},
                   images=("render",), proprio="observation[0:6]", success_key="is_success",
                   ground_truth="byo_hooks:panda_objects")

SUCCESS_M = 0.10            # Pusher: the env's distance below this after the last step
MIN_START_M = 0.10          # tasks whose object starts nearer its goal are skipped (never success at the start)
TASK_SEED = 50_000          # held-out task seeds from here on
COLLECT_SEED = 0            # collection: episode i has seed episode_seed(0, i), a 32-bit hash
SAMPLER = "byo_hooks:object_to_marker"
PLANS = 15                  # MPC steps per task (x repeat 3 = 45 env steps, every row)
RETRYING = "video_retrying"
MODEL_SIZE = {"model.height": 32, "model.width": 32}  # the SNA's image (`external` preset + this); data, clicks,
                                                      # scores and R stay at the env's 64x64


@dataclass(frozen=True)
class EnvSetup:
    """One env of the benchmark: its spec, the folder name, how success is decided and whether the
    hook giving the reach term its robot pixel (None: no reach term)."""

    key: str
    spec: GymEnvSpec
    folder: str
    success: str              # "env_flag": info["success"]; "distance": info["distance"] < SUCCESS_M
    robot_pixel: str | None


ENVS = {"Pusher-v5": EnvSetup("Pusher-v5", PUSHER, "pusher", "distance", "byo_hooks:pusher_robot_pixel"),
        "PandaPush-v3": EnvSetup("PandaPush-v3", PANDA, "panda", "env_flag", "byo_hooks:panda_robot_pixel")}


@dataclass(frozen=True)
class Sizes:
    """The budget (fixed before any result: the defaults are the real run's)."""

    episodes: int = 200
    length: int = 30
    steps: int = 3000               # SNA on the random data (the `external` preset's own budget)
    finetune_steps: int = 1500      # the SNA continued on random + seeking data
    registration_steps: int = 1500
    tasks: int = 20
    sna: dict = field(default_factory=dict)            # more `external` preset overrides (smoke: a toy model)
    registration: dict = field(default_factory=dict)   # more registration overrides
    seeking: dict = field(default_factory=dict)        # seeking policy options (default: its defaults)
    planner: dict = field(default_factory=dict)        # PlanSettings changes (smoke: a toy budget)


SMOKE = Sizes(episodes=2, length=6, steps=2, finetune_steps=2, registration_steps=2, tasks=1,
              sna={"model.channels": (4, 8), "model.horizon": 2, "model.eval_windows": 4, "train.batch_size": 2,
                   "train.eval_every": 2, "train.threads": 1},
              registration={"model.channels": (4, 8, 8), "train.batch_size": 2, "train.eval_every": 2,
                            "model.eval_pairs": 4},
              seeking={"population": 8, "elites": 2, "iterations": 1, "blocks": 2},
              planner={"population": 8, "elites": 2, "iterations": 1, "blocks": 2, "plans": 1})


def video_settings(setup: EnvSetup, sizes: Sizes) -> PlanSettings:
    """The video row's planner: ANYWHERE's iCEM, the reach term where the env has a robot-pixel hook."""
    changes = {"plans": PLANS, "reach": ANYWHERE.reach if setup.robot_pixel else 0.0, **sizes.planner}
    return replace(ANYWHERE, **changes)


# ---- timing, kept across resumed sessions -----------------------------------------------------------
class Timings:
    """Seconds spent per phase, summed over the sessions of a resumed run (`<work>/timing.json`): wall
    time as `<phase>_s`, this process's CPU time (all its threads) as `<phase>_cpu_s`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.values = json.loads(path.read_text()) if path.is_file() else {}

    def add(self, phase: str, seconds: float, cpu_seconds: float | None = None) -> None:
        self.values[f"{phase}_s"] = round(self.values.get(f"{phase}_s", 0.0) + seconds, 1)
        if cpu_seconds is not None:
            self.values[f"{phase}_cpu_s"] = round(self.values.get(f"{phase}_cpu_s", 0.0) + cpu_seconds, 1)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text(json.dumps(self.values, indent=1))


def timed(timings: Timings, phase: str, fn, *args, **kwargs):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    timings.add(phase, time.perf_counter() - t0, time.process_time() - c0)
    return out


# ---- steps 1-3: data and models ------------------------------------------------------------------
def mixed_dataset(random_path: Path, seeking_path: Path, out: Path):
    """`out`: the random store with the seeking store's episodes appended (`vismpc.data.aggregate`),
    resuming where an earlier run stopped."""
    from vismpc.data.aggregate import aggregate
    from vismpc.data.store import EpisodeStore

    base, seeking = EpisodeStore.open(random_path), EpisodeStore.open(seeking_path)
    have = EpisodeStore.open(out).n_episodes - base.n_episodes if out.exists() else 0
    seeds = seeking.episode_seeds
    return aggregate(random_path, out, ((int(seeds[k]), seeking.episode(k)) for k in range(have, seeking.n_episodes)))


def build(setup: EnvSetup, sizes: Sizes, work: Path, timings: Timings, progress: bool = True) -> dict:
    """Steps 1-3 for one env: datasets, object motion, the final SNA and R; returns their paths and figures."""
    from vismpc.api import train_method
    from vismpc.data.collect import collect
    from vismpc.seeking import compare_collection

    spec = setup.spec
    store = timed(timings, "collect_random", collect, spec, work / "random.zarr", sizes.episodes, sizes.length,
                  seed=COLLECT_SEED, progress=progress)
    timed(timings, "train_sna", train_method, "sna", store.path, work / "sna_random", "external",
          {"train.steps": sizes.steps, **MODEL_SIZE, **sizes.sna}, progress=progress)
    motion = timed(timings, "collect_seeking", compare_collection, spec, work / "sna_random", work, sizes.episodes,
                   sizes.length, seed=COLLECT_SEED, options=sizes.seeking or None, device="cpu", progress=progress)
    mixed = timed(timings, "aggregate", mixed_dataset, work / "random.zarr", work / "seeking.zarr",
                  work / "mixed.zarr")
    timed(timings, "finetune_sna", train_method, "sna", mixed.path, work / "sna", "external",
          {"train.steps": sizes.finetune_steps, "train.init": str((work / "sna_random").resolve()),
           **MODEL_SIZE, **sizes.sna}, progress=progress)
    timed(timings, "train_registration", train_method, "registration", mixed.path, work / "registration", "cpu",
          {"model.camera": spec.resolved().images[0], "train.steps": sizes.registration_steps, **sizes.registration},
          progress=progress)
    return {"motion": motion, "model": work / "sna", "registration": work / "registration",
            "collected_seeds": {int(s) for s in np.concatenate([store.episode_seeds, mixed.episode_seeds])},
            "steps_per_dataset": store.n_steps, "episodes": store.n_episodes}


# ---- step 4: the closed loop -----------------------------------------------------------------------
def held_out_tasks(setup: EnvSetup, n: int, collected: set[int]):
    """The first `n` task seeds from TASK_SEED on whose object starts MIN_START_M or more from its goal
    (none a collection seed), with the sampler's pixels."""
    from vismpc.envs.ground_truth import load_hook
    from vismpc.evaluate.external import sample_task

    sampler, env, tasks, seed = load_hook(SAMPLER, "task sampler"), setup.spec.make(), [], TASK_SEED
    try:
        while len(tasks) < n:
            if seed in collected:
                raise AssertionError(f"task seed {seed} is a collection seed")
            _, info = env.reset(seed=seed)
            if object_goal_m(info) >= MIN_START_M:
                tasks.append(sample_task(sampler, env, seed, SAMPLER))
            seed += 1
        size = tuple(env.sizes[env.camera_names[0]])
    finally:
        env.close()
    return tasks, size


def object_goal_m(info: dict) -> float:
    """The object's distance to the goal (m), objects 0 and 1 of the ground truth's world points."""
    gt = info["ground_truth"]
    points = np.stack([np.asarray(v, float) for v in gt.values()]) if isinstance(gt, dict) else np.asarray(gt, float)
    return float(np.linalg.norm(points[0] - points[1]))


def make_worker_class():
    from vismpc.evaluate.external import SuiteWorker

    class ByoWorker(SuiteWorker):
        """The suite's worker with the retrying row, the metres and the env's success rule: `worker((row, i))`
        -> (scores, wall s, CPU s)."""

        def __init__(self, suite, setup: EnvSetup, retrying: PlanSettings) -> None:
            super().__init__(suite)
            self.setup, self.retrying = setup, retrying

        def __call__(self, job: tuple[str, int]) -> tuple[dict, float, float]:
            t0, c0 = time.perf_counter(), time.process_time()
            return self.scores(job), time.perf_counter() - t0, time.process_time() - c0

        def scores(self, job: tuple[str, int]) -> dict:
            from vismpc.control import PolicyController, run_episode
            from vismpc.envs.adapters import env_action_spec
            from vismpc.envs.baselines import baseline
            from vismpc.evaluate.external import VIDEO, score

            row, i = job
            task, s = self.suite.tasks[i], self.suite
            belief = None
            if row in (VIDEO, RETRYING):
                episode, belief = self.video(task, s.settings if row == VIDEO else self.retrying)
            else:
                controller = PolicyController(baseline(row), self.env, env_action_spec(self.env), seed=task.seed)
                episode = run_episode(self.env, controller, None, s.steps, seed=task.seed, options=task.options)
            out = score(episode, task, s.success_px, belief)
            out["start_dist_m"], out["final_dist_m"] = (object_goal_m(episode.initial_info),
                                                        object_goal_m(episode.final_info))
            if self.setup.success == "distance":
                out["success"] = bool(out["env_distance"] < SUCCESS_M)
            out["believed_final_dist"] = None if belief is None else float(
                np.linalg.norm(np.asarray(belief) - np.asarray(task.goals), axis=1).mean())
            return out

    return ByoWorker


class TaskCache:
    """Finished (row, task) scores, one JSON line each, appended and fsynced as each finishes; a torn
    last line (a run killed mid-write) is dropped."""

    def __init__(self, path: Path) -> None:
        self.path, self.results = path, {}
        lines = path.read_text().splitlines() if path.is_file() else []
        for n, line in enumerate(lines, 1):
            try:
                row = json.loads(line)
                self.results[row["key"]] = row["result"]
            except (json.JSONDecodeError, KeyError, TypeError):
                if n < len(lines):
                    raise
                with path.open("r+") as f:
                    f.truncate(len("".join(x + "\n" for x in lines[:-1]).encode()))

    def add(self, key: str, result: dict) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as f:
            f.write(json.dumps({"key": key, "result": result}) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.results[key] = result


ROWS = ("video", RETRYING, "random", "collection_policy", "hold")


def evaluate(setup: EnvSetup, sizes: Sizes, built: dict, cache: TaskCache, timings: Timings,
             progress: bool = True, workers: int = 1) -> dict:
    """Step 4 for one env: every row on every held-out task (cached as each finishes, in job order), the rows
    summarised; `workers` > 1: the tasks on that many Ray workers of one torch thread each."""
    from vismpc.evaluate.external import SUCCESS_FRACTION, ExternalSuite, summarize
    from vismpc.evaluate.video_push import _weights_digest
    from vismpc.registry import method_of

    model, registration = built["model"], built["registration"]
    tasks, (h, w) = held_out_tasks(setup, sizes.tasks, built["collected_seeds"])
    settings = video_settings(setup, sizes)
    retrying = replace(settings, tracker="registration", registration=str(registration))
    suite = ExternalSuite(setup.spec, str(model), method_of(model).name, settings, tuple(tasks),
                          round(SUCCESS_FRACTION * min(h, w), 2), robot_pixel=setup.robot_pixel)
    digests = {"model": _weights_digest(model), "registration": _weights_digest(registration)}
    key = lambda row, task: json.dumps([setup.key, row, task.to_dict(), digests["model"],  # noqa: E731
                                        digests["registration"] if row == RETRYING else None,
                                        asdict(retrying if row == RETRYING else settings), suite.steps,
                                        setup.success])
    jobs = [(row, i) for i in range(len(tasks)) for row in ROWS]
    todo = [job for job in jobs if key(job[0], tasks[job[1]]) not in cache.results]
    make = partial(make_worker_class(), suite, setup, retrying)
    it = parallel_imap(make, todo, workers, progress=f"byo {setup.key} tasks" if progress else None,
                       done=len(jobs) - len(todo), unit="task")
    try:
        for (row, i), (scores, wall_s, cpu_s) in zip(todo, it, strict=True):
            cache.add(key(row, tasks[i]), scores)
            timings.add(f"evaluate_{row}", wall_s, cpu_s)
    finally:
        it.close()
    episodes = {row: [cache.results[key(row, t)] for t in tasks] for row in ROWS}
    rows = {}
    for row, scores in episodes.items():
        r = summarize(scores)
        r["start_dist_m"], r["final_dist_m"] = (mean_std([s[k] for s in scores]) for k in ("start_dist_m",
                                                                                            "final_dist_m"))
        r["gain_m"] = mean_std([s["start_dist_m"] - s["final_dist_m"] for s in scores])
        believed = [s["believed_final_dist"] for s in scores if s["believed_final_dist"] is not None]
        r["believed_final_dist"] = mean_std(believed) if believed else None
        rows[row] = r
    success = ("the env's own info['is_success'] after the last step (cube within 5 cm of the goal)"
               if setup.success == "env_flag" else
               f"the env's distance -info['reward_dist'] below {SUCCESS_M} m after the last step")
    return {"rows": rows, "tasks": [t.to_dict() for t in tasks], "episodes": episodes, "success": success,
            "settings": {"video": asdict(settings), RETRYING: asdict(retrying)}, "steps": suite.steps,
            "units": "px (the 64x64 camera image); *_m: metres", "planner": planner_label(settings)}


def planner_label(settings: PlanSettings) -> str:
    reach = f" + reach (weight {settings.reach:g})" if settings.reach > 0 else ""
    return (f"{settings.planner}{reach}: population {settings.population}, {settings.iterations} iterations, "
            f"{settings.blocks} blocks of {settings.repeat} steps, {settings.plans} MPC steps")


# ---- the report -------------------------------------------------------------------------------------
def run_env(setup: EnvSetup, sizes: Sizes, work: Path, cache: TaskCache, progress: bool = True,
            workers: int = 1) -> dict:
    """Steps 1-4 for one env; its entry of results/byo_env.json."""
    from vismpc.checkpoint import load_checkpoint_meta

    folder = work / setup.folder
    timings = Timings(folder / "timing.json")
    built = build(setup, sizes, folder, timings, progress)
    result = evaluate(setup, sizes, built, cache, timings, progress, workers)
    motion = built["motion"]
    ratio = motion["seeking"] / motion["random"] if motion["random"] > 0 else None
    train_s = {name: load_checkpoint_meta(folder / name)["training"].get("train_time_s")
               for name in ("sna_random", "sna", "registration")}
    steps = built["steps_per_dataset"]
    t = timings.values
    per_step = {"collect_random_s_per_env_step": _per(t.get("collect_random_s"), steps),
                "collect_seeking_s_per_env_step": _per(t.get("collect_seeking_s"), steps),
                "sna_s_per_train_step": _per(train_s["sna_random"], sizes.steps),
                "finetune_s_per_train_step": _per(train_s["sna"], sizes.finetune_steps),
                "registration_s_per_train_step": _per(train_s["registration"], sizes.registration_steps)}
    return {"gym_id": setup.spec.id, "env_spec": setup.spec.to_dict(), "planner": result.pop("planner"),
            "rows": result.pop("rows"),
            "object_motion": {"random": motion["random"], "seeking": motion["seeking"]},
            "object_motion_ratio": None if ratio is None else round(ratio, 2),
            "object_motion_goal_met": None if ratio is None else bool(ratio >= 3),
            "seeking_policy": motion["seeking_policy"],
            "data": {"episodes": built["episodes"], "length": sizes.length, "steps_per_dataset": steps},
            "training": {"sna_random_steps": sizes.steps, "finetune_steps": sizes.finetune_steps,
                         "registration_steps": sizes.registration_steps, "train_time_s": train_s},
            "timing_s": dict(t), "per_step_s": per_step, **result}


def _per(total, n):
    return None if total is None or not n else round(total / n, 4)


def markdown(result: dict) -> str:
    def cell(v, digits=1):
        return "n/a" if v is None else f"{v[0]:.{digits}f} ± {v[1]:.{digits}f}"

    lines = ["# Bring your own env: Visual Foresight on two external envs\n",
             "Each env: random data, an SNA (`external` preset), interaction-seeking data from it, the SNA "
             "continued on both and a registration network, then closed loop on held-out tasks (designated "
             "pixel on the object, goal pixel on the env's goal marker), every row the same env steps. Pixel "
             "distances are the designated pixel's true position (ground truth, which no model sees) to its goal "
             "in the 64x64 image; metres the object's to the goal.\n"]
    for name, env in result["envs"].items():
        m = env["object_motion"]
        lines += [f"## {name}\n",
                  f"{len(env['tasks'])} tasks, {env['steps']} env steps each; video: {env['planner']}. "
                  f"Success: {env['success']}.\n",
                  "| row | n | start (px) | final (px) | gain (px) | final (m) | gain (m) | success "
                  "| belief error (px) | believed left (px) | plan time (s) |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for row, r in env["rows"].items():
            lines.append(f"| {row} | {r['n']} | {cell(r['start_dist'])} | {cell(r['final_dist'])} | {cell(r['gain'])} "
                         f"| {cell(r['final_dist_m'], 3)} | {cell(r['gain_m'], 3)} | {r['success_rate']:.2f} | "
                         f"{cell(r['belief_error'])} | {cell(r['believed_final_dist'])} | {cell(r['plan_s'], 2)} |")
        ratio = env["object_motion_ratio"]
        lines.append(f"\nSteps that move an object (ground truth), {env['data']['episodes']} episodes of "
                     f"{env['data']['length']} frames each: random {100 * m['random']:.1f}%, seeking "
                     f"{100 * m['seeking']:.1f}%" + ("" if ratio is None else f" ({ratio:.1f}x)") + ".\n")
        p = env.get("provenance")
        if p:
            cpu = p["machine"].get("cpu", "?") if isinstance(p.get("machine"), dict) else p.get("machine")
            lines.append(f"Made {p.get('date', '?')} at commit {str(p.get('commit', '?'))[:7]} on {cpu}: "
                         f"`{p.get('command', '?')}`\n")
    lines.append(f"Rerun: `{result.get('command', 'python benchmarks/paper/byo_env.py')}`\n")
    return "\n".join(lines)


def run(envs: list[str], sizes: Sizes, work: Path, out: Path | None, cache_path: Path,
        progress: bool = True, merge: bool = False, workers: int = 1) -> dict:
    """Every env of `envs` (keys of ENVS), then the report (`out`: written there, None: not written;
    `merge`: the other envs of an existing `out.json` kept, each with its own provenance, so the envs can
    be run in different sessions or on different machines)."""
    cache = TaskCache(cache_path)
    result = {"envs": {name: run_env(ENVS[name], sizes, work, cache, progress, workers)
                     for name in envs},
              "sizes": asdict(sizes), "task_seed": TASK_SEED, "min_start_m": MIN_START_M,
              "collect_seed": COLLECT_SEED, "sampler": SAMPLER}
    if out is not None:
        from provenance import stamp
        from vismpc.evaluate.report import write_report

        result = stamp(result)
        provenance = {k: result[k] for k in ("commit", "commit_dirty", "machine", "command", "date") if k in result}
        for entry in result["envs"].values():
            entry["provenance"] = provenance
        old = out.with_suffix(".json")
        if merge and old.is_file():
            kept = {k: v for k, v in json.loads(old.read_text())["envs"].items() if k not in result["envs"]}
            result["envs"] = {**kept, **result["envs"]}
        write_report(out, result, markdown(result))
    return result


def main() -> None:
    d = Sizes()
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Time at the defaults on 2 quiet CPU cores (AMD EPYC), from short runs of this script at real model "
               "sizes (Pusher / PandaPush): random collection 0.12 / 0.06 s per env step (12 / 6 min), SNA ~0.4 s "
               "per step at 32x32 (~21 min), seeking collection 0.25 s per env step (~25 min), the continued SNA "
               "(~10 min), R 0.35-0.45 s per step (~9-11 min), the closed loop ~55-60 min for 20 tasks (iCEM 5-6 s "
               "per MPC step, 15 per task, for video and for video_retrying; the baselines ~10 s per task); about "
               "2.1-2.3 h per env, 4.5 h for both.")
    ap.add_argument("--envs", default=",".join(ENVS), help=f"comma-separated subset of {', '.join(ENVS)} "
                    "(default: both)")
    ap.add_argument("--episodes", type=int, default=d.episodes, help="episodes per dataset, random and seeking "
                    "(default %(default)s)")
    ap.add_argument("--length", type=int, default=d.length, help="frames per episode (default %(default)s)")
    ap.add_argument("--steps", type=int, default=d.steps, help="SNA training steps on the random data (default "
                    "%(default)s)")
    ap.add_argument("--finetune-steps", type=int, default=d.finetune_steps, help="SNA steps continued on "
                    "random + seeking data (default %(default)s)")
    ap.add_argument("--registration-steps", type=int, default=d.registration_steps, help="registration network "
                    "steps (default %(default)s)")
    ap.add_argument("--tasks", type=int, default=d.tasks, help="held-out tasks per env (default %(default)s)")
    ap.add_argument("--smoke", action="store_true", help="toy sizes and models into runs/byo-smoke (checks that "
                    "every step runs; writes runs/byo-smoke/byo_env.{json,md}, never results/)")
    ap.add_argument("--work", type=Path, default=None, help="datasets and models (default runs/byo)")
    ap.add_argument("--out", type=Path, default=None, help="report prefix (default results/byo_env)")
    ap.add_argument("--merge", action="store_true", help="keep the other envs already in <out>.json (each with "
                    "its commit, machine and command): run the envs in separate sessions")
    ap.add_argument("--workers", type=int, default=1, help="processes for the closed-loop tasks (Ray workers of one "
                    "torch thread each; 1: in this process; the collections and trainings use this process's "
                    "threads) (default %(default)s)")
    args = ap.parse_args()
    if args.workers < 1:
        ap.error(f"--workers must be at least 1, got {args.workers}")
    envs = [e.strip() for e in args.envs.split(",") if e.strip()]
    unknown = [e for e in envs if e not in ENVS]
    if unknown:
        ap.error(f"unknown envs {unknown}: choose from {', '.join(ENVS)}")
    if args.smoke:
        sizes, work = SMOKE, args.work or Path("runs/byo-smoke")
        out = args.out or work / "byo_env"
    else:
        sizes = replace(d, episodes=args.episodes, length=args.length, steps=args.steps,
                        finetune_steps=args.finetune_steps, registration_steps=args.registration_steps,
                        tasks=args.tasks)
        work, out = args.work or Path("runs/byo"), args.out or Path("results/byo_env")
    run(envs, sizes, work, out, work / "tasks.jsonl" if args.smoke else Path("runs/cache") / f"{out.name}.tasks.jsonl",
        merge=args.merge, workers=args.workers)


if __name__ == "__main__":
    main()
