"""Ray plumbing shared by data collection and evaluation: run jobs on worker actors, results in
job order.

Each worker builds `worker = make_worker()` once (an env, models loaded from checkpoint paths)
and maps jobs with it; `make_worker` is pickled (cloudpickle) to the actors, so give it paths, not
loaded models. One worker (and no Ray address) runs in this process. Results must depend on the
job only (seed from the job's index) to be independent of the worker count.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from typing import TypeVar

from vismpc.errors import ConfigError

J = TypeVar("J")
R = TypeVar("R")

__all__ = ["gpu_share", "init_ray", "parallel_imap", "parallel_map"]


def gpu_share(device: str, workers: int) -> float:
    """The GPU share of each of `workers` Ray actors running on torch `device` ("cuda..." -> 1/workers)."""
    return 1.0 / workers if str(device).startswith("cuda") else 0.0


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """A Ray address `host:port` (or `ray://host:port`) that accepts a TCP connection within
    `timeout_s`; else one clear error (Ray itself would wait minutes for an unreachable cluster)."""
    import socket

    from vismpc.errors import ConfigError

    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"--ray-address {address!r} is not host:port (e.g. 10.0.0.5:6379)")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise ConfigError(f"cannot reach the Ray cluster at {address} ({exc.strerror or exc}); check the address "
                          f"or leave --ray-address out to run locally") from exc


def _start_time(pid: int) -> int | None:
    """The start time (clock ticks after boot) of process `pid`, or None when there is none: with
    the pid it names one process, even after the pid is reused."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[19])
    except (OSError, IndexError, ValueError):
        return None


def _children(pid: int) -> set[int]:
    """The pids of `pid`'s living child processes (empty where /proc is missing)."""
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return {int(c) for c in f.read().split()}
    except OSError:
        return set()


def process_tree(pid: int) -> dict[int, int | None]:
    """`pid` and every process below it, each with its start time (see `_start_time`)."""
    out, todo = {}, [pid]
    while todo:
        p = todo.pop()
        out[p] = _start_time(p)
        todo += _children(p)
    return out


def still_running(procs: dict[int, int | None]) -> list[int]:
    """The processes of `procs` ({pid: start time}) that still run (the same pid and start time)."""
    return [p for p, t in procs.items() if t is not None and _start_time(p) == t]


# The reaper: a small process that, once its parent (the driver) is gone however it ended (SIGKILL
# included; its stdin pipe reaches EOF), ends every process descending from the Ray processes the
# driver started (raylet, GCS, agents, workers), each known by pid and start time.
_REAPER = r"""# vismpc: ends the Ray processes of a driver that is gone
import os, select, signal, sys, time
def start(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[19])
    except (OSError, IndexError, ValueError):
        return None
def kids(pid):
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(c) for c in f.read().split()]
    except OSError:
        return []
known = {int(p): start(int(p)) for p in sys.argv[1:]}
driver = os.getppid()
group, since = os.getpgid(driver), start(driver)
def stat(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return int(fields[1]), int(fields[2]), int(fields[19])  # ppid, pgid, start time
    except (OSError, IndexError, ValueError):
        return None
def ray_process(pid):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmd = f.read()
    except OSError:
        return False
    return b"ray::" in cmd or b"/ray/" in cmd
def orphans():
    # what a dying Ray process spawned after the last scan: re-parented to init, still in the driver's
    # process group, younger than the driver and a Ray program (a command started in the same shell line
    # after the driver and detached, e.g. `nohup a & nohup b &`, is all of the rest)
    for name in os.listdir("/proc"):
        if name.isdigit() and int(name) not in known and int(name) not in (os.getpid(), driver):
            st = stat(int(name))
            if (st and st[1] == group and since is not None and st[2] >= since and (st[0] == 1 or st[0] in known)
                    and ray_process(int(name))):
                known[int(name)] = st[2]
def scan():
    todo = [p for p, t in known.items() if start(p) == t]
    while todo:
        for c in kids(todo.pop()):
            if c not in known and c != os.getpid():
                known[c] = start(c)
                todo.append(c)
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})  # started while the driver blocked it
while True:
    scan()
    if select.select([0], [], [], 0.5)[0] and not os.read(0, 4096):
        break
alive = lambda: [p for p, t in known.items() if t is not None and start(p) == t]
for round in range(4):  # again while new orphans turn up (a raylet cut short in its start spawns agents late)
    scan()
    orphans()
    if round and not alive():
        break
    for sig, wait in ((signal.SIGTERM, 1.0), (signal.SIGKILL, 0.0)):
        for p in alive():
            try:
                os.kill(p, sig)
            except OSError:
                pass
        end = time.monotonic() + wait
        while alive() and time.monotonic() < end:
            time.sleep(0.05)
    time.sleep(0.5)
"""
_REAPERS: list = []


