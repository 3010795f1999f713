"""Planning towards goals given as example images (Visual Foresight §5.4.2, §8.3.1): the cost of a
video model's predictions under a goal scorer, and the sequential setting — MPC on task one until
its classifier says the real image shows success, then task two, and so on.

`GoalSequence` is a runner hook: after every real step it scores the camera image with the
current task's scorer and moves to the next task when the success probability reaches
`threshold`; with two or more tasks the episode stops once every task is done (a single task runs
the whole budget: nothing comes after it). Its `goal(t)` is the runner's `goal_fn`,
so the plan made after t real steps is for the task current then; `GoalSequenceCost` scores the
last predicted frame of each candidate with that task's scorer (cost = -probability, or the
distance baseline's distance).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from torch import Tensor

from vismpc.control import Hook, StepEvent
from vismpc.errors import ConfigError
from vismpc.methods.classifier.model import GoalScorer, to_input


@dataclass
class GoalSequenceCost:
    """`(pred, goal) -> [B]`: `scorers[goal].cost` of the last predicted frame `pred.images[:, -1]`."""

    scorers: Sequence[GoalScorer]

    def __call__(self, pred, goal) -> Tensor:
        return self.scorers[int(goal)].cost(pred.images[:, -1].float())


class GoalSequence(Hook):
    """Tracks which task is current: task k is done at the first real step whose camera image
    `scorers[k]` scores at least `threshold` (the real images of `camera`, scored at the scorer's
    size). `done_at[k]` is that step (None: not reached); `probs` every step's probability of the
    task current then."""

    def __init__(self, scorers: Sequence[GoalScorer], camera: str, threshold: float = 0.5) -> None:
        self.scorers, self.camera, self.threshold = list(scorers), camera, threshold
        self.reset()

    def reset(self) -> None:
        self.current, self.done_at, self.probs = 0, [None] * len(self.scorers), []

    def goal(self, t: int) -> int:
        return min(self.current, len(self.scorers) - 1)

    def _score(self, obs, step: int) -> None:
        if self.current >= len(self.scorers):
            return
        scorer = self.scorers[self.current]
        p = float(scorer.prob(to_input(np.asarray(obs["rgb"][self.camera])[None], scorer.size))[0])
        self.probs.append(p)
        if p >= self.threshold:
            self.done_at[self.current] = step
            self.current += 1

    def on_reset(self, obs, info, goal) -> None:
        self.reset()

    def on_step(self, event: StepEvent) -> None:
        self._score(event.obs, event.index + 1)

    def wants_stop(self) -> bool:
        return len(self.scorers) > 1 and self.current >= len(self.scorers)


class GoalPanels(Hook):
    """Runner hook keeping one picture per plan: the camera image | the last predicted frame of the
    chosen plan (the frame the goal scorer judges), both 3x upscaled: `frames`."""

    def __init__(self, world, camera: str) -> None:
        self.world, self.camera, self.frames = world, camera, []

    def on_reset(self, obs, info, goal) -> None:
        self.frames = []

    def on_plan(self, event) -> None:
        from vismpc.viz import upscale

        pred = self.world.rollout(event.state, event.record.plan[None])
        last = (pred.images[0, -1].permute(1, 2, 0).float().cpu().numpy() * 255).round().astype(np.uint8)
        real = np.asarray(event.obs["rgb"][self.camera])
        last = upscale(last, max(1, real.shape[0] // last.shape[0]))
        self.frames.append(upscale(np.concatenate([real, last], 1), 3))


GOAL_SCORERS = ("caml", "scratch", "distance")


def goal_scorer(kind: str, goal_images: np.ndarray, classifier: str | Path | None = None, negatives=None,
                size: tuple[int, int] = (32, 32), device: str = "cpu", seed: int = 0) -> GoalScorer:
    """A `GoalScorer` from K goal images (uint8 `[K,h,w,3]`): 'caml' (the meta-learned classifier
    `classifier` adapted to them, VF §5.4.2), 'scratch' (the same network trained from a random
    start on them plus `negatives`, random scene images) or 'distance' (pixel distance, §8.3's
    baseline)."""
    from vismpc.methods.classifier.model import DistanceScorer, adapt, load_classifier
    from vismpc.methods.classifier.model import train_from_scratch as scratch

    if kind not in GOAL_SCORERS:
        raise ConfigError(f"unknown goal scorer {kind!r}: {', '.join(GOAL_SCORERS)}")
    if kind == "distance":
        return DistanceScorer(goal_images, size, device)
    if classifier is None:
        raise ConfigError(f"goal scorer {kind!r} needs a classifier checkpoint (`vismpc train classifier`)")
    net = load_classifier(classifier, device)
    if kind == "caml":
        return adapt(net, goal_images, device)
    if negatives is None or len(negatives) == 0:
        raise ConfigError("the from-scratch classifier needs negative images (random scenes)")
    return scratch(net.config, goal_images, negatives, seed=seed, device=device)


def goal_images_frames(frames: np.ndarray, done_at: Sequence[int | None], goal_images: Sequence[np.ndarray]
                       ) -> np.ndarray:
    """GIF frames: each camera frame `[T,h,w,3]` beside a column of the current task's first three
    goal images (task k is current until its `done_at`)."""
    from vismpc.viz import upscale

    done = [d if d is not None else len(frames) for d in done_at]
    columns = [np.concatenate(list(np.asarray(g)[:3]), 0) for g in goal_images]
    h = frames.shape[1]
    columns = [upscale(c, max(1, h // c.shape[0])) for c in columns]
    pad = lambda c: np.pad(c, ((0, max(0, h - c.shape[0])), (4, 0), (0, 0)), constant_values=255)[:h]
    return np.stack([np.concatenate([f, pad(columns[min(sum(t >= d for d in done), len(columns) - 1)])], 1)
                     for t, f in enumerate(frames)])
