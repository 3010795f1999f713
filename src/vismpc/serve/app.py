"""`vismpc serve`: the browser page over the one episode runner (Starlette + uvicorn).

Why Starlette and a small hand-written page rather than Gradio: the page needs exact pixel clicks on
a camera image, a live stream of frames per plan and step, and a stop button; with Starlette those
are a `<canvas>` click handler, server-sent events (a plain streaming response) and one POST, in
about 600 lines we control, on two small well-kept packages (starlette, uvicorn) instead of Gradio's
~40 (pandas, pydantic, fastapi, huggingface-hub...), and a real-browser test can drive it by
element ids.

Security: bound to 127.0.0.1 unless `--host` says otherwise; the page reaches only the models found
under the `--models` folders (chosen by name, never by path) and each run's own output folder under
`--out`; goal-image uploads are size-, type- and shape-checked (`vismpc.image_input`, the CLI's rule:
the camera's size, the header read before any pixel is decoded, off the event loop) and kept in
memory; no shell. Every request is checked before it does anything: bodies at most 2 MB (an image)
or 64 KB (a run request), refused from Content-Length and while they arrive (413); run requests
strict JSON (finite numbers of at most 15 digits, nested at most 8 deep, only the page's fields);
query integers in ASCII digits. A bad request gets a 4xx with one line, never a 500.

Routes:
    GET  /                          the page          GET  /api/catalogue        models, trackers, defaults
    GET  /api/scene?method&seed     camera image(s)   POST /api/goal-image        raw PNG/JPEG body -> id
    POST /api/run (JSON)            start an episode  GET  /api/runs/{id}/events  server-sent events
    POST /api/runs/{id}/stop                          GET  /api/runs/{id}/{episode.gif|json|rrd}
"""

from __future__ import annotations

import functools
import json
import math
import secrets
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from vismpc.errors import ConfigError
from vismpc.serve.runs import LiveView, Run, json_text, png_data_url

STATIC = Path(__file__).parent / "static"
PROJECT = Path(__file__).resolve().parents[3]
MAX_UPLOAD_BYTES = 2 * 1024 * 1024
IMAGE_MAGIC = {"image/png": b"\x89PNG\r\n\x1a\n", "image/jpeg": b"\xff\xd8\xff"}
DOWNLOADS = {"episode.gif": "image/gif", "episode.json": "application/json", "episode.rrd": "application/octet-stream"}
PAGE_PLANS, PAGE_STEPS = 6, 20  # the page's defaults: short episodes to watch (the papers': 15 plans, 30 steps)
LIMITS = {"seed": (0, 1_000_000), "population": (4, 1000), "iterations": (1, 10), "plans": (1, 50),
          "steps": (1, 100), "pixels": (1, 4)}
MAX_JSON_BYTES, MAX_JSON_DEPTH, MAX_JSON_DIGITS = 64 * 1024, 8, 15  # a run request is ~300 bytes, 3 deep
RUN_FIELDS = frozenset({"method", "model", "seed", "record", "designated", "goals", "tracker", "registration",
                        "goal_image", "population", "iterations", "plans", "goal_images", "scorer", "classifier",
                        "steps"})


def default_model_roots() -> list[Path]:
    """The shipped models (assets/) and the project's trained ones (runs/)."""
    return [PROJECT / "assets", PROJECT / "runs"]


# ---- the models the page may use ---------------------------------------------------------------
def find_models(roots: list[Path]) -> dict[str, dict]:
    """Models under `roots`, by name (their path below the root): video checkpoints (DNA/SNA) of
    vismpc's benchmark scene, registration networks and keypoint folders (descriptors + keypoints +
    dynamics). `{name: {"kind": "video"|"registration"|"keypoints", "path": Path, ...}}`."""
    from vismpc.api import has_keypoint_models

    cameras = set(benchmark_scene()[0])
    found: dict[str, dict] = {}
    for root in roots:
        if not root.is_dir():
            continue
        for meta in sorted(root.rglob("meta.json")):
            folder = meta.parent
            if not (folder / "model.safetensors").is_file() or folder.parent.name == "keypoints":
                continue
            try:
                kind = json.loads(meta.read_text()).get("kind")
                config = json.loads((folder / "config.json").read_text()).get("model", {})
            except (OSError, ValueError):
                continue
            name = f"{root.name}/{folder.relative_to(root)}"
            if kind == "video" and config.get("model") in ("dna", "sna") and config.get("camera") in cameras:
                found[name] = {"kind": "video", "path": folder, "model": config["model"], "camera": config["camera"]}
            elif kind in ("registration", "classifier"):
                found[name] = {"kind": kind, "path": folder}
        for dyn in sorted(root.rglob("dynamics/model.safetensors")):
            folder = dyn.parent.parent
            if has_keypoint_models(folder):
                found[f"{root.name}/{folder.relative_to(root)}"] = {"kind": "keypoints", "path": folder}
    return found


