"""The goal-classifier suite (Visual Foresight §8.3): few-shot accuracy on held-out tasks with novel
objects, and MPC towards goals given as K example images, in three settings — `plain` (a pair of
novel objects), `distractors` (two more small objects in the scene) and `sequential` (two tasks of
the pair one after the other, each until its scorer says done) — success judged from the
simulator's poses (`relation_labels`). Rows: the meta-learned classifier (`caml`), the same
network trained from scratch on the K positives plus random negatives (`scratch`) and the pixel
distance to the goal examples (`distance`). A row `METHOD/VARIANT` plans with one of
`vismpc.evaluate.video_push.PLANNER_ROWS` instead (ours, issue 41; the reach term needs a designated
pixel, which this interface has not).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vismpc.methods.classifier.goals import (
    RELATIONS,
    SCENE,
    GoalExamples,
    bearing_offset_deg,
    object_catalogue,
    planar_poses,
    random_placement,
    relation_labels,
    scene_objects,
)

SETTINGS = ("plain", "distractors", "sequential")
METHODS = ("caml", "scratch", "distance")
DIRECTIONAL = (0, 1, 2, 3)  # left_of, right_of, behind, in_front_of


def few_shot_accuracy(examples: GoalExamples, classifier: str | Path, k: int = 5, query: int = 10,
                      seed: int = 0, scratch_negatives: int = 20, size: tuple[int, int] = (32, 32),
                      progress: bool = True) -> dict:
    """Accuracy (threshold 0.5) of each method on every task of `examples` with at least k + query
    positives and query negatives: adapted from k positives, tested on `query` other positives and
    `query` negatives. The from-scratch baseline's negatives are random images of the same pair
    (unlabelled, as a user would have them). Returns {"tasks": n, method: accuracy, ...}."""
    from tqdm import tqdm

    from vismpc.methods.classifier.model import to_input
    from vismpc.methods.classifier.sequence import goal_scorer

    rng = np.random.default_rng([seed, 11])
    tasks = [t for t in examples.tasks(k + query) if len(examples.task_indices(*t)[1]) >= query]
    correct = {m: [] for m in METHODS}
    for pair, rel in tqdm(tasks, desc="few-shot tasks", disable=not progress):
        pos, neg = examples.task_indices(pair, rel)
        pos, neg = rng.permutation(pos), rng.permutation(neg)
        support, test = pos[:k], np.concatenate([pos[k:k + query], neg[:query]])
        labels = np.r_[np.ones(query), np.zeros(query)]
        pool = np.setdiff1d(np.flatnonzero(examples.pairs == pair), support)
        negatives = examples.images[rng.choice(pool, scratch_negatives, replace=False)]
        x = to_input(examples.images[test], size)
        for m in METHODS:
            scorer = goal_scorer(m, examples.images[support], classifier, negatives, size, seed=seed)
            correct[m].append(float(((scorer.prob(x).numpy() >= 0.5) == (labels > 0.5)).mean()))
    return {"tasks": len(tasks), **{m: float(np.mean(v)) for m, v in correct.items()},
            "per_relation": {RELATIONS[r]: {m: float(np.mean([c for c, (_, rr) in zip(correct[m], tasks, strict=True)
                                                               if rr == r])) for m in METHODS}
                             for r in sorted({r for _, r in tasks})}}


@dataclass(frozen=True)
class GoalTask:
    """MPC task `index` of a setting: the pair (index into the examples' pair list), its relations
    (one, or two in order for `sequential`) and how many distractors the scene has."""

    index: int
    setting: str
    pair: int
    relations: tuple[int, ...]
    distractors: int


def mpc_task(index: int, setting: str, n_pairs: int) -> GoalTask:
    """Task `index`: pair `index % n_pairs`, a directional relation cycling with the index (and, for
    `sequential`, then the opposite one); fixed before any result is seen."""
    first = DIRECTIONAL[(index + index // n_pairs) % 4]
    second = {0: 1, 1: 0, 2: 3, 3: 2}[first]
    relations = (first, second) if setting == "sequential" else (first,)
    return GoalTask(index, setting, index % n_pairs, relations, 2 if setting == "distractors" else 0)


def row_method(row: str, settings):
    """(method, plan settings) of row `METHOD` (the paper's planner, `settings`) or `METHOD/VARIANT`
    (`settings` changed by `PLANNER_ROWS[VARIANT]`)."""
    from dataclasses import replace

    from vismpc.errors import ConfigError
    from vismpc.evaluate.video_push import PLANNER_ROWS

    method, _, variant = row.partition("/")
    if method not in METHODS:
        raise ConfigError(f"unknown goal-classifier row {row!r}: the method is one of {', '.join(METHODS)}")
    if not variant:
        return method, settings
    if variant not in PLANNER_ROWS or PLANNER_ROWS[variant].get("reach"):
        usable = [v for v, c in PLANNER_ROWS.items() if not c.get("reach")]
        raise ConfigError(f"unknown planner row {variant!r} for goal images: choose from {', '.join(usable)} "
                          "(the reach term needs a designated pixel)")
    return method, replace(settings, **PLANNER_ROWS[variant])


class GoalTaskRunner:
    """One worker: `runner((setting, method, index, seed))` runs that MPC episode and returns its
    success and the steps at which each task was judged done (by the scorer and by the simulator)."""

    def __init__(self, examples_path: str, sna: str, classifier: str, settings, k: int = 5, device: str = "cpu"):
        from vismpc.envs.tabletop import TabletopPushEnv

        torch.set_num_threads(1)
        self.examples = GoalExamples.load(examples_path)
        self.sna, self.classifier, self.settings, self.k, self.device = sna, classifier, settings, k, device
        self.objects = object_catalogue(self.examples.split)
        self.envs = {d: TabletopPushEnv("angled", **{**SCENE, "n_distractors": d}) for d in (0, 2)}
        self.world = None  # the SNA's world model, loaded (and compiled) once for all this worker's episodes

    def start_state(self, task: GoalTask, seed: int):
        """A random placement of the task's pair where none of its relations holds yet."""
        env = self.envs[task.distractors]
        a, b = self.examples.pair_list[task.pair]
        rng = np.random.default_rng([seed, 12, task.index, SETTINGS.index(task.setting)])
        for _ in range(200):
            poses = random_placement(env, scene_objects((self.objects[a], self.objects[b]), task.distractors, rng),
                                     rng, spread=0.06)
            if poses is not None and all(relation_labels(poses)[r] == 0 for r in task.relations):
                return env, env.get_state()
        raise RuntimeError(f"no start state for task {task}")

    def __call__(self, job: tuple[str, str, int, int]) -> dict:
        return self.run(job)

    def run(self, job: tuple[str, str, int, int], out_gif: str | Path | None = None) -> dict:
        """The episode of `job` (setting, method, task index, seed); `out_gif`: also its GIF."""
        from vismpc.methods.classifier.sequence import goal_scorer
        from vismpc.mpc import run_goal_images_task
        from vismpc.viz import write_gif

        setting, row, index, seed = job
        method, settings = row_method(row, self.settings)
        task = mpc_task(index, setting, len(self.examples.pair_list))
        rng = np.random.default_rng([seed, 13, index])
        goal_sets, negatives = [], None
        for r in task.relations:
            pos, _ = self.examples.task_indices(task.pair, r)
            if len(pos) < self.k:
                raise ValueError(f"pair {task.pair} has {len(pos)} positives of {RELATIONS[r]}: make more scenes")
            goal_sets.append(self.examples.images[rng.choice(pos, self.k, replace=False)])
        if method == "scratch":
            pool = np.flatnonzero(self.examples.pairs == task.pair)
            negatives = self.examples.images[rng.choice(pool, 20, replace=False)]
        scorers = [goal_scorer(method, g, self.classifier, negatives, seed=seed) for g in goal_sets]
        env, state = self.start_state(task, seed)
        if self.world is None:
            from vismpc.mpc import load_world

            self.world = load_world(self.sna, self.settings, self.device)
        result = run_goal_images_task(self.world, scorers, settings, env, state, seed, goal_images=goal_sets)
        if out_gif is not None:
            write_gif(out_gif, result["frames"], fps=4)
        episode = result["episode"]
        poses = np.stack([planar_poses(np.asarray(i["object_pose"])[:2])
                          for i in (episode.initial_info, *(s.info for s in episode.steps))])  # [T+1,2,3]
        truth = relation_labels(poses[1:])  # [T,R] from the simulator
        true_done = [next((t + 1 for t in range(len(truth)) if truth[t, r] == 1), None) for r in task.relations]
        final = truth[-1]
        if setting == "sequential":
            first = true_done[0]
            success = first is not None and bool(final[task.relations[1]] == 1) and len(truth) > first
        else:
            success = bool(final[task.relations[0]] == 1)
        return {"setting": setting, "method": row, "index": index, "pair": task.pair,
                "relations": [RELATIONS[r] for r in task.relations], "success": success,
                "scorer_done_at": result["done_at"], "true_done_at": true_done, "steps": len(truth),
                "plan_time_s": result["plan_time_s"],
                # why a task failed: each relation's bearing offset (start, best, end; degrees, 35 needed)
                # and how far each object of the pair moved (cm)
                "offset_deg": [[round(float(o), 1) for o in (off[0], off.min(), off[-1])]
                               for off in (bearing_offset_deg(poses, RELATIONS[r]) for r in task.relations)],
                "moved_cm": (100 * np.linalg.norm(poses[-1, :, :2] - poses[0, :, :2], axis=-1)).round(2).tolist()}


__all__ = ["GoalTask", "GoalTaskRunner", "METHODS", "SETTINGS", "few_shot_accuracy", "mpc_task", "row_method"]
