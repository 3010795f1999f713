"""The fault census (a test, not a benchmark: every case has one right answer and nothing in it is a
measurement): faults a user can cause, run against the CLI: bad option values, bad paths, corrupted datasets
and checkpoints, and runs that must not touch existing data (issue 18's case families).

Every case runs `vismpc ...` in this process (as `vismpc.cli.main`, the console entry point) and is
classified:
  clean_error   exit code != 0 with exactly one `vismpc: error:` line and no traceback
  ok            a valid input that succeeded (cases that must succeed)
  unexpected_error  one line, but from the CLI's last-resort handler (no check caught it first)
  traceback     an exception escaped, or a traceback was printed
  silent_wrong  exit code 0 on input that must fail (or a failure on input that must succeed)
  data_lost     existing data or a finished checkpoint changed or became unreadable
  server_5xx    (the page's server) a 5xx answer or an unhandled exception to a user's request
Server cases (family `server`) send one HTTP request to the page's app in process: a 4xx with a one-line
`error` is the clean answer.
`pytest tests/test_fault_census.py` fails if any case ends in anything but `clean_error` or `ok`
(about 3 minutes on one core; data is made in a temporary folder; marked `slow`).
`python tests/test_fault_census.py [--out runs/fault_census]` runs the same cases and writes the
census record, `<out>.json` (`{"cases", "clean_error", "ok", "traceback", "silent_wrong",
"data_lost"}` plus each case) and `<out>.md` (the case list); the last committed record is
`experiments/2026-12-15-fault-census/`.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from vismpc.evaluate.report import write_report

ROOT = Path(__file__).resolve().parents[1]
SNA = ROOT / "assets" / "demo" / "sna-angled"
REG = ROOT / "assets" / "demo" / "registration-angled"
KEYPOINTS = ROOT / "assets" / "demo" / "top-down-sds"
SMALL = ["--set", "height=16", "--set", "width=16"]


@dataclass
class Case:
    family: str
    name: str
    args: list[str]
    setup: Callable[[Path], None] | None = None   # prepares files under the case folder
    must_fail: bool = True
    guarded: list[str] = field(default_factory=list)  # paths (relative) whose contents must not change
    request: dict | None = None  # a server case: {"method", "path", "query", "body", "headers", "chunks"}
    teardown: Callable[[Path], None] | None = None  # after the case (e.g. unmount its full disk)
    no_partials: str | None = None  # a folder (relative) that must hold no hidden or partial file afterwards
    signal: dict | None = None  # a process case: {"signals": [(name, after)], "code", "line"}, see run_signal_case


def run_cli(args: list[str]) -> tuple[int, str, bool]:
    """(exit code, stdout + stderr, whether an exception escaped main)."""
    from vismpc.cli import main

    out, err = io.StringIO(), io.StringIO()
    old = sys.argv
    sys.argv = ["vismpc", *args]
    code, escaped = 0, False
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException as exc:  # noqa: BLE001 - exactly what the benchmark counts
        code, escaped = 1, True
        err.write(f"Traceback (escaped): {type(exc).__name__}: {exc}\n")
    finally:
        sys.argv = old
    return code, out.getvalue() + err.getvalue(), escaped


def digest(path: Path) -> str:
    """A digest of a file or of every file below a folder (names and bytes)."""
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for p in files:
        h.update(p.relative_to(path.parent).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def run_request(case: Case, folder: Path) -> tuple[int, str]:
    """(HTTP status, the answer's `error` or "") of a server case; status 500 for an unhandled exception."""
    from asgi_client import Asgi
    from vismpc.serve.app import Server, make_app

    call = Asgi(make_app(Server([ROOT / "assets"], folder / "served")))
    r = case.request
    try:
        status, answer, _ = call(r["method"], r["path"], r.get("query"), r.get("body", b""), r.get("headers"),
                                 r.get("chunks"))
    except Exception as exc:  # noqa: BLE001 - what the census counts: a would-be 500
        return 500, f"{type(exc).__name__}: {exc}"
    return status, str(answer.get("error", "")) if isinstance(answer, dict) else ""


def classify_http(case: Case, status: int, error: str) -> str:
    if status >= 500:
        return "server_5xx"
    if case.must_fail:
        return "clean_error" if 400 <= status < 500 and error and "\n" not in error else "silent_wrong"
    return "ok" if status < 300 else "silent_wrong"


def classify(case: Case, code: int, output: str, escaped: bool, changed: bool) -> str:
    errors = [ln for ln in output.replace("\r", "\n").splitlines() if ln.startswith("vismpc: error:")]
    if changed:
        return "data_lost"
    if escaped or "Traceback" in output:
        return "traceback"
    if case.must_fail and code != 0 and len(errors) == 1 and "failed unexpectedly" in errors[0]:
        return "unexpected_error"  # one line, but from the last-resort handler: a check is missing
    if case.must_fail:
        return "clean_error" if code != 0 and len(errors) == 1 else "silent_wrong"
    return "ok" if code == 0 else "silent_wrong"


# ---- shared inputs -------------------------------------------------------------------------------
def make_dataset(path: Path) -> None:
    from vismpc.data.collect import collect

    collect("top-down", path, 2, 6, env_overrides={"height": 16, "width": 16}, progress=False)


def copy_from(src: Path, name: str) -> Callable[[Path], None]:
    return lambda d: shutil.copytree(src, d / name)


def corrupt_chunk(base: Path, array: str, how: str) -> Callable[[Path], None]:
    def setup(d: Path) -> None:
        shutil.copytree(base, d / "d.zarr")
        chunk = sorted(p for p in (d / "d.zarr" / array / "c").rglob("*") if p.is_file())[-1]
        raw = bytearray(chunk.read_bytes())
        if how == "delete":
            chunk.unlink()
        elif how == "flip":
            raw[len(raw) // 2] ^= 0xFF
            chunk.write_bytes(bytes(raw))
        else:  # truncate
            chunk.write_bytes(bytes(raw[: len(raw) // 2]))
    return setup


def edit_json(base: Path, name: str, file: str, edit: Callable[[dict], None], fix_digest: bool = False):
    def setup(d: Path) -> None:
        shutil.copytree(base, d / name)
        path = d / name / file
        data = json.loads(path.read_text())
        edit(data)
        path.write_text(json.dumps(data))
        if fix_digest:
            meta = json.loads((d / name / "meta.json").read_text())
            meta["files_sha256"][file] = hashlib.sha256(path.read_bytes()).hexdigest()
            (d / name / "meta.json").write_text(json.dumps(meta))
    return setup


def write_file(name: str, content: bytes | str = "x") -> Callable[[Path], None]:
    def setup(d: Path) -> None:
        p = d / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(content if isinstance(content, bytes) else content.encode())
    return setup


def write_png(name: str, h: int, w: int) -> Callable[[Path], None]:
    def setup(d: Path) -> None:
        import numpy as np
        from PIL import Image

        (d / name).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.full((h, w, 3), 90, np.uint8)).save(d / name)
    return setup


def _big_png(n: int) -> bytes:
    from asgi_client import big_png

    return big_png(n, n)


class Unavailable(Exception):
    """A case's setup cannot be made on this machine (the case is reported `not_run`)."""


def full_disk(free: int = 0, before: Callable[[Path], None] | None = None) -> Callable[[Path], None]:
    """Mount a 4 MB tmpfs at `disk/`, run `before` (files made before the disk fills), fill it but `free` bytes."""
    def setup(d: Path) -> None:
        import os
        import subprocess

        (d / "disk").mkdir()
        if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(d / "disk")],
                                               capture_output=True).returncode != 0:
            raise Unavailable("a full disk needs a tmpfs mount (root)")
        if before is not None:
            before(d)
        reserve = d / "disk" / "reserve"
        reserve.write_bytes(b"\0" * free)
        with open(d / "disk" / "filler", "wb", buffering=0) as f:
            try:
                while True:
                    f.write(b"\0" * 4096)
            except OSError:
                pass
        reserve.unlink()
    return setup


def unmount(d: Path) -> None:
    import subprocess

    if subprocess.run(["umount", str(d / "disk")], capture_output=True).returncode != 0:
        subprocess.run(["umount", "-l", str(d / "disk")], capture_output=True)


def chain(*setups: Callable[[Path], None]) -> Callable[[Path], None]:
    def setup(d: Path) -> None:
        for s in setups:
            s(d)
    return setup


# ---- the cases ---------------------------------------------------------------------------------
ENV_BAD = {  # option -> values that must be refused
    "height": ["abc", "2.5", "4", "100000", "[1]", "nan"], "width": ["abc", "0", "-3", "1e9", "true"],
    "n_objects": ["-1", "0", "500", "x"], "n_distractors": ["-1", "99", "1.5"],
    "max_speed": ["0", "-1", "nan", "inf", "fast"], "workspace": ["0", "-0.2", "5", "wide"],
    "object_range": ["0", "-1", "1", "[0.1]"], "dt": ["0", "-0.1", "10", "nan"],
    "physics_timestep": ["0", "1", "-1e-3", "small"], "max_episode_steps": ["0", "-5", "1.5", "forever"],
    "max_height": ["0", "-1", "3", "high"], "depth": ["maybe", "2", "[true]"],
    "objects": ["nonsense", "7", "[box]"], "placement": ["anywhere", "3"], "robot": ["arm", "1"],
    "colour": ["red"], "cameras": ["top", "[1, 2]"],
}


def cases(tmp: Path) -> list[Case]:
    dataset = tmp / "shared" / "d.zarr"
    make_dataset(dataset)
    out = []
    collect = ["collect", "--episodes", "1", "--length", "3"]
    for key, bad in ENV_BAD.items():
        for v in bad:
            out.append(Case("env option", f"--set {key}={v}", [*collect, "--out", "{d}/x.zarr", "--set", f"{key}={v}"]))
    options = [
        ("collect", ["--episodes", "0"]), ("collect", ["--episodes", "-3"]), ("collect", ["--episodes", "many"]),
        ("collect", ["--length", "1"]), ("collect", ["--length", "x"]), ("collect", ["--workers", "0"]),
        ("collect", ["--seed", "x"]), ("collect", ["--env", "nope"]), ("collect", ["--bogus"]),
        ("collect", ["--set", "height"]), ("collect", ["--set", "=3"]), ("collect", ["--set", "height=[1"]),
        ("collect", ["--env", "top-down", "--grasp-reflex"]), ("collect", ["--ray-address", "nonsense"]),
        ("collect", ["--ray-address", "127.0.0.1:1", "--workers", "2"]),
        ("train sna", ["--data", str(dataset), "--out", "{d}/m", "--steps", "0"]),
        ("train sna", ["--data", str(dataset), "--out", "{d}/m", "--epochs", "0"]),
        ("train sna", ["--data", str(dataset), "--out", "{d}/m", "--preset", "huge"]),
        ("train sna", ["--data", str(dataset), "--out", "{d}/m", "--precision", "fp8"]),
        ("train sna", ["--data", str(dataset), "--out", "{d}/m", "--device", "tpu"]),
        ("train sna", ["--data", str(dataset), "--out", "{d}/m", "--set", "train.stepz=3"]),
        ("train sna", ["--data", str(dataset), "--out", "{d}/m", "--set", "model.height=abc"]),
        ("train sna", ["--data", str(dataset), "--out", "{d}/m", "--set", "model.channels=[0,0]"]),
        ("train sna", ["--data", str(dataset), "--out", "{d}/m", "--set", "model.model=dna"]),
        ("train sna", ["--data", str(dataset), "--out", "{d}/m"]),  # the dataset's camera is not angled_south
        ("train sds", ["--data", str(dataset), "--out", "{d}/m"]),
        ("train telepathy", ["--data", str(dataset), "--out", "{d}/m"]),
        ("plan", ["--start-pixel", "3"]), ("plan", ["--start-pixel", "a,b"]), ("plan", ["--start-pixel", "100,3"]),
        ("plan", ["--start-pixel", "-1,3"]), ("plan", ["--goal-pixel", "1,2,3"]), ("plan", ["--goal-pixel", ""]),
        ("plan", ["--tracker", "psychic"]), ("plan", ["--device", "tpu"]), ("plan", ["--seed", "x"]),
        # an unknown task (until 2026-12-20 this case was `--task mugs`, which is now a real task and trains models)
        ("evaluate", ["--suite", "nope"]), ("evaluate", ["--task", "nowhere"]), ("evaluate", ["--pairs", "0"]),
        ("evaluate", ["--task-start", "nowhere"]), ("evaluate", ["--methods", "XYZ"]),
        ("dataset view", [str(dataset), "--episode", "-1", "--out", "{d}/v.gif"]),
        ("dataset view", [str(dataset), "--episode", "99", "--out", "{d}/v.gif"]),
        ("dataset view", [str(dataset), "--scale", "0", "--out", "{d}/v.gif"]),
        ("demo", ["--method", "telepathy"]), ("demo", ["--tracker", "psychic"]), ("demo", ["--episodes", "0"]),
        ("frobnicate", []), ("dataset frobnicate", []),
    ]
    for command, args in options:
        out.append(Case("option value", f"{command} {' '.join(args)}", [*command.split(), *args]))
    nested = [  # issue 44: every leaf of a nested option is checked, the error names its dotted path
        "cameras=[{name: a, pos: [0, 0, .nan]}]",
        "cameras=[{name: a, pos: [0, 0, 0.7]}, {name: b, pos: [0.3, 0, inf]}]",
        "cameras=[{name: a, pos: [0, 0, 0.7], fovy_deg: 0}]",
        "cameras=[{name: a, pos: [0, 0, 0.7], fovy_deg: 180}]",
        "cameras=[{name: a, pos: [0.1, 0, 0.3], lookat: [0.1, 0, 0.3]}]",
        "cameras=[{name: a, pos: [0, 0, 0.7], up: [0, 0, 0]}]",
        "cameras=[{name: a, pos: [0, 0, 0.7]}, {name: a, pos: [0, 0.1, 0.7]}]",
        "cameras=[{name: a/b, pos: [0, 0, 0.7]}]",
        "cameras=[{name: a, pos: [0, 0, 1e300]}]",
        "cameras=[{name: a, pos: [0, 0, -inf]}]",
    ]
    small = [*collect, *SMALL, "--out", "{d}/x.zarr", "--set"]
    for value in nested:
        out.append(Case("nested option", f"collect --set {value}", [*small, value]))
    out.append(Case("nested option", "grasp camera with a NaN field of view",
                    [*collect, "--env", "grasp", "--out", "{d}/x.zarr", "--set",
                     "cameras=[{name: front, pos: [0, -0.4, 0.27], lookat: [0, 0, 0.04], fovy_deg: nan}]"]))
    out.append(Case("nested option", "a valid nested camera (control case)",
                    [*small, "cameras=[{name: a, pos: [1e-3, -0.4, 0.5], fovy_deg: 60}]"], must_fail=False))
    paths = [
        ("dataset info", ["{d}/missing.zarr"], None), ("dataset view", ["{d}/missing.zarr"], None),
        ("dataset info", ["{d}/afile"], write_file("afile")), ("dataset info", ["{d}"], None),
        ("dataset info", ["{d}/m"], copy_from(SNA, "m")),
        ("train sna", ["--data", "{d}/missing.zarr", "--out", "{d}/m"], None),
        ("train sna", ["--data", "{d}/afile", "--out", "{d}/m"], write_file("afile")),
        ("train sna", ["--data", str(dataset), "--out", "{d}/afile/m"], write_file("afile")),
        ("collect", [*collect[1:], "--out", "{d}/afile/x.zarr"], write_file("afile")),
        ("collect", [*collect[1:], "--out", "{d}/afile"], write_file("afile")),
        ("plan", ["--model", "{d}/missing"], None), ("plan", ["--model", "{d}/afile"], write_file("afile")),
        ("plan", ["--model", str(dataset)], None),
        ("plan", ["--tracker", "registration", "--registration", "{d}/missing"], None),
        ("plan", ["--goal-image", "{d}/missing.png"], None),
        ("plan", ["--goal-image", "{d}/bad.png"], write_file("bad.png", b"\x89PNG garbage")),
        ("plan", ["--out", "{d}/afile/p.gif", "--model", "{d}/missing"], write_file("afile")),
        ("demo", ["--method", "keypoints", "--models", "{d}/missing"], None),
        ("demo", ["--method", "keypoints", "--models", "{d}/empty"], lambda d: (d / "empty").mkdir()),
        ("train sds", ["--data", str(dataset), "--out", "{d}/m", "--descriptors", "{d}/missing"], None),
        ("dataset view", [str(dataset), "--out", "{d}/noext"], None),
        ("dataset view", [str(dataset), "--out", "{d}/v.txt"], None),
        ("dataset view", [str(dataset), "--out", "{d}/folder.gif"], lambda d: (d / "folder.gif").mkdir()),
        ("plan", ["--out", "{d}/plan", "--model", str(SNA)], None),
    ]
    for command, args, setup in paths:
        out.append(Case("path", f"{command} {' '.join(args)}", [*command.split(), *args], setup))
    arrays = ["data/action", "data/robot", "data/object_pose", "data/object_points", "data/object_contacts",
              "data/rgb/top", "data/rgb/top_rot90", "data/depth/top", "data/depth/top_rot90",
              "meta/episode_ends", "meta/episode_seeds"]
    for array in arrays:
        for how in ("delete", "flip", "truncate"):
            out.append(Case("dataset corruption", f"{how} a chunk of {array}",
                            ["dataset", "info", "{d}/d.zarr", "--verify"], corrupt_chunk(dataset, array, how)))
    headers = {
        "zarr.json deleted": lambda d: (shutil.copytree(dataset, d / "d.zarr"), (d / "d.zarr" / "zarr.json").unlink()),
        "zarr.json garbage": chain(copy_from(dataset, "d.zarr"), write_file("d.zarr/zarr.json", "{nope")),
        "arrays garbage": edit_json(dataset, "d.zarr", "zarr.json", lambda m: m["attributes"].update(arrays=5)),
        "extra camera": edit_json(dataset, "d.zarr", "zarr.json", lambda m: m["attributes"]["cameras"].append(
            dict(m["attributes"]["cameras"][0], name="ghost"))),
        "wrong kind": edit_json(dataset, "d.zarr", "zarr.json", lambda m: m["attributes"].update(kind="other")),
        "future schema": edit_json(dataset, "d.zarr", "zarr.json",
                                   lambda m: m["attributes"].update(schema_version=99)),
        "episode_length text": edit_json(dataset, "d.zarr", "zarr.json",
                                         lambda m: m["attributes"].update(episode_length="long")),
        "array zarr.json deleted": lambda d: (shutil.copytree(dataset, d / "d.zarr"),
                                              (d / "d.zarr" / "data" / "action" / "zarr.json").unlink()),
    }
    for name, setup in headers.items():
        for command in (["dataset", "info", "{d}/d.zarr"], ["dataset", "view", "{d}/d.zarr", "--out", "{d}/v.gif"]):
            out.append(Case("dataset header", f"{name} ({command[1]})", command, setup))
    model = ["plan", "--model", "{d}/m", "--out", "{d}/p.gif", "--device", "cpu"]
    ckpt = {
        "weights deleted": lambda d: (shutil.copytree(SNA, d / "m"), (d / "m" / "model.safetensors").unlink()),
        "weights truncated": lambda d: (shutil.copytree(SNA, d / "m"), (d / "m" / "model.safetensors").write_bytes(
            (SNA / "model.safetensors").read_bytes()[:1000])),
        "weights byte flipped": lambda d: (shutil.copytree(SNA, d / "m"), _flip(d / "m" / "model.safetensors")),
        "config deleted": lambda d: (shutil.copytree(SNA, d / "m"), (d / "m" / "config.json").unlink()),
        "config garbage": chain(copy_from(SNA, "m"), write_file("m/config.json", "{nope")),
        "meta deleted": lambda d: (shutil.copytree(SNA, d / "m"), (d / "m" / "meta.json").unlink()),
        "config edited": edit_json(SNA, "m", "config.json", lambda c: c["model"].update(height=64)),
        "schema from the future": edit_json(SNA, "m", "meta.json", lambda m: m.update(schema_version=99)),
        "wrong kind": edit_json(SNA, "m", "meta.json", lambda m: m.update(kind="dynamics")),
        "huge widths (digest fixed)": edit_json(SNA, "m", "config.json",
                                                lambda c: c["model"].update(channels=[6000, 6000]), fix_digest=True),
        "wrong type (digest fixed)": edit_json(SNA, "m", "config.json", lambda c: c["model"].update(context="two"),
                                               fix_digest=True),
        "unknown key (digest fixed)": edit_json(SNA, "m", "config.json", lambda c: c["model"].update(wings=2),
                                                fix_digest=True),
        "NaN weights": _nan_model,
    }
    for name, setup in ckpt.items():
        out.append(Case("checkpoint corruption", name, model, setup))
    registration = ["plan", "--tracker", "registration", "--registration", "{d}/m", "--out", "{d}/p.gif",
                    "--device", "cpu"]
    for name in ("weights deleted", "weights byte flipped", "config garbage"):
        out.append(Case("checkpoint corruption", f"registration: {name}", registration, _on(REG, name)))
    out.append(Case("checkpoint corruption", "registration: wrong kind", registration,
                    edit_json(REG, "m", "meta.json", lambda m: m.update(kind="video"))))
    demo = ["demo", "--method", "keypoints", "--models", "{d}/k", "--out", "{d}/demo", "--steps", "2"]
    for part in ("descriptors", "keypoints", "dynamics"):
        for how in ("deleted", "flipped", "truncated"):
            out.append(Case("checkpoint corruption", f"keypoint models: {part} weights {how}", demo,
                            _keypoint_part(part, how)))
    # a valid base (the dataset's camera, tiny budget): each case's one bad value is the only fault
    train = train_base(dataset, "{d}/m")
    video_bad = {"model.height": ["abc", "30", "0"], "model.width": ["18"], "model.context": ["0", "x"],
                 "model.horizon": ["0"], "model.channels": ["[0,0]", "x", "[8]"], "model.max_sources": ["1"],
                 "model.cameras": ["[top]", "[top,top]"], "model.action_from_robot": ["[9,9]", "[0]"],
                 "model.action_dim": ["-1"], "model.max_flow": ["fast"], "model.camera": ["nowhere"],
                 "model.foresight_windows": ["-1x"],
                 "train.lr": ["x", "nan", "inf", "-inf", "0"], "train.weight_decay": ["-1", "nan"],
                 "train.grad_clip": ["inf"], "train.batch_size": ["0"], "train.precision": ["fp4"],
                 "train.schedule": ["zigzag"]}
    out.append(Case("train option", "the valid base trains (control case)", train, must_fail=False))
    for key, bad in video_bad.items():
        for v in bad:
            out.append(Case("train option", f"--set {key}={v}", [*train, "--set", f"{key}={v}"]))
    out += server_cases()
    term, stop = "vismpc: stopped by SIGTERM (finished work so far is kept)", "vismpc: interrupted"
    long_collect = lambda workers: ["collect", "--episodes", "200", "--length", "4", "--workers", str(workers),  # noqa: E731
                                    "--out", "{d}/d.zarr", *SMALL]
    for name, workers, signals, code, line in (
            ("SIGTERM to a 2-worker collect", 2, [("SIGTERM", 5)], 143, term),
            ("SIGINT to a 2-worker collect", 2, [("SIGINT", 5)], 130, stop),
            ("SIGKILL to a 2-worker collect (no Ray process may outlive it)", 2, [("SIGKILL", 5)], -9, None),
            ("SIGTERM to a 1-worker collect", 1, [("SIGTERM", 2)], 143, term),
            ("SIGTERM while the CLI is imported", 2, [("SIGTERM", 1.0)], 143, "vismpc: stopped by SIGTERM while "
                                                                                 "starting (nothing was done)"),
            ("SIGINT while the CLI is imported", 2, [("SIGINT", 1.0)], 130, "vismpc: interrupted while starting "
                                                                               "(nothing was done)"),
            ("SIGTERM while Ray starts", 2, [("SIGTERM", 5.0)], 143, term),
            # the second SIGTERM ends the process at once, quietly, after the first one's line
            ("two SIGTERMs 0.2 s apart", 2, [("SIGTERM", 5), ("SIGTERM", 0.2)], 143, term)):
        out.append(Case("signal", name, long_collect(workers),
                        signal={"signals": signals, "code": code, "line": line}))
    view = ["dataset", "view", str(dataset), "--scale", "16"]
    disk_cases = [
        ("dataset view into a full disk", [*view, "--out", "{d}/disk/v.gif"],
         full_disk(before=lambda d: run_cli([*view, "--out", str(d / "disk" / "v.gif")])), ["disk/v.gif"]),
        ("collect onto a dataset on a full disk", ["collect", "--episodes", "4", "--length", "6", "--out",
                                                    "{d}/disk/d.zarr", *SMALL],
         full_disk(before=lambda d: shutil.copytree(dataset, d / "disk" / "d.zarr")), ["disk/d.zarr"]),
        ("train onto a nearly full disk", [*train_base(dataset, "{d}/disk/m"), "--device", "cpu"],
         full_disk(free=256 * 1024), []),
        ("dataset export into a full disk", ["dataset", "export", str(dataset), "--out", "{d}/disk/le"],
         full_disk(), []),
        ("plan --show into a full disk", ["plan", "--model", str(SNA), "--show", "--out", "{d}/disk/scene.png"],
         full_disk(before=lambda d: (d / "disk" / "scene.png").write_bytes(b"an earlier file")), ["disk/scene.png"]),
        ("dataset goals into a full disk", ["dataset", "goals", "--out", "{d}/disk/g.npz", "--pairs", "1",
                                            "--scenes", "2"], full_disk(), []),
    ]
    for name, args, setup, guarded in disk_cases:
        out.append(Case("disk full", name, args, setup, guarded=guarded, teardown=unmount, no_partials="disk"))
    for name, setup, flag in (("a 32x48 goal image", write_png("small.png", 32, 48), ["--goal-image", "{d}/small.png"]),
                              ("128x128 goal images", chain(write_png("goals/a.png", 128, 128),
                                                            write_png("goals/b.png", 128, 128)),
                               ["--goal-images", "{d}/goals"]),
                              ("goal images of two sizes", chain(write_png("goals/a.png", 64, 64),
                                                                 write_png("goals/b.png", 32, 32)),
                               ["--goal-images", "{d}/goals"]),
                              ("a 12000x12000 goal image in 30 KB", write_file("huge.png", _big_png(12000)),
                               ["--goal-image", "{d}/huge.png"])):
        out.append(Case("image size", f"plan with {name}", ["plan", *flag, "--out", "{d}/p.gif"], setup))
    # runs that must leave existing data alone
    out.append(Case("data safety", "collect into a dataset of other settings",
                    ["collect", "--episodes", "3", "--length", "6", "--out", "{d}/d.zarr", "--set", "height=32",
                     "--set", "width=32"], copy_from(dataset, "d.zarr"), guarded=["d.zarr"]))
    out.append(Case("data safety", "collect fewer episodes than the dataset holds",
                    ["collect", "--episodes", "1", "--length", "6", "--out", "{d}/d.zarr", *SMALL],
                    copy_from(dataset, "d.zarr"), guarded=["d.zarr"]))
    out.append(Case("data safety", "resume a dataset with the same settings (nothing to do)",
                    ["collect", "--episodes", "2", "--length", "6", "--out", "{d}/d.zarr", *SMALL],
                    copy_from(dataset, "d.zarr"), must_fail=False, guarded=["d.zarr"]))
    out.append(Case("data safety", "resume after a killed append (leftover .partial files)",
                    ["collect", "--episodes", "3", "--length", "6", "--out", "{d}/d.zarr", *SMALL],
                    chain(copy_from(dataset, "d.zarr"), write_file("d.zarr/data/action/c/9.partial", "torn")),
                    must_fail=False))
    out.append(Case("data safety", "train into a folder holding a finished model of another configuration",
                    train, copy_from(SNA, "m"), guarded=["m"]))
    out.append(Case("option value", "train sna --time-limit -5 (the old wall-clock budget)",
                    ["train", "sna", "--data", str(dataset), "--out", "{d}/m", "--time-limit", "-5"]))
    out.append(Case("data safety", "demo --models into an incomplete folder",
                    ["demo", "--method", "keypoints", "--models", "{d}/models", "--out", "{d}/demo"],
                    write_file("models/descriptors/config.json", "{}"), guarded=["models"]))
    return out


def train_base(dataset: Path, out: str) -> list[str]:
    """A valid `train sna` of `dataset` (its camera, tiny sizes and budget) into `out`."""
    return ["train", "sna", "--data", str(dataset), "--out", out, "--steps", "1", "--set", "model.camera=top",
            "--set", "model.height=16", "--set", "model.width=16", "--set", "model.horizon=2"]


def server_cases() -> list[Case]:
    """Requests a user (or a script) can send the page's server (issue 44): each must get a 4xx."""
    import numpy as np
    from PIL import Image

    from asgi_client import big_png

    def png(h: int, w: int) -> bytes:
        buf = io.BytesIO()
        Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(buf, format="PNG")
        return buf.getvalue()

    js = {"content-type": "application/json"}
    run = '{"method": "video", "model": "assets/demo/sna-angled", "designated": [[30, 40]], "goals": [[24, 44]]'
    post = lambda body, **kw: {"method": "POST", "path": "/api/run", "body": body.encode(), "headers": js, **kw}  # noqa: E731
    image = lambda body: {"method": "POST", "path": "/api/goal-image", "body": body,  # noqa: E731
                          "headers": {"content-type": "image/png"}}
    scene = lambda seed: {"method": "GET", "path": "/api/scene", "query": {"method": "video", "seed": seed}}  # noqa: E731
    requests = {
        "run: seed NaN": post(run + ', "seed": NaN}'), "run: seed Infinity": post(run + ', "seed": Infinity}'),
        "run: seed 1e999": post(run + ', "seed": 1e999}'),
        "run: a 5000-digit seed": post(run + ', "seed": ' + "9" * 5000 + "}"),
        "run: a NaN pixel": post(run.replace("[[30, 40]]", "[[NaN, 40]]") + "}"),
        "run: a pixel outside the image": post(run.replace("[[30, 40]]", "[[300, 40]]") + "}"),
        "run: nested 9 deep": post("[" * 9 + "]" * 9), "run: nested 30000 deep": post("[" * 30000 + "]" * 30000),
        "run: an unknown field": post('{"method": "video", "sneaky": 1}'), "run: not JSON": post("{nope"),
        "run: not UTF-8": {**post(""), "body": b'{"method": "\xff\xfe"}'},
        "run: a boolean seed": post(run + ', "seed": true}'), "run: a list as the method": post('{"method": []}'),
        "run: 65 KB by Content-Length": post(" " * 65_537),
        "run: 1.6 MB streamed without a length": {**post(""), "chunks": [b" " * 2**19] * 3},
        "scene: seed in Arabic-Indic digits": scene("\u0661\u0662"), "scene: seed superscript two": scene("\u00b2"),
        "scene: seed in full-width digits": scene("\uff11\uff12"), "scene: seed -1": scene("-1"),
        "scene: seed 10**7": scene("10000000"), "scene: an unknown method": {**scene("1"), "query": {"method": "x"}},
        "goal image: 12000x12000 in 30 KB": image(big_png(12000, 12000)),
        "goal image: 32x48": image(png(32, 48)), "goal image: garbage": image(b"\x89PNG garbage"),
        "goal image: empty": image(b""), "goal image: 3 MB": image(bytes(3 * 2**20)),
        "stop: an unknown run": {"method": "POST", "path": "/api/runs/nope/stop"},
        "download: a path out of the run folder": {"method": "GET", "path": "/api/runs/nope/..%2F..%2Fetc%2Fpasswd"},
    }
    out = [Case("server", name, [], request=r) for name, r in requests.items()]
    out.append(Case("server", "goal image: 64x64 (control case)", [], request=image(png(64, 64)), must_fail=False))
    return out


def _on(base: Path, how: str) -> Callable[[Path], None]:
    """Copy `base` to `m`, then: weights deleted / weights byte flipped / config garbage."""
    def setup(d: Path) -> None:
        shutil.copytree(base, d / "m")
        if how == "weights deleted":
            (d / "m" / "model.safetensors").unlink()
        elif how == "weights byte flipped":
            _flip(d / "m" / "model.safetensors")
        else:
            (d / "m" / "config.json").write_text("{nope")
    return setup


def _keypoint_part(part: str, how: str) -> Callable[[Path], None]:
    def setup(d: Path) -> None:
        shutil.copytree(KEYPOINTS, d / "k")
        weights = d / "k" / part / "model.safetensors"
        if how == "deleted":
            weights.unlink()
        elif how == "flipped":
            _flip(weights)
        else:
            weights.write_bytes(weights.read_bytes()[:100])
    return setup


def _flip(path: Path) -> None:
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))


