"""Environment and collection throughput on this machine.

Run:  .venv/bin/python benchmarks/speed/env_throughput.py [--episodes 60] [--out results/env_throughput.json]

Measures, one after the other in one process:
  env_steps_per_s_1_worker       env.step with the full observation (two cameras, RGB + depth, 64x64)
  collect_steps_per_s_1_worker   `collect` inline, through the dataset writer, episodes of 40 steps
  collect_steps_per_s_2_workers  the same with 2 Ray workers (Ray started before timing; actor start included)
  render_fps_64                  one 64x64 RGB render (update_scene + render) alone
and the ratio collect_2 / collect_1. Writes JSON (with the machine description) to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

os.environ.setdefault("MUJOCO_GL", "egl")


def env_steps_per_s(steps: int) -> float:
    from vismpc.envs import make_env

    env = make_env("top-down")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):  # warm-up
        env.step(rng.uniform(-0.25, 0.25, 2))
    t0 = time.perf_counter()
    for k in range(steps):
        _, _, _, truncated, _ = env.step(rng.uniform(-0.25, 0.25, 2))
        if truncated:
            env.reset(seed=k)
    return steps / (time.perf_counter() - t0)


def render_fps(frames: int) -> float:
    from vismpc.envs import make_env

    env = make_env("top-down")
    env.reset(seed=0)
    env.render()
    t0 = time.perf_counter()
    for _ in range(frames):
        env.renderer.update_scene(env.data, "top")
        env.renderer.render()
    return frames / (time.perf_counter() - t0)


def collect_steps_per_s(episodes: int, workers: int, tmp: Path) -> float:
    from vismpc.data.collect import collect

    out = tmp / f"collect_{workers}.zarr"
    t0 = time.perf_counter()
    collect("top-down", out, episodes, 40, workers=workers, seed=0, progress=False)
    dt = time.perf_counter() - t0
    shutil.rmtree(out)
    return episodes * 40 / dt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--out", type=Path, default=Path("results/env_throughput.json"))
    args = parser.parse_args()

    import ray

    tmp = Path(tempfile.mkdtemp(prefix="vismpc_bench_"))
    results = {"machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                           "python": platform.python_version(), "mujoco_gl": os.environ["MUJOCO_GL"]}}
    results["env_steps_per_s_1_worker"] = env_steps_per_s(args.steps)
    results["render_fps_64"] = render_fps(args.steps)
    results["collect_steps_per_s_1_worker"] = collect_steps_per_s(args.episodes, 1, tmp)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False,
             runtime_env={"env_vars": {"MUJOCO_GL": os.environ["MUJOCO_GL"], "LP_NUM_THREADS": "1"}})
    collect_steps_per_s(4, 2, tmp)  # warm the worker processes' imports
    results["collect_steps_per_s_2_workers"] = collect_steps_per_s(args.episodes, 2, tmp)
    ray.shutdown()
    results["collect_speedup_2_workers"] = results["collect_steps_per_s_2_workers"] / results[
        "collect_steps_per_s_1_worker"]
    results["settings"] = {"env": "top-down", "cameras": 2, "image": "64x64 RGB + depth", "episode_length": 40,
                           "episodes": args.episodes, "env_steps": args.steps}
    results = {k: round(v, 2) if isinstance(v, float) else v for k, v in results.items()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(stamp(results), indent=2) + "\n")
    print(json.dumps(results, indent=2))
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