# ---- input checks: one clear line for the page, a 4xx for every bad request ---------------------
class TooLarge(ConfigError):
    """A request body over its limit (HTTP 413)."""

    status = 413


def limit_text(n: int) -> str:
    """A byte limit in words: '2 MB', '64 KB'."""
    return f"{n // 2**20} MB" if n >= 2**20 else f"{n // 1024} KB"


def _show(value) -> str:
    """`repr(value)`, cut to 40 characters (a refused value may be huge)."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _finite_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _int(body: dict, key: str, default: int) -> int:
    value = body.get(key, default)
    lo, hi = LIMITS[key]
    if not _finite_number(value) or int(value) != value or not lo <= value <= hi:
        raise ConfigError(f"{key} must be a whole number from {lo} to {hi}, got {_show(value)}")
    return int(value)


def _choice(body, key: str, options, default=None, label: str | None = None) -> str:
    """`body[key]`, one of the names `options` (`label`: what the message calls it, default `key`)."""
    value = body.get(key, default)
    if not isinstance(value, str) or value not in options:
        raise ConfigError(f"unknown {label or key} {_show(value)}: {', '.join(options)}")
    return value


def _pixels(body: dict, key: str, size: tuple[int, int]) -> list[tuple[float, float]]:
    pts = body.get(key) or []
    lo, hi = LIMITS["pixels"]
    if not isinstance(pts, list) or not lo <= len(pts) <= hi:
        got = len(pts) if isinstance(pts, list) else _show(pts)
        raise ConfigError(f"click {lo} to {hi} {key.replace('_', ' ')} on the image (got {got})")
    out = []
    for p in pts:
        if not (isinstance(p, list) and len(p) == 2 and all(_finite_number(v) for v in p)):
            raise ConfigError(f"{key}: each pixel is [row, col], two finite numbers, got {_show(p)}")
        r, c = float(p[0]), float(p[1])
        if not (0 <= r <= size[0] - 1 and 0 <= c <= size[1] - 1):
            raise ConfigError(f"pixel {r:g},{c:g} lies outside the {size[0]}x{size[1]} image: click inside the image")
        out.append((r, c))
    return out


def query_int(query, key: str, default: int) -> int:
    """An integer query parameter: ASCII digits only (Python's int() also reads '١٢', '²' and
    full-width digits), within `LIMITS[key]`."""
    text = query.get(key)
    if text is None:
        return _int({}, key, default)
    lo, hi = LIMITS[key]
    if not (text.isascii() and text.isdigit() and len(text) <= len(str(hi))):
        raise ConfigError(f"{key} must be a whole number from {lo} to {hi} in ASCII digits, got {_show(text)}")
    return _int({key: int(text)}, key, default)


def _json_depth(text: str) -> int:
    """The deepest nesting of arrays and objects in JSON `text`, stopping once over MAX_JSON_DEPTH."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
            if deepest > MAX_JSON_DEPTH:
                break
        elif ch in "]}":
            depth -= 1
    return deepest


def _json_number(text: str):
    raise ConfigError(f"the run request holds {text}: numbers must be finite")


def _json_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ConfigError(f"the run request holds {_show(text)}: a number out of range")
    return value


def _json_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_JSON_DIGITS:
        raise ConfigError(f"the run request holds a {len(text)}-digit number: at most {MAX_JSON_DIGITS} digits")
    return int(text)


