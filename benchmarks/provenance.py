"""Where a benchmark result comes from: the commit, machine, command and date that made it.

Every benchmark adds these fields to the JSON it writes, `write_report(out, stamp(result), ...)`:
  commit        `git rev-parse HEAD` of the checkout the benchmark ran from
  commit_dirty  whether tracked files differed from that commit (`git status --porcelain -uno`)
  machine       {"cpu": model name, "flags": the SIMD flags that decide fp32/bf16 speed (AVX2,
                AVX-512, AVX512-BF16, AMX, ...), "cores": os.cpu_count(), "gpu": CUDA device or
                None, "torch": version}, merged into a `machine` dict the result already has
  command       the command line, `python <script relative to the repository> <arguments>`
  date          UTC, ISO 8601, to the second

The benchmarks are scripts (`python benchmarks/<purpose>/<name>.py`), so they import this module
after putting `benchmarks/` on `sys.path`. `stamp_file(path)` adds the fields to a JSON that code
outside `benchmarks/` wrote (e.g. the keypoint suite's `write_reports`), keeping its indentation.
"""

from __future__ import annotations

import datetime
import json
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str | None:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def machine() -> dict:
    """CPU model, its SIMD flags of interest, cores, GPU and torch version of this machine
    (`vismpc.device.describe_machine`, which the trainer also writes into every model's meta.json)."""
    from vismpc.device import describe_machine

    return dict(describe_machine())


def command(argv: list[str] | None = None) -> str:
    """`python <script> <args>`, the script relative to the repository when it lies inside it."""
    argv = list(sys.argv if argv is None else argv)
    if argv:
        script = Path(argv[0]).resolve()
        argv[0] = str(script.relative_to(ROOT)) if script.is_relative_to(ROOT) else argv[0]
    return "python " + shlex.join(argv)


def provenance() -> dict:
    """The provenance fields of a result made now, by this process."""
    return {"commit": _git("rev-parse", "HEAD"),
            "commit_dirty": bool(_git("status", "--porcelain", "-uno")),
            "machine": machine(), "command": command(),
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}


def stamp(result: dict) -> dict:
    """`result` with the provenance fields (a `machine` dict it has keeps its own keys too)."""
    fields = provenance()
    if isinstance(result.get("machine"), dict):
        fields["machine"] = {**result["machine"], **fields["machine"]}
    return {**result, **fields}


def stamp_file(path: str | Path) -> None:
    """Adds the provenance fields to the JSON file at `path`, keeping its indentation."""
    path = Path(path)
    text = path.read_text()
    indent = next((len(line) - len(line.lstrip(" ")) for line in text.splitlines()[1:2]), None) or None
    path.write_text(json.dumps(stamp(json.loads(text)), indent=indent) + "\n")
