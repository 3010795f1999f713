"""Benchmark reports: a result dict as `OUT.json` beside its Markdown `OUT.md`, each written to a
temporary file and renamed into place, so a stop mid-write never leaves a torn report."""

from __future__ import annotations

import json
import os
from pathlib import Path


def write_text_atomic(path: str | Path, text: str) -> None:
    """Writes `text` to a temporary file beside `path` and renames it into place (parents created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_report(out: str | Path, result: dict, markdown: str, echo: bool = True) -> None:
    """Writes `out` with suffix .json (`result`, indented) and .md (`markdown`); prints the Markdown."""
    out = Path(out)
    for path, text in ((out.with_suffix(".json"), json.dumps(result, indent=1) + "\n"),
                       (out.with_suffix(".md"), markdown)):
        write_text_atomic(path, text)
    if echo:
        print(markdown)
