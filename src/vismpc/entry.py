"""The `vismpc` command's entry point: Ctrl-C and SIGTERM end it with one line from its first
instant. Importing the CLI loads torch (about 3 s), and a signal then would otherwise end the
process silently (SIGTERM) or with a traceback (Ctrl-C); once the CLI runs, `vismpc.cli.main`
handles them (finished work kept)."""

from __future__ import annotations

import os
import signal
import sys


def main() -> None:
    """Import the CLI with SIGTERM turned into KeyboardInterrupt, then run it."""
    got = {"sigterm": False}

    def on_sigterm(signum, frame):
        got["sigterm"] = True
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        from vismpc.cli import main as run
    except KeyboardInterrupt:
        how = "stopped by SIGTERM" if got["sigterm"] else "interrupted"
        print(f"vismpc: {how} while starting (nothing was done)", file=sys.stderr, flush=True)
        # at once: half-imported modules (torch) may not shut down cleanly, and there is nothing to keep
        os._exit(143 if got["sigterm"] else 130)
    signal.signal(signal.SIGTERM, previous)
    run()