def _nan_model(d: Path) -> None:
    import torch

    from vismpc.checkpoint import save_checkpoint
    from vismpc.methods.video.model import load_video_model

    model = load_video_model(SNA)
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))
    save_checkpoint(d / "m", model, json.loads((SNA / "config.json").read_text()), kind="video")


def run_case(case: Case, folder: Path) -> dict:
    folder.mkdir(parents=True)
    try:
        if case.setup is not None:
            case.setup(folder)
    except Unavailable as e:  # e.g. no tmpfs for a full disk: the case cannot be made here
        return {"family": case.family, "case": case.name, "outcome": "not_run", "exit": None, "seconds": 0.0,
                "last_line": str(e)}
    try:
        result = _run_case(case, folder)
        if case.no_partials is not None:
            left = sorted(p.name for p in (folder / case.no_partials).rglob("*")
                          if p.name.startswith(".") or p.suffix in (".partial", ".tmp"))
            if left:
                result.update(outcome="silent_wrong", last_line=f"left partial files: {', '.join(left)}")
        return result
    finally:
        if case.teardown is not None:
            case.teardown(folder)


def run_signal_case(case: Case, folder: Path) -> tuple[str, int | None, str]:
    """Run the CLI as a process and send it `signals`, each (name, after): after the progress bar shows
    `after` finished episodes (int) or `after` seconds after the previous signal (float). Checks the exit
    code, the one `line` (None: no line, e.g. SIGKILL), no traceback or abort dump, no process of its tree
    left 10 s later and that its dataset (`{d}/d.zarr`) still reads. (outcome, exit code, last line)."""
    import os
    import signal
    import subprocess

    from vismpc.parallel import process_tree as tree
    from vismpc.parallel import still_running as alive

    cli = [sys.executable, "-m", "vismpc"]
    err = folder / "stderr.txt"
    with err.open("w") as f:
        # as from a terminal: Ctrl-C's default even if this process ignores SIGINT (a child inherits SIG_IGN)
        proc = subprocess.Popen([*cli, *[a.replace("{d}", str(folder)) for a in case.args]],
                                stdout=subprocess.DEVNULL, stderr=f, cwd=ROOT,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    procs: dict[int, int | None] = {}
    try:
        for name, after in case.signal["signals"]:
            end = time.monotonic() + (after if isinstance(after, float) else 180)
            while time.monotonic() < end and proc.poll() is None:
                procs.update(tree(proc.pid))
                done = [int(n) for n in re.findall(r"(\d+)/\d+ \[", err.read_text())]
                if isinstance(after, int) and done and max(done) >= after:
                    break
                time.sleep(0.1)
            if proc.poll() is not None:
                return "silent_wrong", proc.returncode, f"ended before {name}: {err.read_text()[-200:]}"
            procs.update(tree(proc.pid))
            proc.send_signal(getattr(signal, name))
        code = proc.wait(60)
    finally:
        proc.kill()
        proc.wait()
    text = err.read_text()
    lines = [ln for ln in text.replace("\r", "\n").splitlines() if ln.startswith("vismpc:")]
    end = time.monotonic() + 10
    while alive({p: t for p, t in procs.items() if p != proc.pid}) and time.monotonic() < end:
        time.sleep(0.2)
    left = alive({p: t for p, t in procs.items() if p != proc.pid})
    names = []
    for p in left:
        with contextlib.suppress(OSError):
            ppid, pgid = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[1:3]
            name = Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:60].strip()
            names.append(f"{name} (parent {ppid}, group {pgid})")
    for p in left:  # leave nothing behind
        os.kill(p, signal.SIGKILL)
    last = lines[-1] if lines else ""
    if "Traceback" in text or "SIGTERM received" in text:
        return "traceback", code, next((ln for ln in text.splitlines() if "Traceback" in ln or "SIGTERM" in ln), "")
    if left:
        return "silent_wrong", code, f"{len(left)} processes of its tree still ran 10 s later: {'; '.join(names)}"
    expected = case.signal["line"]
    codes = case.signal["code"] if isinstance(case.signal["code"], tuple) else (case.signal["code"],)
    if code not in codes or (lines != [expected] if expected else bool(lines)):
        return "silent_wrong", code, f"exit {code}: {last or text[-200:]}"
    if (folder / "d.zarr").exists():
        info = subprocess.run([*cli, "dataset", "info", str(folder / "d.zarr")], capture_output=True, text=True,
                              cwd=ROOT)
        if info.returncode != 0:
            return "data_lost", code, info.stderr.strip().splitlines()[-1:][0] if info.stderr.strip() else "unreadable"
    return "clean_error", code, last or f"exit {code}, no line, no process left"


