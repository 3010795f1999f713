"""A closed-loop suite on any external env (`vismpc evaluate --env gym:<id>`): a video model's
planner and the baselines of `vismpc.envs.baselines` (random, collection_policy, hold) on the same
tasks, scored from the env's ground truth (`vismpc.envs.ground_truth`), which no model sees.

A task (`PixelGoalTask`) is an env seed (and optional reset options) with designated pixels and
their goal pixels `[P,2]`, (row, col) in the env's first camera image (the one ground truth is
given in, and the model's). Tasks come from pixel pairs (`pixel_tasks`: the clicks of `vismpc plan
--show`, all in one scene) or from a sampler hook, `module:function`:

    sampler(env, seed) -> {"designated": [P,2], "goals": [P,2], "options": {...}}   # options optional
                          # or the pair (designated, goals)

called on the wrapped env (a `PixelEnv`: `env.object_pixels()`, `env.sizes`, `env.unwrapped`) just
after `env.reset(seed=seed)`. Every episode starts from `env.reset(seed=seed, options=options)`
again, so a sampler reads the scene and leaves it as the seed (and the options) make it.
`vismpc.envs.ground_truth.random_object_goal` is a sampler for any env with ground truth.

Every row runs each task for the same real steps (the video row's MPC steps x repeat, the
baselines acting every step). Per task: the designated pixels' ground-truth distance to their goals
at the start and the end (each follows its nearest object, `pixel_task_truth`), the gain (start -
final), success (the env's own success flag after the last step, info "success", where the env
reports one; else the final distance within `success_px`), the belief's error (the video row: where
the model believes the designated pixels end vs the truth) and the planning time per step. The
(row, task) jobs run on `vismpc.parallel` workers; results do not depend on how many.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import numpy as np

from vismpc.control import PolicyController, run_episode
from vismpc.envs.adapters import GymEnvSpec, env_action_spec
from vismpc.envs.baselines import BASELINES, baseline
from vismpc.envs.ground_truth import load_hook, pixel_task_truth
from vismpc.envs.visual_tasks import PAPER_PLANS
from vismpc.errors import ConfigError
from vismpc.evaluate.report import write_report
from vismpc.metrics import mean_std
from vismpc.mpc import PlanSettings, check_env_pixels, env_world, robot_pixel_hook, run_env_pixel_task
from vismpc.parallel import parallel_map

VIDEO = "video"
ROWS = (VIDEO, *BASELINES)  # video, random, collection_policy, hold
SUCCESS_FRACTION = 0.1  # the default success distance: a tenth of the image's shorter side (6.4 px at 64x64)
NO_GROUND_TRUTH = ("needs the env's ground truth: give --ground-truth module:function (object positions, see "
                   "vismpc.envs.ground_truth) or, for MuJoCo envs, --ground-truth-bodies")


@dataclass(frozen=True)
class PixelGoalTask:
    """Designated pixels and their goals `[P,2]` (row, col) in the scene of `env.reset(seed, options)`."""

    seed: int
    designated: tuple[tuple[float, float], ...]
    goals: tuple[tuple[float, float], ...]
    options: dict | None = None

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self), default=repr))


def _pixels(value, what: str, where: str) -> tuple[tuple[float, float], ...]:
    """`[P,2]` finite numbers as a tuple of (row, col) pairs, or one line naming `where`."""
    try:
        p = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {what} must be [P,2] numbers (row, col), got {value!r}") from exc
    p = p[None] if p.ndim == 1 else p
    if p.ndim != 2 or p.shape[1] != 2 or len(p) == 0 or not np.isfinite(p).all():
        raise ConfigError(f"{where}: {what} must be [P,2] finite numbers (row, col), got {p.tolist()}")
    return tuple((float(r), float(c)) for r, c in p)


def pixel_tasks(seed: int, designated, goals) -> list[PixelGoalTask]:
    """One task per (designated, goal) pixel pair, all in the scene of `env.reset(seed)`."""
    designated, goals = _pixels(designated, "designated pixels", "--start-pixel"), _pixels(goals, "goal pixels",
                                                                                           "--goal-pixel")
    if len(designated) != len(goals):
        raise ConfigError(f"give one --goal-pixel per --start-pixel (got {len(designated)} and {len(goals)})")
    return [PixelGoalTask(seed, (d,), (g,)) for d, g in zip(designated, goals, strict=True)]


def sample_task(sampler, env, seed: int, name: str) -> PixelGoalTask:
    """`sampler(env, seed)` (after `env.reset(seed=seed)`) as a task; one line naming the hook if its
    answer is not one (see the module docstring)."""
    env.reset(seed=seed)
    try:
        answer = sampler(env, seed)
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"task sampler {name} raised {type(exc).__name__}: {exc}") from exc
    if isinstance(answer, dict):
        unknown = sorted(set(answer) - {"designated", "goals", "options"})
        if unknown or not {"designated", "goals"} <= set(answer):
            raise ConfigError(f"task sampler {name} returned keys {sorted(answer)}: give designated, goals and "
                              f"optionally options")
        designated, goals, options = answer["designated"], answer["goals"], answer.get("options")
    elif isinstance(answer, (tuple, list)) and len(answer) == 2:
        (designated, goals), options = answer, None
    else:
        raise ConfigError(f"task sampler {name} returned {type(answer).__name__}: give {{'designated': [P,2], "
                          f"'goals': [P,2]}} or the pair (designated, goals)")
    where = f"task sampler {name} (seed {seed})"
    designated, goals = _pixels(designated, "designated", where), _pixels(goals, "goals", where)
    if len(designated) != len(goals):
        raise ConfigError(f"{where}: one goal per designated pixel, got {len(designated)} and {len(goals)}")
    if options is not None and not isinstance(options, dict):
        raise ConfigError(f"{where}: options must be a dict of env.reset options, got {type(options).__name__}")
    return PixelGoalTask(seed, designated, goals, options)


def make_tasks(spec: GymEnvSpec, sampler: str | None = None, start_pixels=(), goal_pixels=(), n: int = 10,
               seed: int = 0) -> tuple[list[PixelGoalTask], tuple[int, int]]:
    """The suite's tasks and the first camera's image size (h, w): from the sampler hook
    `module:function`, seeds `seed .. seed+n-1`, or from pixel pairs in the scene of `seed`; each
    pixel checked to lie in the image, the env checked to give ground truth."""
    if bool(sampler) == bool(start_pixels or goal_pixels):
        raise ConfigError("give tasks as --task-sampler module:function or as --start-pixel/--goal-pixel pairs "
                          "(one of the two)")
    env = spec.make()
    try:
        _, info = env.reset(seed=seed)
        if "object_pixels" not in info:
            raise ConfigError(f"evaluating {spec.name} {NO_GROUND_TRUTH}")
        size = tuple(env.sizes[env.camera_names[0]])
        if sampler:
            fn = load_hook(sampler, "task sampler")
            tasks = [sample_task(fn, env, seed + i, sampler) for i in range(n)]
        else:
            tasks = pixel_tasks(seed, start_pixels, goal_pixels)
    finally:
        env.close()
    h, w = size
    for task in tasks:
        bad = [p for p in (*task.designated, *task.goals) if not (0 <= p[0] < h and 0 <= p[1] < w)]
        if bad:
            raise ConfigError(f"task of seed {task.seed}: pixels {[list(p) for p in bad]} lie outside the {h}x{w} "
                              f"image of camera {env.camera_names[0]!r} (row, col)")
    return tasks, size


@dataclass(frozen=True)
class ExternalSuite:
    """What the suite runs: the env (with its ground truth), the video checkpoint (`method`: its
    name, for the table) and its plan settings, the tasks, the rows, the success distance (px)."""

    env: GymEnvSpec
    model: str
    method: str
    settings: PlanSettings
    tasks: tuple[PixelGoalTask, ...]
    success_px: float
    rows: tuple[str, ...] = ROWS
    device: str = "cpu"
    workers: int = 1
    ray_address: str | None = None
    robot_pixel: str | None = None  # the reach term's robot-pixel hook, module:function (`vismpc.mpc.robot_pixel_hook`)

    def __post_init__(self) -> None:
        unknown = [r for r in self.rows if r not in ROWS]
        if unknown:
            raise ConfigError(f"unknown rows {unknown}: choose from {', '.join(ROWS)}")

    @property
    def plans(self) -> int:
        return PAPER_PLANS if self.settings.plans is None else self.settings.plans

    @property
    def steps(self) -> int:
        """Real steps of every episode, in every row."""
        return self.plans * self.settings.repeat


class SuiteWorker:
    """One env (and the model, loaded at the first video job): `worker((row, i))` -> task i's scores
    in that row (a `vismpc.parallel` worker)."""

    def __init__(self, suite: ExternalSuite) -> None:
        self.suite, self.env, self.world, self.loaded = suite, suite.env.make(), None, {}

    def __call__(self, job: tuple[str, int]) -> dict:
        row, i = job
        task, s = self.suite.tasks[i], self.suite
        belief = None
        if row == VIDEO:
            episode, belief = self.video(task, s.settings)
        else:
            controller = PolicyController(baseline(row), self.env, env_action_spec(self.env), seed=task.seed)
            episode = run_episode(self.env, controller, None, s.steps, seed=task.seed, options=task.options)
        return score(episode, task, s.success_px, belief)

    def video(self, task: PixelGoalTask, settings: PlanSettings):
        """One video episode of `task` with `settings` (its tracker; the reach term through the suite's
        robot-pixel hook): `(EpisodeRecord, belief [P,2])`."""
        world = self._world()
        goals = check_env_pixels(world, task.designated, task.goals)
        robot = None
        if settings.reach > 0 and self.suite.robot_pixel:
            robot = robot_pixel_hook(self.suite.robot_pixel, self.env, world)
        return run_env_pixel_task(self.env, world, np.asarray(task.designated), goals, settings, seed=task.seed,
                                  options=task.options, robot=robot, loaded=self.loaded)

    def _world(self):
        if self.world is None:
            self.world = env_world(self.suite.model, self.suite.settings, self.env, self.suite.device)
            first = self.env.camera_names[0]
            if self.world.config.camera != first:
                raise ConfigError(f"ground truth is given in the env's first camera {first!r}; the model sees "
                                  f"{self.world.config.camera!r}: train it on {first!r} (--camera)")
        return self.world

    def close(self) -> None:
        self.env.close()


def score(episode, task: PixelGoalTask, success_px: float, belief=None) -> dict:
    """One episode's ground-truth scores (px; see the module docstring); `belief`: the model's
    designated pixels `[P,2]` at the end (None for a baseline)."""
    if "object_pixels" not in episode.initial_info or "object_pixels" not in episode.final_info:
        raise ConfigError(f"scoring {NO_GROUND_TRUTH}")
    truth = pixel_task_truth(task.designated, task.goals, episode.initial_info["object_pixels"],
                             episode.final_info["object_pixels"])
    start, final = float(truth["start_dist_px"].mean()), float(truth["final_dist_px"].mean())
    own = "success" in episode.final_info
    error = None if belief is None else float(np.linalg.norm(np.asarray(belief) - truth["final_px"], axis=1).mean())
    distance = episode.final_info.get("distance")
    return {"seed": task.seed, "start_dist": start, "final_dist": final, "gain": start - final,
            "success": bool(episode.final_info["success"]) if own else final <= success_px,
            "success_from_env": own, "belief_error": error,
            "plan_s": float(np.mean(episode.plan_times_s)) if episode.plans else 0.0, "steps": len(episode.steps),
            "object_offset_px": float(truth["object_offset_px"].max()),
            "env_distance": None if distance is None else float(distance)}


def summarize(scores: list[dict]) -> dict:
    """A row: final_dist, start_dist, gain, belief_error, plan_s as [mean, std] (None where not
    measured), success_rate, n; env_final_distance where the env reports a distance."""
    out = {k: mean_std([s[k] for s in scores]) for k in ("final_dist", "start_dist", "gain", "plan_s")}
    errors = [s["belief_error"] for s in scores if s["belief_error"] is not None]
    out["belief_error"] = mean_std(errors) if errors else None
    out["success_rate"] = round(float(np.mean([s["success"] for s in scores])), 3)
    out["n"] = len(scores)
    distances = [s["env_distance"] for s in scores if s["env_distance"] is not None]
    if distances:
        out["env_final_distance"] = mean_std(distances)
    return out


def run_external_suite(suite: ExternalSuite) -> dict:
    """Runs every row on every task (a progress bar over the episodes) and returns the report: rows
    (`summarize`), per-episode scores, tasks, settings, how success was decided."""
    jobs = [(row, i) for row in suite.rows for i in range(len(suite.tasks))]
    results = parallel_map(partial(SuiteWorker, suite), jobs, suite.workers, suite.ray_address,
                           progress=f"evaluate {suite.env.name}")
    episodes = {row: [r for (name, _), r in zip(jobs, results, strict=True) if name == row] for row in suite.rows}
    own = {s["success_from_env"] for scores in episodes.values() for s in scores}
    success = ("the env's info 'success' after the last step" if own == {True} else
               f"final distance <= {suite.success_px:g} px" if own == {False} else
               f"the env's info 'success' where it reports one, else final distance <= {suite.success_px:g} px")
    gt = suite.env.ground_truth or (f"MuJoCo bodies {','.join(suite.env.ground_truth_bodies)}"
                                    if suite.env.ground_truth_bodies else None)
    return {"suite": "external", "env": suite.env.name, "env_spec": suite.env.to_dict(), "ground_truth": gt,
            "model": suite.model, "method": suite.method, "settings": asdict(suite.settings),
            "mpc_steps": suite.plans, "steps": suite.steps, "units": "px", "success": success,
            "success_px": suite.success_px, "rows": {row: summarize(s) for row, s in episodes.items()},
            "tasks": [t.to_dict() for t in suite.tasks], "episodes": episodes}


def row_label(result: dict, row: str) -> str:
    """`video (sna + icem + reach, registration)`: the model, planner, reach term and tracker; baselines by name."""
    if row != VIDEO:
        return row
    s = result["settings"]
    reach = " + reach" if s.get("reach", 0) > 0 else ""
    tracker = "" if s.get("tracker", "propagation") == "propagation" else f", {s['tracker']}"
    return f"video ({result['method']} + {s['planner']}{reach}{tracker})"


def markdown(result: dict) -> str:
    """The report's table: one line per row."""
    def cell(v, digits=1):
        return "n/a" if v is None else f"{v[0]:.{digits}f} ± {v[1]:.{digits}f}"

    env_distance = any("env_final_distance" in r for r in result["rows"].values())
    head = ["row", "n", "start (px)", "final (px)", "gain (px)", "success", "belief error (px)", "plan time (s)",
            *(["env distance"] if env_distance else [])]
    lines = [f"# Closed loop on {result['env']}\n",
             f"{len(result['tasks'])} tasks, {result['steps']} env steps each ({result['mpc_steps']} MPC steps of "
             f"{result['settings']['repeat']} for the video row; the baselines act every step). Model "
             f"`{result['model']}`. Distances: the designated pixels' ground truth ({result['ground_truth']}) to "
             f"their goals, in pixels of the camera image; no model sees it. Success: {result['success']}.\n",
             "| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
    for row, r in result["rows"].items():
        cells = [row_label(result, row), str(r["n"]), cell(r["start_dist"]), cell(r["final_dist"]), cell(r["gain"]),
                 f"{r['success_rate']:.2f}", cell(r["belief_error"]), cell(r["plan_s"], 3)]
        if env_distance:
            cells.append(cell(r.get("env_final_distance"), 3))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_external_report(result: dict, out: str | Path) -> tuple[Path, Path]:
    """Writes `<out>.json` and `<out>.md` (`vismpc.evaluate.report`); returns their paths."""
    out = Path(out)
    write_report(out, result, markdown(result), echo=False)
    return out.with_suffix(".json"), out.with_suffix(".md")
