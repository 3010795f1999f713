"""Where is the robot in the prediction? Two ways for the reach term (issue 41) to know: a designated
pixel on the pusher, propagated through the video model's predicted flow like the object's, or the
model's predicted robot state projected through the scene camera. Both against the simulator.

    python benchmarks/diagnose/robot_pixel.py [--sna assets/demo/sna-angled] [--tasks 4]

For each of `--tasks` anywhere-suite scenes (seed 2, no table uses it) and each of four straight
pushes at full speed (+x, +y, -y, diagonal), 15 steps from the scene's start: the error (px of the
64x64 image) of the propagated pixel's mean and of the projected predicted state after 5, 10, 15
steps, and how concentrated the propagated distribution still is (its peak). Writes
experiments/2026-12-21-reach-push/robot_pixel.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from vismpc.envs.visual_tasks import make_benchmark_env, robot_pixel, sample_anywhere_task
from vismpc.envs.wrappers import current_observation
from vismpc.evaluate.report import write_report
from vismpc.evaluate.video_push import suite_seed
from vismpc.metrics import mean_std
from vismpc.mpc import PlanSettings, load_world, projected_robot
from vismpc.nn.warp import expected_position

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

PUSHES = {"+x": (0.25, 0.0), "+y": (0.0, 0.25), "-y": (0.0, -0.25), "diagonal": (0.15, 0.15)}
STEPS = (5, 10, 15)


def probe(world, env, task, action) -> dict:
    """One push: errors of both estimates after STEPS, and the propagated distribution's peak."""
    env.set_state(task.state)
    obs = current_observation(env)
    world.set_designated(np.vstack([task.designated, robot_pixel(env)]))
    state = world.observe([obs, obs])
    pred = world.rollout(state, torch.tensor(action, dtype=torch.float32).expand(1, max(STEPS) // world.repeat, 2))
    propagated = world.to_obs(expected_position(pred.pixel_dists[0, :, -1])).numpy()  # [T,2]
    projected = world.to_obs(projected_robot(env, world)(pred)[0]).numpy()
    truth = []
    for _ in range(max(STEPS)):
        env.step(np.asarray(action))
        truth.append(robot_pixel(env))
    truth = np.array(truth)
    at = [s - 1 for s in STEPS]
    return {"propagated": np.linalg.norm(propagated[at] - truth[at], axis=1).tolist(),
            "projected": np.linalg.norm(projected[at] - truth[at], axis=1).tolist(),
            "moved": np.linalg.norm(truth[at] - truth[0], axis=1).tolist(),
            "peak": pred.pixel_dists[0, at, -1].amax((-1, -2)).tolist()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sna", default="assets/demo/sna-angled")
    ap.add_argument("--tasks", type=int, default=4)
    ap.add_argument("--out", default="experiments/2026-12-21-reach-push/robot_pixel")
    args = ap.parse_args()
    env = make_benchmark_env()
    world = load_world(args.sna, PlanSettings(), env=env)
    rows = [probe(world, env, sample_anywhere_task(env, suite_seed(2, i)), a)
            for i in range(args.tasks) for a in PUSHES.values()]
    env.close()
    res = {"checkpoint": args.sna, "tasks": args.tasks, "pushes": list(PUSHES), "steps": list(STEPS),
           **{k: [mean_std([r[k][j] for r in rows]) for j in range(len(STEPS))]
              for k in ("propagated", "projected", "moved", "peak")}}
    lines = [f"# Where is the robot in the prediction? ({args.sna}, {len(rows)} pushes)", "",
             "Error (px, 64x64 image) against the simulator's pusher, after each number of predicted steps of "
             "a straight full-speed push. `propagated`: a designated pixel on the pusher pushed through the "
             "predicted flow; `projected`: the model's predicted robot state through the scene camera; "
             "`moved`: how far the pusher really went; `peak`: the propagated distribution's largest value.", "",
             "| | " + " | ".join(f"{s} steps" for s in STEPS) + " |", "| --- |" + " --- |" * len(STEPS)]
    for k in ("propagated", "projected", "moved", "peak"):
        lines.append(f"| {k} | " + " | ".join(f"{m:.2f} ± {s:.2f}" for m, s in res[k]) + " |")
    write_report(Path(args.out), stamp(res), "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