def parse_request(data: bytes) -> dict:
    """A run request's body -> a JSON object of finite numbers (at most MAX_JSON_DIGITS digits),
    nested at most MAX_JSON_DEPTH deep, with only the page's fields; else a one-line ConfigError."""
    if len(data) > MAX_JSON_BYTES:
        raise TooLarge(f"the run request is over the {limit_text(MAX_JSON_BYTES)} limit")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError("the run request is not UTF-8 JSON") from None
    if _json_depth(text) > MAX_JSON_DEPTH:
        raise ConfigError(f"the run request is nested over {MAX_JSON_DEPTH} deep")
    try:
        body = json.loads(text, parse_constant=_json_number, parse_float=_json_float, parse_int=_json_int)
    except (ValueError, RecursionError):
        raise ConfigError("the run request is not JSON") from None
    if not isinstance(body, dict):
        raise ConfigError("the run request must be a JSON object")
    unknown = sorted(set(body) - RUN_FIELDS)
    if unknown:
        raise ConfigError(f"unknown field {_show(unknown[0])} in the run request: {', '.join(sorted(RUN_FIELDS))}")
    return body


def decode_upload(data: bytes, content_type: str, size: tuple[int, int]) -> np.ndarray:
    """A goal-image upload -> uint8 `[h,w,3]`, or a one-line ConfigError (too large, not a PNG or
    JPEG, unreadable, wrong size: `vismpc.image_input.read_image`, the CLI's rule)."""
    from vismpc.image_input import read_image

    if len(data) > MAX_UPLOAD_BYTES:
        raise TooLarge(f"the goal image is {len(data):,} bytes: the limit is {limit_text(MAX_UPLOAD_BYTES)}")
    kind = content_type.split(";")[0].strip().lower()
    if kind not in IMAGE_MAGIC or not data.startswith(IMAGE_MAGIC[kind]):
        raise ConfigError("the goal image must be a PNG or JPEG file")
    return read_image(data, "the goal image", size)


# ---- scenes ------------------------------------------------------------------------------------
def scene_images(method: str, seed: int) -> dict:
    """The page's view of a scene: Visual Foresight, the benchmark scene of `seed` (its first
    camera); keypoints, the start and goal images of keypoint task `seed`."""
    from vismpc.api import keypoint_goal_task
    from vismpc.envs.visual_tasks import make_benchmark_env
    from vismpc.envs.wrappers import current_observation

    if method in ("video", "goals"):
        env = make_benchmark_env()
        try:
            obs, _ = env.reset(seed=seed)
        finally:
            env.close()
        camera = next(iter(obs["rgb"]))
        image, goal = obs["rgb"][camera], None
    elif method == "keypoints":
        env, task = keypoint_goal_task(seed)
        try:
            env.set_state(task.init_state)
            camera = env.camera_names[0]
            image, goal = current_observation(env)["rgb"][camera], task.goal_obs["rgb"][camera]
        finally:
            env.close()
    else:
        raise ConfigError(f"unknown method {method!r}: video, goals or keypoints")
    return {"method": method, "seed": seed, "camera": camera, "height": int(image.shape[0]),
            "width": int(image.shape[1]), "image": png_data_url(image),
            "goal_image": None if goal is None else png_data_url(goal)}


# ---- episodes ----------------------------------------------------------------------------------
def video_job(model: Path, seed: int, designated, goals, settings, tracker: str, registration: Path | None,
              goal_image: np.ndarray | None, record: bool, device: str):
    """`Run -> summary`: Visual Foresight on the clicked task (`vismpc.api.plan_clicked_task`)."""
    from vismpc.api import plan_clicked_task
    from vismpc.methods.video.viz import VideoPanels

    def job(run: Run) -> dict:
        def live(world, task, env):
            panels = VideoPanels(world, task.goals)

            def distance(info: dict):
                if "object_points" not in info:
                    return None
                truth = task.tracked_pixels(env, info["object_points"])
                return float(np.linalg.norm(truth - task.goals, axis=1).mean())

            return LiveView(run, panels, lambda: panels.frames, world.config.camera, distance)

        run.emit(type="progress", message="loading the model and planning the first step")
        r = plan_clicked_task(model, designated[0], goals[0], run.folder / "episode.gif", seed, settings, device,
                              extra_pixels=list(zip(designated[1:], goals[1:], strict=True)), tracker=tracker,
                              registration=registration, goal_image=goal_image, hooks=[live],
                              record=run.folder / "episode.rrd" if record else None)
        for w in r["warnings"]:
            run.emit(type="progress", message=f"warning: {w}")
        steps = sum(e["type"] == "step" for e in run.events)
        return {"method": "video", "steps": steps, "unit": "px",
                "start_distance": float(np.mean(r["true_start_dist_px"])),
                "final_distance": float(np.mean(r["true_final_dist_px"])),
                "believed_final_distance": float(np.mean(r["tracked_final_dist_px"])),
                "plan_time_s": r["plan_time_s"], "tracker": tracker, "warnings": r["warnings"],
                "designated": designated, "goals": goals, "seed": seed, "settings": r["settings"]}

    return job


