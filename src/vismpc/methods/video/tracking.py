"""Re-localising designated pixels from the real image in closed loop: retrying (Visual Foresight
§5.2, §8.2, Table 3).

Predictor propagation (`world.DesignatedPixelPropagation`) moves the designated-pixel
distributions by the model's own prediction of what was executed, so a misprediction is never
corrected. A `Tracker` instead finds each designated pixel in the current real image before every
plan; the `Relocalisation` runner hook puts the designated distributions there and sets the cost's
weights, so each plan starts from where the objects really are:

- `RegistrationTracker` (§5.2, eqs. 7-10): R registers the current image to the start image at
  the designated pixels and, when a goal image is given, to the goal image at the goal pixels;
  each designated pixel gets two sources with eq. 10's weights, and the cost is `Σ_i λ_i c_i`
  of the expected distances (eq. 5) of each source to the goal pixel. λ is normalised over each
  designated pixel's own sources (start, goal), so that with several designated pixels an object
  that registers well does not mute the others' costs (the paper normalises over all sources).
- `MILTracker`: OpenCV's multiple-instance-learning tracker [31] on a box around each clicked
  pixel, updated on every real frame (the frames are upscaled for it: a 64x64 image gives the
  tracker's features too few pixels).
- `OracleTracker`: the simulator's ground truth (the designated pixel's object's projected point),
  the paper's upper bound on registration.

All pixel coordinates are (row, col) in the observation image of the world model's camera.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from vismpc.control import Hook, PlanEvent, StepEvent
from vismpc.costs import registration_weights
from vismpc.errors import ConfigError

TRACKERS = ("propagation", "registration", "mil", "oracle")


@dataclass
class Located:
    """Where the designated pixels are now: `points [N,2]` the sources of the designated
    distributions, `goals [N,2]` their goal pixels, `weights [N]` their cost weights (λ x the
    user's), `estimate [P,2]` each designated pixel's best estimate (its sources' λ-weighted mean)
    and `lam [N]` (eq. 10; 1 for one source). Sources are source-major: N = S x P."""

    points: np.ndarray
    goals: np.ndarray
    weights: np.ndarray
    estimate: np.ndarray
    lam: np.ndarray


def single_source(points: np.ndarray, goals: np.ndarray, weights: np.ndarray) -> Located:
    """One source per designated pixel (trackers that give one position each)."""
    p = len(points)
    return Located(np.asarray(points, float), np.asarray(goals, float), np.asarray(weights, float),
                   np.asarray(points, float), np.ones(p))


class Tracker(ABC):
    """`start` with the first observation and the task, `step` after every real step, `locate`
    before every plan (each tracker defines it)."""

    name = "tracker"

    def start(self, obs: dict, info: dict, designated: np.ndarray, goals: np.ndarray, weights: np.ndarray,
              goal_obs: dict | None = None) -> None:
        self.designated, self.goals = np.asarray(designated, float), np.asarray(goals, float)
        self.weights = np.asarray(weights, float)
        self.obs, self.info, self.goal_obs = obs, info, goal_obs

    def step(self, obs: dict, info: dict) -> None:
        self.obs, self.info = obs, info

    @abstractmethod
    def locate(self) -> Located:
        """Where the designated pixels are in the latest observation."""


class RegistrationTracker(Tracker):
    """Eqs. 7-10 with a trained R (`vismpc.methods.video.registration.Registration`) on `camera`.
    `warped` keeps the last current image warped onto the start and goal images (Fig. 8)."""

    name = "registration"

    def __init__(self, registration, camera: str) -> None:
        self.registration, self.camera = registration, camera
        self.warped: dict[str, torch.Tensor] = {}

    def locate(self) -> Located:
        current = self.obs["rgb"][self.camera]
        found, errors, self.warped["start"] = self.registration.track(current, self.obs0, self.designated)
        sources, errs = [found.numpy()], [errors]
        if self.goal_obs is not None:
            at_goal, goal_err, self.warped["goal"] = self.registration.track(
                current, self.goal_obs["rgb"][self.camera], self.goals)
            sources.append(at_goal.numpy())
            errs.append(goal_err)
        lam = registration_weights(torch.stack(errs, 1)).numpy()  # [P,S] eq. 10 over each pixel's sources
        pts = np.concatenate(sources)  # [S*P,2], source-major
        estimate = np.einsum("ps,spk->pk", lam, np.stack(sources))
        return Located(pts, np.tile(self.goals, (lam.shape[1], 1)), (lam.T * self.weights).reshape(-1), estimate,
                       lam.T.reshape(-1))

    def start(self, obs, info, designated, goals, weights, goal_obs=None) -> None:
        super().start(obs, info, designated, goals, weights, goal_obs)
        self.obs0 = obs["rgb"][self.camera]
        self.warped = {}

    def panels(self) -> list[np.ndarray]:
        """Fig. 8's rows for the latest `locate`: the current image warped onto the start image (the
        designated pixels in red) and onto the goal image (goal pixels in blue), uint8 `[h,w,3]`."""
        from vismpc.methods.video.viz import mark_pixels

        out = []
        for key, pts, colour in (("start", self.designated, (255, 0, 0)), ("goal", self.goals, (0, 90, 255))):
            if key in self.warped:
                img = (self.warped[key].permute(1, 2, 0).clamp(0, 1).numpy() * 255).round().astype(np.uint8)
                out.append(mark_pixels(img, pts, colour))
        return out


class MILTracker(Tracker):
    """OpenCV's MIL tracker per designated pixel: a `box`-pixel square around it in the start image
    (observation pixels), frames upscaled `upscale` times for the tracker; a lost track keeps its
    last position. Each designated pixel's estimate is its box centre plus the click's offset."""

    name = "mil"

    def __init__(self, camera: str, box: int = 10, upscale: int = 4) -> None:
        self.camera, self.box, self.upscale = camera, box, upscale

    def _frame(self, obs: dict) -> np.ndarray:
        import cv2

        rgb = obs["rgb"][self.camera]
        big = cv2.resize(rgb, None, fx=self.upscale, fy=self.upscale, interpolation=cv2.INTER_CUBIC)
        return np.ascontiguousarray(big[..., ::-1])  # BGR, as OpenCV expects

    def start(self, obs, info, designated, goals, weights, goal_obs=None) -> None:
        import cv2

        super().start(obs, info, designated, goals, weights, goal_obs)
        frame, u, half = self._frame(obs), self.upscale, self.box / 2
        self.trackers, self.centres = [], self.designated.copy()
        for r, c in self.designated:
            tracker = cv2.TrackerMIL_create()
            x0, y0 = (c + 0.5 - half) * u, (r + 0.5 - half) * u  # pixel centre c covers [c, c+1) * u
            tracker.init(frame, (int(round(x0)), int(round(y0)), int(round(self.box * u)), int(round(self.box * u))))
            self.trackers.append(tracker)
        self.lost = [0] * len(self.trackers)

    def step(self, obs, info) -> None:
        super().step(obs, info)
        frame, u = self._frame(obs), self.upscale
        for k, tracker in enumerate(self.trackers):
            ok, (x, y, w, h) = tracker.update(frame)
            if ok:
                self.centres[k] = [(y + h / 2) / u - 0.5, (x + w / 2) / u - 0.5]
            else:
                self.lost[k] += 1

    def locate(self) -> Located:
        return single_source(self.centres.copy(), self.goals, self.weights)


class OracleTracker(Tracker):
    """Ground truth from the simulator: `truth(info) -> [P,2]` (e.g. `Task.tracked_pixels`)."""

    name = "oracle"

    def __init__(self, truth: Callable[[dict], np.ndarray]) -> None:
        self.truth = truth

    def locate(self) -> Located:
        return single_source(np.asarray(self.truth(self.info), float), self.goals, self.weights)


class Relocalisation(Hook):
    """Runner hook: before every plan the tracker finds the designated pixels in the current real
    image, the world model's designated distributions are put there (`world.set_designated`) and
    the cost's weights set (`cost.weights`); `goal(t)` is the matching goal for `run_episode`'s
    `goal_fn` (model coordinates, one per source). `located` is the latest `Located`; `history`
    every plan's estimate `[P,2]`; `final` the estimate after the last step."""

    def __init__(self, world, tracker: Tracker, cost, designated, goals, weights, goal_obs: dict | None = None):
        if not hasattr(cost, "weights"):
            raise ConfigError("re-localisation needs a cost with per-pixel weights (PixelDistanceCost)")
        self.world, self.tracker, self.cost = world, tracker, cost
        self.task = (np.asarray(designated, float), np.asarray(goals, float), np.asarray(weights, float))
        self.goal_obs = goal_obs
        self._goal = world.to_model(self.task[1]).to(world.device)
        self.located: Located | None = None
        self.history: list[np.ndarray] = []
        self.final: np.ndarray | None = None

    def goal(self, t: int) -> torch.Tensor:
        return self._goal

    def _apply(self) -> None:
        loc = self.tracker.locate()
        if not np.isfinite(loc.points).all() or not np.isfinite(loc.weights).all():
            raise ConfigError(f"{self.tracker.name} tracker returned non-finite positions or weights")
        self.located = loc
        self.world.set_designated(loc.points)
        self.cost.weights = [float(w) for w in loc.weights]
        self._goal = self.world.to_model(loc.goals).to(self.world.device)
        self.history.append(loc.estimate)

    def on_reset(self, obs, info, goal) -> None:
        self.tracker.start(obs, info, *self.task, goal_obs=self.goal_obs)
        self.history = []
        self._apply()

    def on_step(self, event: StepEvent) -> None:
        self.tracker.step(event.obs, event.record.info)

    def on_executed(self, event: PlanEvent) -> None:
        self._apply()

    def on_end(self, record) -> None:
        self.final = self.located.estimate  # located after the last executed block (on_executed)