def _run_case(case: Case, folder: Path) -> dict:
    if case.signal is not None:
        start = time.perf_counter()
        outcome, code, last = run_signal_case(case, folder)
        return {"family": case.family, "case": case.name, "outcome": outcome, "exit": code,
                "seconds": round(time.perf_counter() - start, 2), "last_line": last[:300]}
    if case.request is not None:
        start = time.perf_counter()
        status, error = run_request(case, folder)
        return {"family": case.family, "case": case.name, "outcome": classify_http(case, status, error),
                "exit": status, "seconds": round(time.perf_counter() - start, 2), "last_line": error[:300]}
    before = {g: digest(folder / g) for g in case.guarded}
    args = [a.replace("{d}", str(folder)) for a in case.args]
    start = time.perf_counter()
    code, output, escaped = run_cli(args)
    changed = any(digest(folder / g) != h for g, h in before.items())
    kind = classify(case, code, output, escaped, changed)
    last = next((ln for ln in reversed(output.replace("\r", "\n").splitlines()) if ln.strip()), "")
    return {"family": case.family, "case": case.name, "outcome": kind, "exit": code,
            "seconds": round(time.perf_counter() - start, 2), "last_line": last[:300]}


def markdown(res: dict) -> str:
    lines = ["# Faults a user can cause: the CLI's answers", "",
             f"{res['cases']} cases in {len(res['families'])} families, {res['wall_s']:.0f} s: clean error "
             f"{res['clean_error']}, ok {res['ok']}, unexpected error (last-resort line) {res['unexpected_error']}, "
             f"traceback {res['traceback']}, silent wrong "
             f"{res['silent_wrong']}, data lost {res['data_lost']}, server 5xx {res.get('server_5xx', 0)}. "
             "Command: `python tests/test_fault_census.py`.", "",
             "| family | case | outcome | what the user sees (last line) |", "| --- | --- | --- | --- |"]
    for r in res["results"]:
        text = r["last_line"].replace("|", "\\|")
        lines.append(f"| {r['family']} | `{r['case']}` | {r['outcome']} | {text} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/fault_census", help="the record (the committed one: results/faults)")
    ap.add_argument("--only", default=None, help="run only the cases whose family or name contains this text")
    args = ap.parse_args()
    from tqdm import tqdm

    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        todo = [c for c in cases(Path(tmp)) if args.only is None or args.only in c.family + c.name]
        results = [run_case(c, Path(tmp) / f"case{i:03d}") for i, c in enumerate(tqdm(todo, desc="fault cases"))]
    kinds = ("clean_error", "ok", "unexpected_error", "traceback", "silent_wrong", "data_lost", "server_5xx",
             "not_run")
    counts = {k: sum(r["outcome"] == k for r in results) for k in kinds}
    res = {"cases": len(results), **counts, "families": sorted({r["family"] for r in results}),
           "wall_s": round(time.perf_counter() - start, 1), "results": results}
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from provenance import stamp

    res["command"] = "python tests/test_fault_census.py " + " ".join(sys.argv[1:])
    write_report(args.out, stamp(res), markdown(res), echo=False)
    print(json.dumps({k: res[k] for k in ("cases", *counts)}))
    bad = [r for r in results if r["outcome"] not in ("clean_error", "ok", "not_run")]
    for r in bad:
        print(f"{r['outcome']:13s} {r['family']}: {r['case']} -> {r['last_line']}")


@pytest.mark.slow
def test_every_user_fault_ends_in_one_clear_line_or_a_correct_result(tmp_path):
    todo = cases(tmp_path)
    results = [run_case(c, tmp_path / f"case{i:03d}") for i, c in enumerate(todo)]
    for i, (c, r) in enumerate(zip(todo, results, strict=True)):
        # a signal case depends on where the process is when the signal lands: one retry for that race
        # (the record, `python tests/test_fault_census.py`, runs each once)
        if c.signal is not None and r["outcome"] not in ("clean_error", "ok"):
            results[i] = run_case(c, tmp_path / f"case{i:03d}-again")
    bad = [f"{r['outcome']}: {r['family']}: {r['case']} -> {r['last_line']}" for r in results
           if r["outcome"] not in ("clean_error", "ok", "not_run")]
    assert len(results) > 200 and not bad, "\n".join(bad)


if __name__ == "__main__":
    main()
