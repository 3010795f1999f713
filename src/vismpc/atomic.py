"""Atomic file writes, the one way vismpc writes a file: into a hidden temporary file beside the
target, fsynced, then renamed onto it. A failure (a full disk, no permission) removes the temporary
file and becomes one `WriteError` line naming the target; the target keeps its old contents (or
stays absent), and so do all files written before."""

from __future__ import annotations

import errno
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from vismpc.errors import WriteError

__all__ = ["atomic_path", "umask_mode", "write_atomic", "write_error"]


def umask_mode() -> int:
    """The mode a plainly created file gets under the process's umask (e.g. 0644), which mkstemp's
    private 0600 would otherwise replace: written files are meant to be shared."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_error(path: str | Path, exc: OSError) -> WriteError:
    """The one-line error for an OSError met while writing `path`."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    hint = "; free some space and rerun" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else ""
    return WriteError(f"{path}: could not be written ({reason}){hint}; nothing half-written is left "
                      f"and earlier files are kept")


def _fsync(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yields a hidden temporary path beside `path` (same suffix, so libraries that pick a format by
    the name still do) for the caller to write; on a clean exit it is fsynced and renamed onto
    `path`. On any exception it is removed; an OSError is raised as a `WriteError` naming `path`."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".partial{path.suffix}")
        os.close(fd)
    except OSError as exc:
        raise write_error(path, exc) from exc
    tmp = Path(name)
    try:
        yield tmp
        _fsync(tmp)
        os.chmod(tmp, umask_mode())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise write_error(path, exc) from exc
        raise
    try:
        _fsync(path.parent, directory=True)  # the rename itself survives a power cut
    except OSError:
        pass


def write_atomic(path: str | Path, data: bytes | str) -> Path:
    """Writes `data` (str as UTF-8) to `path` atomically (see `atomic_path`); returns `path`."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    return path