def _start_reaper(roots: set[int]) -> None:
    """Starts the reaper (see `_REAPER`) for the processes `roots` and their descendants."""
    import subprocess
    import sys

    if not roots or not os.path.isdir("/proc"):
        return
    _REAPERS.append(subprocess.Popen([sys.executable, "-S", "-c", _REAPER, *map(str, sorted(roots))],
                                     stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     start_new_session=True))


def _import_ray():
    """`ray`, imported without its C++ failure-signal handler (read at import), which would dump
    "*** SIGTERM received ..." for a SIGTERM the CLI answers with its one line (a worker's crash still
    ends the job with its error)."""
    os.environ.setdefault("RAY_DISABLE_FAILURE_SIGNAL_HANDLER", "1")
    import ray

    return ray


def init_ray(workers: int, address: str | None = None) -> None:
    """Starts Ray (`workers` CPUs, no dashboard) or connects to the cluster at `address`, unless it
    is running already. Actors get one OpenMP/llvmpipe thread and this process's GL backend.

    The SIGINT and SIGTERM handlers set before stay in force (Ray's own would end the process by
    SIGABRT). A local Ray ends with this process, however it ends (a reaper process watches it,
    and each actor watches it too, see `_watch_driver`)."""
    import signal
    import threading

    ray = _import_ray()
    if ray.is_initialized():
        return
    env_vars = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "LP_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    if "PYOPENGL_PLATFORM" in os.environ:
        env_vars["PYOPENGL_PLATFORM"] = os.environ["PYOPENGL_PLATFORM"]
    if address and address != "auto":
        check_reachable(address)
    kwargs = {"address": address} if address else {"num_cpus": workers, "include_dashboard": False}
    main = threading.current_thread() is threading.main_thread()
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)} if main else {}
    before = _children(os.getpid())
    started = False
    try:
        ray.init(**kwargs, log_to_driver=False, configure_logging=False, runtime_env={"env_vars": env_vars})
        started = True
    except SystemExit as exc:  # Ray's own SIGTERM handler (sys.exit(15)) stood in for the caller's while it started
        handler = saved.get(signal.SIGTERM)
        if exc.code == signal.SIGTERM and callable(handler):
            handler(signal.SIGTERM, None)
        raise
    finally:
        for sig, handler in saved.items():
            if handler is not None:
                signal.signal(sig, handler)
        if not address:  # also when the start was cut short (Ctrl-C, SIGTERM): what it started ends with us
            signals = {signal.SIGINT, signal.SIGTERM}
            signal.pthread_sigmask(signal.SIG_BLOCK, signals)  # a signal now waits until the reaper runs
            try:
                reapers = len(_REAPERS)
                _start_reaper(_children(os.getpid()) - before - {r.pid for r in _REAPERS})
                if not started and len(_REAPERS) > reapers:  # the start failed: reap what it left now
                    _REAPERS[-1].stdin.close()
            finally:
                signal.pthread_sigmask(signal.SIG_UNBLOCK, signals)