def goals_job(model: Path, classifier: Path | None, scorer: str, goal_images: np.ndarray, seed: int, settings,
              device: str):
    """`Run -> summary`: Visual Foresight towards K goal images (`vismpc.api.plan_with_goal_images`)."""
    from vismpc.api import plan_with_goal_images, random_scene_images
    from vismpc.methods.classifier.sequence import GoalPanels, goal_scorer

    def job(run: Run) -> dict:
        run.emit(type="progress", message=f"adapting the {scorer} goal scorer to {len(goal_images)} goal images")
        negatives = random_scene_images(20, seed + 1) if scorer == "scratch" else None
        scorers = [goal_scorer(scorer, goal_images, classifier, negatives)]

        def live(world, sequence):
            panels = GoalPanels(world, world.config.camera)
            probability = lambda info: sequence.probs[-1] if sequence.probs else None
            return LiveView(run, panels, lambda: panels.frames, world.config.camera, probability)

        run.emit(type="progress", message="loading the model and planning the first step")
        r = plan_with_goal_images(model, scorers, run.folder / "episode.gif", seed, settings, device, hooks=[live],
                                  goal_images=[goal_images])
        probs = r["probs"] or [None]
        return {"method": "goals", "steps": len(r["episode"].steps), "unit": "p(success)",
                "start_distance": probs[0], "final_distance": probs[-1], "done_at": r["done_at"][0],
                "scorer": scorer, "goal_images": len(goal_images), "plan_time_s": r["plan_time_s"], "seed": seed}

    return job


def keypoint_job(models: Path, seed: int, steps: int, record: bool):
    """`Run -> summary`: Keypoints into the Future on keypoint task `seed` (`plan_keypoint_task`, on the CPU)."""
    from vismpc.api import plan_keypoint_task
    from vismpc.envs.tasks import pose_error
    from vismpc.methods.keypoints.viz import KeypointOverlay

    def job(run: Run) -> dict:
        def live(model, task, env):
            overlay = KeypointOverlay(model, env.camera_params()[0])
            distance = lambda info: pose_error(info["object_pose"][task.obj], task.goal_pose[task.obj])[0] \
                if "object_pose" in info else None
            return LiveView(run, overlay, lambda: overlay.frames, env.camera_names[0], distance)

        run.emit(type="progress", message="loading the keypoint models and planning the first step")
        r = plan_keypoint_task(models, run.folder / "episode.gif", seed, steps, hooks=[live],
                               record=run.folder / "episode.rrd" if record else None)
        n = sum(e["type"] == "step" for e in run.events)
        return {"method": "keypoints", "steps": n, "unit": "cm", "start_distance": r["initial_error"][0],
                "final_distance": r["final_error"][0], "final_angle_deg": r["final_error"][1],
                "plan_time_s": r["plan_ms"] / 1000, "seed": seed}

    return job


