"""Episodes the browser page runs: one `Run` per press of "run", on a background thread, through the
API's episode runners (`vismpc.api.plan_clicked_task`, `plan_keypoint_task`) with a `LiveView`
hook that turns every plan and real step into an event the page streams (server-sent events).

Events (dicts, JSON on the wire), in order:
    {"type": "progress", "message"}                      long actions (loading the model, the first plan)
    {"type": "reset", "image", "distance"}               the first camera image (PNG data URL)
    {"type": "plan", "step", "cost", "frame"}            a plan: its predicted cost and the method's picture
    {"type": "step", "step", "image", "distance"}        a real step: camera image, ground-truth distance
    {"type": "end", "summary"} | {"type": "error", "message"}
"""

from __future__ import annotations

import base64
import io
import json
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vismpc.control import Hook, PlanEvent, StepEvent
from vismpc.errors import VismpcError

log = logging.getLogger("vismpc.serve")


def png_data_url(image: np.ndarray) -> str:
    """`[h,w,3]` uint8 -> a `data:image/png;base64,...` URL."""
    import imageio.v3 as iio

    buf = io.BytesIO()
    iio.imwrite(buf, np.asarray(image, np.uint8), extension=".png")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def plain(value):
    """`value` as plain JSON data: numpy scalars and arrays to Python, NaN and infinities to None
    (the browser's JSON.parse refuses them)."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [plain(v) for v in (value.tolist() if isinstance(value, np.ndarray) else value)]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)


def json_text(value, **kwargs) -> str:
    """Strict JSON of `value` (`plain`): what the page and episode.json get."""
    return json.dumps(plain(value), allow_nan=False, **kwargs)


class LiveView(Hook):
    """Runner hook feeding a `Run`: forwards to the method's drawing hook `drawer` (VideoPanels,
    KeypointOverlay) and emits its newest frame at each plan, the camera image and `distance(info)`
    (ground truth: px or cm) at each step; `wants_stop` is the run's stop button."""

    def __init__(self, run: Run, drawer: Hook, frames: Callable[[], list], camera: str,
                 distance: Callable[[dict], float]) -> None:
        self.run, self.drawer, self.frames, self.camera, self.distance = run, drawer, frames, camera, distance

    def on_reset(self, obs, info, goal) -> None:
        self.drawer.on_reset(obs, info, goal)
        self.run.emit(type="reset", image=png_data_url(obs["rgb"][self.camera]), distance=self.distance(info))

    def on_plan(self, event: PlanEvent) -> None:
        self.drawer.on_plan(event)
        frames = self.frames()
        self.run.emit(type="plan", step=event.record.step, cost=event.record.predicted_cost,
                      frame=png_data_url(frames[-1]) if len(frames) else None)

    def on_step(self, event: StepEvent) -> None:
        self.drawer.on_step(event)
        self.run.emit(type="step", step=event.index + 1, image=png_data_url(event.obs["rgb"][self.camera]),
                      distance=self.distance(event.record.info), action=np.asarray(event.record.action).tolist())

    def on_end(self, record) -> None:
        self.drawer.on_end(record)

    def wants_stop(self) -> bool:
        return self.run.stop_requested.is_set()


@dataclass
class Run:
    """One episode the page started: its events (all kept, so a page that reconnects sees the whole
    episode), its folder (`episode.gif`, `episode.json`, `episode.rrd`) and its stop flag."""

    folder: Path
    id: str = field(default_factory=lambda: secrets.token_hex(8))
    events: list[dict] = field(default_factory=list)
    done: bool = False
    stop_requested: threading.Event = field(default_factory=threading.Event)
    changed: threading.Condition = field(default_factory=threading.Condition)

    def emit(self, **event) -> None:
        with self.changed:
            self.events.append(event)
            self.changed.notify_all()

    def events_after(self, n: int, timeout: float = 1.0) -> list[dict]:
        """The events after the first `n`, waiting up to `timeout` s for one."""
        with self.changed:
            if len(self.events) <= n and not self.done:
                self.changed.wait(timeout)
            return self.events[n:]

    def start(self, job: Callable[[Run], dict]) -> None:
        """Runs `job(run) -> summary` on a thread; writes `episode.json` and ends with an 'end' event,
        or an 'error' event with the one-line message of a `VismpcError` (or of anything else)."""
        def work():
            try:
                summary = job(self)
                summary["stopped"] = self.stop_requested.is_set()
                summary["recorded"] = (self.folder / "episode.rrd").is_file()
                steps = [e for e in self.events if e["type"] in ("plan", "step")]
                episode = {"summary": summary, "events": [{k: v for k, v in e.items() if k not in ("image", "frame")}
                                                          for e in steps]}
                (self.folder / "episode.json").write_text(json_text(episode, indent=1))
                self.emit(type="end", summary=summary)
            except VismpcError as e:
                self.emit(type="error", message=str(e))
            except Exception as e:  # the page shows a message, never a dead page; the log has the traceback
                log.exception("run %s failed", self.id)
                self.emit(type="error", message=f"internal error: {type(e).__name__}: {e}")
            finally:
                with self.changed:
                    self.done = True
                    self.changed.notify_all()

        self.folder.mkdir(parents=True, exist_ok=True)
        self.started = time.time()
        threading.Thread(target=work, name=f"vismpc-run-{self.id}", daemon=True).start()