def _watch_driver(pid: int, started: int | None, period_s: float = 1.0) -> None:
    """In a Ray actor: a daemon thread that ends this process once the driver (`pid`, started at
    `started`) is gone, e.g. SIGKILLed before it could stop its actors."""
    import threading
    import time

    if started is None:
        return

    def watch() -> None:
        while _start_time(pid) == started:
            time.sleep(period_s)
        os._exit(1)

    threading.Thread(target=watch, name="vismpc-driver-watch", daemon=True).start()


def _close(worker) -> None:
    close = getattr(worker, "close", None)
    if callable(close):
        close()


class _Actor:
    """One Ray actor: builds its worker once and runs jobs with one intra-op torch thread."""

    def __init__(self, make_worker: Callable[[], Callable], driver: tuple[int, int | None] | None = None) -> None:
        import torch

        if driver is not None:
            _watch_driver(*driver)
        torch.set_num_threads(1)
        self.worker = make_worker()

    def run(self, index: int, job):
        return index, self.worker(job)


def parallel_imap(make_worker: Callable[[], Callable[[J], R]], jobs: Iterable[J], workers: int = 1,
                  ray_address: str | None = None, progress: str | None = None, gpus_per_worker: float = 0.0,
                  done: int = 0, unit: str = "ep") -> Iterator[R]:
    """Yields `worker(job)` for each job in job order, each as soon as it and all before it are done.

    workers 1 (and no ray_address): in this process (the worker's `close()`, if any, runs at the end).
    Otherwise `workers` Ray actors (one CPU and one torch thread each, see `init_ray`), killed when
    the iterator finishes or is closed. progress: a tqdm label, or None; the bar counts the results
    yielded (in job order: what a caller storing them has kept), `done` jobs finished before (a resumed
    run) start it. gpus_per_worker: each actor's Ray GPU share (`gpu_share`;
    Ray hides GPUs from actors without one).
    """
    from tqdm import tqdm

    jobs = list(jobs)
    if workers < 1:
        raise ConfigError(f"need workers >= 1, got {workers}")
    bar = tqdm(total=done + len(jobs), initial=done, desc=progress, unit=unit, disable=progress is None,
               dynamic_ncols=True)
    if workers == 1 and not ray_address:
        worker = None
        try:  # the bar is closed however this ends, so a last line (an error, a signal's) starts a line
            worker = make_worker()
            for job in jobs:
                result = worker(job)
                bar.update(1)
                yield result
        finally:
            bar.close()
            if worker is not None:
                _close(worker)
        return
    ray = _import_ray()
    actors = []
    try:
        init_ray(workers, ray_address)
        workers = max(1, min(workers, len(jobs), int(ray.cluster_resources().get("CPU", workers))))
        actor_cls = ray.remote(num_cpus=1, num_gpus=gpus_per_worker)(_Actor)
        local = _REAPERS and not ray_address  # a Ray this process started: its actors run on this machine
        driver = (os.getpid(), _start_time(os.getpid())) if local else None
        actors = [actor_cls.remote(make_worker, driver) for _ in range(workers)]
        results: dict[int, R] = {}
        pending: dict = {}
        queue = list(enumerate(jobs))
        free = list(actors)
        next_index = 0
        while next_index < len(jobs):
            while free and queue:
                actor = free.pop()
                pending[actor.run.remote(*queue.pop(0))] = actor
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                free.append(pending.pop(ref))
                index, result = ray.get(ref)
                results[index] = result
            while next_index in results:  # the bar counts what the caller has been given (e.g. stored), in order
                bar.update(1)
                yield results.pop(next_index)
                next_index += 1
    finally:
        bar.close()
        for actor in actors:
            ray.kill(actor)


def parallel_map(make_worker: Callable[[], Callable[[J], R]], jobs: Iterable[J], workers: int = 1,
                 ray_address: str | None = None, progress: str | None = None, gpus_per_worker: float = 0.0
                 ) -> list[R]:
    """`[worker(job) for job in jobs]` on `workers` workers (see `parallel_imap`)."""
    it = parallel_imap(make_worker, jobs, workers, ray_address, progress, gpus_per_worker)
    try:
        return list(it)
    finally:
        it.close()