@dataclass
class Server:
    """The page's state: the model catalogue, the goal-image uploads (the last 16, in memory) and
    the runs (one at a time: the CPU has two cores)."""

    roots: list[Path]
    out: Path
    device: str = "auto"
    record: bool = True
    models: dict = field(default_factory=dict)
    uploads: OrderedDict = field(default_factory=OrderedDict)
    runs: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.models = find_models(self.roots)

    def model(self, name, kind: str) -> Path:
        entry = self.models.get(name) if isinstance(name, str) else None
        if entry is None or entry["kind"] != kind:
            names = [n for n, m in self.models.items() if m["kind"] == kind]
            raise ConfigError(f"no {kind} model {name!r}: choose one of {', '.join(names) or '(none found)'}")
        return entry["path"]

    def busy(self) -> bool:
        return any(not r.done for r in self.runs.values())

    def start(self, body: dict) -> Run:
        """Validates a run request (the page's form as JSON) and starts it."""
        if self.busy():
            raise ConfigError("a run is in progress: stop it first")
        builders = {"video": self._video, "goals": self._goals, "keypoints": self._keypoints}
        method, seed = _choice(body, "method", builders), _int(body, "seed", 0)
        record = body.get("record", self.record)
        if not isinstance(record, bool):
            raise ConfigError(f"record must be true or false, got {_show(record)}")
        job = builders[method](body, seed, record and recording_available())
        run = Run(self.out / "runs" / secrets.token_hex(8))
        run.id = run.folder.name
        self.runs[run.id] = run
        run.start(job)
        return run

    def _upload(self, key) -> np.ndarray:
        if not isinstance(key, str) or key not in self.uploads:
            raise ConfigError("a goal image is no longer on the server: upload it again")
        return self.uploads[key]

    def _video(self, body: dict, seed: int, record: bool):
        from vismpc.methods.video.tracking import TRACKERS

        model = self.model(body.get("model"), "video")
        size = scene_size()
        designated, goals = _pixels(body, "designated", size), _pixels(body, "goals", size)
        if len(designated) != len(goals):
            raise ConfigError(f"click one goal per designated pixel ({len(designated)} designated, "
                              f"{len(goals)} goals)")
        tracker = _choice(body, "tracker", TRACKERS, "propagation")
        registration = self.model(body.get("registration"), "registration") if tracker == "registration" else None
        goal_image = self._upload(body["goal_image"]) if body.get("goal_image") else None
        return video_job(model, seed, designated, goals, cem_settings(body), tracker, registration, goal_image,
                         record, self.device)

    def _goals(self, body: dict, seed: int, record: bool):
        from vismpc.methods.classifier.sequence import GOAL_SCORERS

        scorer = _choice(body, "scorer", GOAL_SCORERS, "caml", "goal scorer")
        ids = body.get("goal_images") or []
        if not isinstance(ids, list) or not 2 <= len(ids) <= 10:
            raise ConfigError("upload 2 to 10 goal images (the paper uses 5)")
        images = np.stack([self._upload(i) for i in ids])
        classifier = None if scorer == "distance" else self.model(body.get("classifier"), "classifier")
        return goals_job(self.model(body.get("model"), "video"), classifier, scorer, images, seed,
                         cem_settings(body), self.device)

    def _keypoints(self, body: dict, seed: int, record: bool):
        return keypoint_job(self.model(body.get("model"), "keypoints"), seed, _int(body, "steps", PAGE_STEPS), record)

    def upload(self, data: bytes, content_type: str) -> dict:
        image = decode_upload(data, content_type, scene_size())
        key = secrets.token_hex(8)
        self.uploads[key] = image
        while len(self.uploads) > 16:
            self.uploads.popitem(last=False)
        return {"id": key, "image": png_data_url(image), "height": image.shape[0], "width": image.shape[1]}


