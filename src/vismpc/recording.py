"""Episode recordings a user scrubs through: `RerunRecorder`, a runner hook that writes an episode
to a Rerun `.rrd` file (`pip install 'vismpc[record]'`, open with `rerun FILE.rrd`).

Everything sits on one timeline, `step` (real env steps): the camera images after every step, the
action and the env's distance measure, and at each plan its predicted cost and planning time plus
what the method saw, given by a `views(event)` function of the method (Visual Foresight: the
predicted images of the chosen plan, the designated-pixel heatmaps, believed and goal pixels;
keypoints: current, goal and planned keypoints in 2-D and 3-D). Views are plain arrays tagged
with a kind, so methods need not import Rerun:

    {"camera/top/goal": ("points2d", [P,2] (row, col)), "prediction/top/h0": ("image", [h,w,3] uint8),
     "world/keypoints": ("points3d", [K,3] metres), "world/plan": ("strip3d", [T,3])}

Entity paths: `camera/<name>` (images; 2-D marks below it), `prediction/...`, `world/...`
(3-D, metres), `plan/cost`, `plan/time_s`, `action/<d>`, `env/distance`, `env/reward`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from vismpc.control import Hook, PlanEvent, StepEvent
from vismpc.errors import ConfigError, WriteError

__all__ = ["RerunRecorder", "read_recording"]

Views = Callable[[PlanEvent], dict[str, tuple[str, np.ndarray]]]
COLOURS = {"goal": (0, 220, 0), "designated": (255, 255, 255), "keypoints": (40, 120, 255),
           "goal_keypoints": (255, 60, 60), "plan": (255, 230, 0), "true_designated": (255, 0, 255),
           "true_objects": (255, 0, 255)}


def _rerun():
    try:
        import rerun as rr
    except ImportError as e:
        raise ConfigError("recordings need the Rerun SDK: pip install 'vismpc[record]' (rerun-sdk)") from e
    return rr


def _colour(entity: str):
    return COLOURS.get(entity.rsplit("/", 1)[-1])


class RerunRecorder(Hook):
    """Writes the episode to `path` (.rrd) while it runs. views: the method's `PlanEvent -> {entity:
    (kind, array)}` (kinds 'image' [h,w,3] uint8, 'points2d' [N,2] (row, col), 'points3d' [N,3],
    'strip2d' [N,2], 'strip3d' [N,3], 'scalar'); truth: `info -> {entity: (kind, array)}` for
    simulator ground truth after reset and every step, with names that say so (e.g.
    `camera/top/true_designated`, `world/true_objects`)."""

    def __init__(self, path: str | Path, views: Views | None = None, truth: Callable[[dict], dict] | None = None,
                 app_id: str = "vismpc") -> None:
        rr = _rerun()
        self.path = Path(path)
        if self.path.suffix != ".rrd":
            raise ConfigError(f"{self.path}: a recording file ends in .rrd")
        self.rr, self.views, self.truth = rr, views, truth
        self.stream = rr.RecordingStream(app_id)
        existed = self.path.is_file()
        try:  # streamed straight to `path` (a stopped episode keeps what was logged); a failure to start
            self.path.parent.mkdir(parents=True, exist_ok=True)  # (a full disk) is one line, no empty file
            self.stream.save(str(self.path))
        except (OSError, RuntimeError) as exc:  # Rerun's save reports I/O errors as RuntimeError
            if not existed and self.path.is_file() and self.path.stat().st_size == 0:
                self.path.unlink()
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            raise WriteError(f"{self.path}: the recording could not be written ({reason})") from exc
        self.step = 0

    # ---- logging -------------------------------------------------------------------------------
    def log(self, entity: str, kind: str, value) -> None:
        """Logs one array of `kind` (see the class docstring) at the current step."""
        rr, value = self.rr, np.asarray(value)
        colour = _colour(entity)
        if kind == "image":
            self.stream.log(entity, rr.Image(value))
        elif kind == "points2d":
            self.stream.log(entity, rr.Points2D(value.reshape(-1, 2)[:, ::-1], colors=colour, radii=1.0))
        elif kind == "points3d":
            self.stream.log(entity, rr.Points3D(value.reshape(-1, 3), colors=colour, radii=0.005))
        elif kind == "strip2d":
            self.stream.log(entity, rr.LineStrips2D([value.reshape(-1, 2)[:, ::-1]], colors=colour))
        elif kind == "strip3d":
            self.stream.log(entity, rr.LineStrips3D([value.reshape(-1, 3)], colors=colour))
        elif kind == "scalar":
            self.stream.log(entity, rr.Scalars(float(value)))
        else:
            raise ConfigError(f"unknown recording kind {kind!r} for {entity}")

    def _at(self, step: int) -> None:
        self.step = step
        self.stream.set_time("step", sequence=step)

    def _observation(self, obs, info: dict) -> None:
        for cam, image in (obs.get("rgb", {}) if isinstance(obs, dict) else {}).items():
            self.log(f"camera/{cam}", "image", image)
        if info.get("distance") is not None:
            self.log("env/distance", "scalar", info["distance"])
        for entity, (kind, value) in (self.truth(info) if self.truth else {}).items():
            self.log(entity, kind, value)

    # ---- hook ----------------------------------------------------------------------------------
    def on_reset(self, obs, info, goal) -> None:
        self._at(0)
        self._observation(obs, info)

    def on_plan(self, event: PlanEvent) -> None:
        self._at(event.record.step)
        self.log("plan/cost", "scalar", event.record.predicted_cost)
        self.log("plan/time_s", "scalar", event.record.plan_time_s)
        for entity, (kind, value) in (self.views(event) if self.views else {}).items():
            self.log(entity, kind, value)

    def on_step(self, event: StepEvent) -> None:
        self._at(event.index + 1)
        for d, a in enumerate(np.asarray(event.record.action, float).reshape(-1)):
            self.log(f"action/{d}", "scalar", a)
        self.log("env/reward", "scalar", event.record.reward)
        self._observation(event.obs, event.record.info)

    def on_end(self, record) -> None:
        self.close()

    def close(self) -> None:
        """Flushes the file (also done at the episode's end)."""
        self.stream.flush()
        self.stream.disconnect()


def read_recording(path: str | Path) -> dict[str, int]:
    """The entities of a `.rrd` recording and how many rows (logged steps) each holds, read with the
    Rerun SDK's reader: e.g. {"/camera/top": 16, "/plan/cost": 5, ...}."""
    _rerun()
    from rerun.chunk import RrdReader

    if not Path(path).is_file():
        raise ConfigError(f"{path}: no such recording")
    rows: dict[str, int] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows
