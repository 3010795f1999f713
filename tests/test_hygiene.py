"""Process and machine hygiene (issue 44): Ray processes end with a SIGKILLed parent, SIGTERM ends a
parallel command with its one line, the AVX2-only fallback paths run on any CPU, the system-deps
script waits for the package lock. Processes are told apart by pid and start time, never by name,
so other Ray jobs on the machine are left alone."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from vismpc.parallel import process_tree as _tree
from vismpc.parallel import still_running as _alive

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
VISMPC = [PY, "-c", "from vismpc.cli import main; main()"]


def _wait_for(path: Path, text: str | int, proc: subprocess.Popen, timeout_s: float) -> str:
    """The file's text once it holds `text`, or (an int) once its progress bar has counted that many."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        content = path.read_text() if path.exists() else ""
        counts = [int(n) for n in re.findall(r"(\d+)/\d+ \[", content)]
        if (text in content) if isinstance(text, str) else (counts and max(counts) >= text):
            return content
        assert proc.poll() is None, f"exited early ({proc.returncode}): {content[-2000:]}"
        time.sleep(0.2)
    raise AssertionError(f"no {text!r} after {timeout_s} s: {content[-2000:]}")


@pytest.mark.slow
def test_ray_processes_end_with_a_sigkilled_parent(tmp_path):
    script = textwrap.dedent("""
        import os, time
        from vismpc.parallel import parallel_imap

        class Worker:
            def __call__(self, job):
                t = time.time()
                while time.time() - t < job:  # busy, as a worker stepping an env is
                    sum(range(1000))
                return os.getpid()

        for pid in parallel_imap(Worker, [0.1, 0.1, 600, 600], workers=2):
            print("worker", pid, flush=True)
        """)
    log = tmp_path / "log.txt"
    with log.open("w") as f:
        proc = subprocess.Popen([PY, "-c", script], stdout=f, stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        text = _wait_for(log, "worker", proc, 120)
        time.sleep(1.0)  # both first jobs done, the long ones running
        tree = _tree(proc.pid)
        workers = {int(line.split()[1]) for line in text.splitlines() if line.startswith("worker")}
        assert workers <= set(tree), (workers, tree)  # the workers are this job's, by pid
        assert len(tree) > 3  # Ray's own processes and a reaper
    finally:
        proc.kill()
        proc.wait()
    end = time.monotonic() + 30  # the reaper polls; on a machine busy with other work it may wait its turn
    while _alive(tree) and time.monotonic() < end:
        time.sleep(0.2)
    left = _alive(tree)
    names = {}
    for p in left:  # leave nothing behind even when the test fails
        try:
            names[p] = Path(f"/proc/{p}/cmdline").read_bytes()[:80]
            os.kill(p, signal.SIGKILL)
        except (OSError, ProcessLookupError):  # it ended just now
            pass
    assert not left, f"still running 30 s after the parent's SIGKILL: {names}"


@pytest.mark.slow
def test_a_command_detached_beside_a_ray_driver_outlives_its_reaper(tmp_path):
    """`nohup a & nohup b &` in one shell line puts b in a's process group, re-parented to init and
    younger than a: the reaper's search for Ray's orphans took b for one and killed it when a ended."""
    driver = textwrap.dedent("""
        import time
        from vismpc.parallel import parallel_imap

        class Worker:
            def __call__(self, job):
                return job

        print(list(parallel_imap(Worker, [1, 2], workers=2)), flush=True)
        time.sleep(3)
        """)
    pid_file = tmp_path / "bystander.pid"
    line = f"{PY} -c '{driver}' & sleep 1; (sleep 300 & echo $! > {pid_file}); wait"
    subprocess.run(["bash", "-c", line], cwd=ROOT, check=True, timeout=300, stdout=subprocess.DEVNULL)
    bystander = int(pid_file.read_text())
    try:
        with open(f"/proc/{bystander}/stat") as f:
            assert f.read().rsplit(")", 1)[1].split()[2] == str(os.getpgid(0))  # the driver's group
        time.sleep(8)  # the reaper's rounds after the driver's end
        assert Path(f"/proc/{bystander}").exists(), "the reaper killed a command that is not Ray's"
    finally:
        try:
            os.kill(bystander, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.mark.slow
def test_sigterm_ends_a_parallel_collect_with_one_line(tmp_path):
    out = tmp_path / "d.zarr"
    err = tmp_path / "err.txt"
    args = [*VISMPC, "collect", "--episodes", "200", "--length", "4", "--workers", "2", "--out", str(out),
            "--set", "height=16", "--set", "width=16"]
    with err.open("w") as f:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=f, cwd=ROOT)
    try:
        _wait_for(err, 5, proc, 180)  # Ray up and episodes done (the bar may skip a count)
        time.sleep(0.5)
        tree = _tree(proc.pid)
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(60)
    finally:
        proc.kill()
    text = err.read_text()
    lines = [line for line in text.splitlines() if line.startswith("vismpc:")]
    assert code == 143, text[-2000:]
    assert lines == ["vismpc: stopped by SIGTERM (finished work so far is kept)"], text[-2000:]
    assert "Traceback" not in text and "SIGTERM received" not in text, text[-2000:]
    end = time.monotonic() + 10
    while _alive({p: t for p, t in tree.items() if p != proc.pid}) and time.monotonic() < end:
        time.sleep(0.2)
    assert not _alive({p: t for p, t in tree.items() if p != proc.pid})
    info = subprocess.run([*VISMPC, "dataset", "info", str(out), "--json"], capture_output=True, text=True, cwd=ROOT)
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["episodes"] >= 1, info.stdout  # the finished episodes are kept


def test_forced_avx2_fallback_picks_the_fallback_and_plans(tmp_path):
    """VISMPC_CPU_ISA=avx2: no native bf16 (auto -> fp32), oneDNN capped at AVX2 (its fused bf16
    linear does not exist there: the probe must say so, not crash), and a planner step runs."""
    script = textwrap.dedent("""
        import sys, torch
        sys.path.insert(0, "benchmarks/speed")
        from vismpc.device import cpu_has_native_bf16, resolve_precision
        import planner_speed as ps

        assert not cpu_has_native_bf16() and resolve_precision("auto") == "fp32"
        assert not torch.ops.mkldnn._is_mkldnn_bf16_supported()  # oneDNN runs as on an AVX2-only CPU
        for precision in ("fp32", "bf16"):
            model, state, goal, objective = ps.problem(torch.device("cpu"), precision)
            assert model.linear_path == "addmm_relu+addmm_add", model.linear_path
            planner = ps.MPPIPlanner(ps.SPEC, ps.MPPIConfig(samples=32, iterations=1, horizon=3), seed=0)
            with torch.inference_mode():
                plan = planner.plan(objective)
            assert plan.shape == (3, 2) and torch.isfinite(plan).all()
        print("ok")
        """)
    env = {**os.environ, "VISMPC_CPU_ISA": "avx2"}
    env.pop("ONEDNN_MAX_CPU_ISA", None)
    r = subprocess.run([PY, "-c", script], capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-3000:]


def test_native_probe_matches_the_cpu():
    """Without the override the fused path is chosen exactly where the op runs in that dtype."""
    import torch

    sys.path.insert(0, str(ROOT / "benchmarks" / "speed"))
    import planner_speed as ps

    from vismpc.device import cpu_has_native_bf16, cpu_isa_limited, resolve_precision

    if cpu_isa_limited():
        pytest.skip("VISMPC_CPU_ISA is set")
    assert resolve_precision("auto", "cpu") == ("bf16" if cpu_has_native_bf16() else "fp32")
    for dtype in (torch.float32, torch.bfloat16):
        fn, name = ps._linear_relu_fn(torch.device("cpu"), dtype)
        x, w, b = torch.randn(8, 38).to(dtype), torch.randn(500, 38).to(dtype), torch.randn(500).to(dtype)
        assert fn(x, w, b).shape == (8, 500), name  # whatever was chosen runs


def _apt_stubs(tmp_path: Path, locked_times: int) -> tuple[dict, Path]:
    """A PATH with stub dpkg-query (libosmesa6 missing) and apt-get (fails on the dpkg lock the
    first `locked_times` calls, then succeeds; records each call)."""
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    calls, count = tmp_path / "calls.txt", tmp_path / "count"
    (bin_ / "dpkg-query").write_text('#!/bin/sh\n[ "$3" = libosmesa6 ] && exit 1\necho "install ok installed"\n')
    (bin_ / "apt-get").write_text(textwrap.dedent(f"""\
        #!/bin/sh
        n=$(cat {count} 2>/dev/null || echo 0); echo $((n + 1)) > {count}
        echo "apt-get $*" >> {calls}
        if [ "$n" -lt {locked_times} ]; then
          echo "E: Could not get lock /var/lib/dpkg/lock-frontend. It is held by process 1 (apt-get)" >&2; exit 100
        fi
        """))
    for f in bin_.iterdir():
        f.chmod(0o755)
    return {**os.environ, "PATH": f"{bin_}:{os.environ['PATH']}", "APT_LOCK_POLL": "0.1"}, calls


@pytest.mark.skipif(os.geteuid() != 0, reason="as non-root the script calls sudo, which would not see the stubs")
def test_install_script_waits_for_the_package_lock(tmp_path):
    script = ROOT / "scripts" / "install_system_deps.sh"
    assert subprocess.run(["bash", "-n", str(script)]).returncode == 0
    env, calls = _apt_stubs(tmp_path, locked_times=3)
    r = subprocess.run(["bash", str(script)], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("waiting up to 300s for another package manager") == 1, r.stdout
    lines = calls.read_text().splitlines()
    assert all("-o DPkg::Lock::Timeout=300" in line for line in lines), lines
    assert [line.split()[3] for line in lines] == ["update"] * 4 + ["install"], lines
    assert lines[-1].endswith("libosmesa6"), lines


@pytest.mark.skipif(os.geteuid() != 0, reason="as non-root the script calls sudo, which would not see the stubs")
def test_install_script_gives_up_on_a_lock_held_too_long(tmp_path):
    env, _ = _apt_stubs(tmp_path, locked_times=10**6)
    r = subprocess.run(["bash", str(ROOT / "scripts" / "install_system_deps.sh")], capture_output=True, text=True,
                       env={**env, "APT_LOCK_TIMEOUT": "1"}, timeout=60)
    assert r.returncode != 0
    assert "the package lock was still held after 1s" in r.stderr, r.stderr