def cem_settings(body: dict):
    """The page's planner settings (`vismpc.mpc.ANYWHERE`, iCEM + the reach term, by default): samples,
    iterations and MPC steps."""
    from vismpc.mpc import ANYWHERE

    population = _int(body, "population", ANYWHERE.population)
    return replace(ANYWHERE, population=population, elites=max(2, min(ANYWHERE.elites, population // 4)),
                   iterations=_int(body, "iterations", ANYWHERE.iterations), plans=_int(body, "plans", PAGE_PLANS))


@functools.cache
def benchmark_scene() -> tuple[tuple[str, ...], tuple[int, int]]:
    """The Visual Foresight benchmark scene's camera names and image size (h, w)."""
    from vismpc.envs.visual_tasks import make_benchmark_env

    env = make_benchmark_env()
    try:
        return tuple(env.camera_names), (env.config.height, env.config.width)
    finally:
        env.close()


def scene_size() -> tuple[int, int]:
    """(h, w) of the benchmark scene's camera images."""
    return benchmark_scene()[1]


def recording_available() -> bool:
    try:
        import rerun  # noqa: F401
    except ImportError:
        return False
    return True


# ---- the web app -------------------------------------------------------------------------------
def make_app(server: Server):
    """The Starlette app serving `server`."""
    import anyio
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import FileResponse, HTMLResponse, JSONResponse, StreamingResponse
    from starlette.routing import Mount, Route
    from starlette.staticfiles import StaticFiles

    def error(message: str, status: int = 400) -> JSONResponse:
        return JSONResponse({"error": message}, status_code=status)

    def guarded(handler):
        async def wrapped(request: Request):
            try:
                return await handler(request)
            except ConfigError as e:
                return error(str(e), getattr(e, "status", 409 if "in progress" in str(e) else 400))
        return wrapped

    async def read_body(request: Request, limit: int, what: str) -> bytes:
        """The body, refused (413) once over `limit` bytes: by its Content-Length, then as it arrives."""
        declared = request.headers.get("content-length", "")
        if declared.isascii() and declared.isdigit() and int(declared) > limit:
            raise TooLarge(f"{what} is {int(declared):,} bytes: the limit is {limit_text(limit)}")
        data = bytearray()
        async for part in request.stream():
            data += part
            if len(data) > limit:
                raise TooLarge(f"{what} is over the {limit_text(limit)} limit")
        return bytes(data)

    async def page(request: Request):
        return HTMLResponse((STATIC / "index.html").read_text())

    async def catalogue(request: Request):
        from vismpc.api import SHIPPED, SHIPPED_VIDEO
        from vismpc.methods.video.tracking import TRACKERS
        from vismpc.mpc import ANYWHERE

        models = [{"name": n, "kind": m["kind"], **({"model": m["model"]} if "model" in m else {})}
                  for n, m in server.models.items()]
        shipped = {"video": SHIPPED_VIDEO, "keypoints": SHIPPED}  # the demo's models first, when listed
        preferred = {k: n for n, m in server.models.items() for k, p in shipped.items() if m["path"] == p}
        return JSONResponse({"models": models, "trackers": list(TRACKERS), "record": server.record and
                             recording_available(), "defaults": {"population": ANYWHERE.population,
                                                                 "iterations": ANYWHERE.iterations, "plans": PAGE_PLANS,
                                                                 "steps": PAGE_STEPS, "seed": 5, "models": preferred}})

    async def scene(request: Request):
        q = request.query_params
        method, seed = _choice(q, "method", ("video", "goals", "keypoints"), "video"), query_int(q, "seed", 0)
        return JSONResponse(await anyio.to_thread.run_sync(scene_images, method, seed))

    async def goal_image(request: Request):
        data = await read_body(request, MAX_UPLOAD_BYTES, "the goal image")
        kind = request.headers.get("content-type", "")  # decoded off the event loop
        return JSONResponse(await anyio.to_thread.run_sync(server.upload, data, kind))

    async def start_run(request: Request):
        run = server.start(parse_request(await read_body(request, MAX_JSON_BYTES, "the run request")))
        return JSONResponse({"run": run.id})

    def find_run(request: Request) -> Run:
        run = server.runs.get(request.path_params["run"])
        if run is None:
            raise ConfigError("no such run")
        return run

    async def events(request: Request):
        run = find_run(request)

        async def stream():
            n = 0
            while True:
                new = await anyio.to_thread.run_sync(run.events_after, n, 0.5)
                for e in new:
                    yield f"data: {json_text(e)}\n\n"
                n += len(new)
                if run.done and n >= len(run.events):
                    return
                if await request.is_disconnected():
                    return

        return StreamingResponse(stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})

    async def stop(request: Request):
        find_run(request).stop_requested.set()
        return JSONResponse({"stopping": True})

    async def download(request: Request):
        run, name = find_run(request), request.path_params["name"]
        path = run.folder / name
        if name not in DOWNLOADS or not path.is_file():
            return error(f"{name}: not available for this run", 404)
        return FileResponse(path, media_type=DOWNLOADS[name], filename=name)

    routes = [Route("/", page), Route("/api/catalogue", guarded(catalogue)), Route("/api/scene", guarded(scene)),
              Route("/api/goal-image", guarded(goal_image), methods=["POST"]),
              Route("/api/run", guarded(start_run), methods=["POST"]),
              Route("/api/runs/{run}/events", guarded(events)),
              Route("/api/runs/{run}/stop", guarded(stop), methods=["POST"]),
              Route("/api/runs/{run}/{name}", guarded(download)),
              Mount("/static", StaticFiles(directory=STATIC), name="static")]
    return Starlette(routes=routes)


def serve(host: str = "127.0.0.1", port: int = 8765, models: list[Path] | None = None,
          out: Path = Path("runs/serve"), device: str = "auto", record: bool = True,
          log_level: str = "warning") -> None:
    """Runs the page until interrupted."""
    try:
        import starlette  # noqa: F401
        import uvicorn
    except ImportError as e:
        raise ConfigError("the page needs its packages: pip install 'vismpc[serve]' (starlette, uvicorn)") from e

    server = Server(models or default_model_roots(), Path(out), device, record)
    if not server.models:
        raise ConfigError(f"no models under {', '.join(map(str, server.roots))}: give --models DIR with checkpoints")
    uvicorn.run(make_app(server), host=host, port=port, log_level=log_level)
