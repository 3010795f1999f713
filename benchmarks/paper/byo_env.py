"""Bring your own env: Visual Foresight on Gymnasium's MuJoCo `Pusher-v5`, rendered to pixels through
`vismpc.envs.adapters`, from random data to closed-loop control, against random actions.

What it does, all through the user-facing path (`collect`, `train_method("sna", preset="external")`,
`vismpc.api.plan_in_env`):
  1. collects `--episodes` random episodes (temporally correlated noise on the 7 joint torques,
     `--length` frames each) of Pusher-v5 rendered from a top-down free camera at 64x64, with the
     arm's joint positions and velocities (observation[0:14]) as the proprioceptive vector;
  2. trains an SNA with the `external` preset (the `cpu` preset's size, dims and per-dimension
     normalisation from the data) for `--steps` optimiser steps;
  3. on `--tasks` held-out seeds, clicks the designated pixel on the object and the goal pixel on
     the goal marker (both projected from the simulator with the camera's parameters: the adapter
     computes them for MuJoCo's free camera) and runs the quick CEM (64 samples, 2 iterations, 5
     blocks of 3 steps) for 15 MPC steps (45 env steps) with predictor propagation; the `random`
     row runs uniformly random actions on the same tasks.
Scores are the env's own distance measure, -info["reward_dist"] (metres, object to goal, 3-D
between body origins, so it never goes below the 4.8 cm height offset of the two bodies), at the
end of the episode; success: that distance below 0.10 m (fixed before any run). The
`keypoints_2d` row (with `--keypoints`) is the depth-free keypoint variant: `descriptors2d`
(descriptors from synthetic warps of the one camera) and `sds2d` (image-plane keypoints + the
dynamics MLP) with MPPI towards a goal image of the same scene with the object moved onto the goal
(set through the simulator: Pusher's object slide joints), latent L2 cost, 45 steps.

Run:  python benchmarks/paper/byo_env.py [--episodes 200 --steps 1000 --tasks 10]
Resumable: the dataset and the training resume, and each finished task is one cached JSON line
(`runs/cache/byo_env.jobs.jsonl`). Writes results/byo_env.{json,md} and docs/byo_pusher.gif.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from vismpc.data.collect import collect
from vismpc.data.store import EpisodeStore
from vismpc.envs.adapters import GymEnvSpec
from vismpc.envs.cameras import project
from vismpc.evaluate.report import write_report
from vismpc.evaluate.video_push import _weights_digest
from vismpc.metrics import mean_std
from vismpc.mpc import QUICK

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

CAMERA = {"distance": 1.4, "elevation": -89.0, "azimuth": 90.0, "lookat": [0.25, -0.25, -0.3]}
PUSHER = GymEnvSpec("Pusher-v5", kwargs={"width": 64, "height": 64, "default_camera_config": CAMERA},
                    proprio="0:14", distance_key="-reward_dist", ground_truth_bodies=("object", "goal"))
SUCCESS_M = 0.10
TASK_SEED = 50_000  # far from the collector's episode seeds


def task_pixels(env, seed: int) -> tuple[np.ndarray, np.ndarray, float]:
    """(designated [1,2], goal [1,2]) pixels of the object and the goal marker after `reset(seed)`,
    and the start distance (m, the env's measure)."""
    _, info = env.reset(seed=seed)
    cam = env.camera_params()[0]
    gt = info["ground_truth"]
    pix = project(np.stack([gt["object"], gt["goal"]]), np.array(cam["K"]), np.array(cam["world_from_camera"]))
    return pix[:1, :2], pix[1:, :2], float(np.linalg.norm(gt["object"] - gt["goal"]))


def run_row(row: str, model: Path, seed: int, gif: Path | None) -> dict:
    from vismpc.api import plan_in_env

    env = PUSHER.make()
    designated, goal, start = task_pixels(env, seed)
    settings = replace(QUICK, plans=15, planner="uniform" if row == "random" else "cem")
    out = plan_in_env(model, env, designated, goal, gif, seed=seed, settings=settings, device="cpu", gif_steps=1)
    env.close()
    final = out["distance"][1]
    return {"start_dist": start, "final_dist": final, "success": bool(final < SUCCESS_M),
            "plan_s": out["plan_time_s"], "believed_final_px": out["believed_final_dist_px"][0]}


def goal_observation(env, seed: int) -> dict:
    """The observation after `reset(seed)` with Pusher's object moved onto the goal (its two slide
    joints, qpos[-4:-2]; the arm where it starts): the goal image of the keypoint row."""
    import mujoco

    env.reset(seed=seed)
    base = env.unwrapped
    qpos, qvel = base.data.qpos.copy(), base.data.qvel.copy()
    origin = base.data.body("object").xpos[:2] - qpos[-4:-2]  # the object body's frame origin
    qpos[-4:-2] = base.data.body("goal").xpos[:2] - origin
    base.set_state(qpos, qvel)
    mujoco.mj_forward(base.model, base.data)
    return env.observation(base._get_obs())


def run_keypoints(folder: Path, seed: int) -> dict:
    """The keypoints_2d row on one task: sds2d + MPPI to the goal image, 45 env steps."""
    from vismpc.control import run_episode
    from vismpc.envs.adapters import env_action_spec
    from vismpc.mpc import KEYPOINT, load_world, make_controller

    env = PUSHER.make()
    goal_obs = goal_observation(env, seed)
    _, _, start = task_pixels(env, seed)
    model = load_world(folder, replace(KEYPOINT, precision="fp32"), "cpu", env)  # the registry: sds2d's world model
    controller = make_controller(model, KEYPOINT, env_action_spec(env), model.default_cost())
    episode = run_episode(env, controller, model.encode_goal(goal_obs), 45, seed=seed)
    env.close()
    final = episode.final_info["distance"]
    return {"start_dist": start, "final_dist": final, "success": bool(final < SUCCESS_M),
            "plan_s": float(np.mean(episode.plan_times_s))}


def data_check(n: int, length: int) -> dict:
    """What the random data can teach: over `n` episodes of the collection policy (same seeds as
    the dataset's first `n`, rendered at 16x16 only for speed), the fraction in which the object
    moved more than 1 cm and the median closest fingertip-object distance (m), from the simulator."""
    from vismpc.data.collect import episode_seed, make_policy

    env = replace(PUSHER, kwargs={**PUSHER.kwargs, "width": 16, "height": 16}).make()
    moved, closest = [], []
    for k in range(n):
        seed = episode_seed(0, k)
        obs, info = env.reset(seed=seed)
        act = make_policy(env, None, np.random.default_rng(seed))
        data = env.unwrapped.data
        start, near = data.body("object").xpos[:2].copy(), np.inf
        for _ in range(length - 1):
            obs, _, _, _, info = env.step(act(obs, info))
            near = min(near, float(np.linalg.norm(data.body("tips_arm").xpos[:2] - data.body("object").xpos[:2])))
        moved.append(float(np.linalg.norm(data.body("object").xpos[:2] - start)) > 0.01)
        closest.append(near)
    env.close()
    return {"episodes": n, "object_moved_fraction": round(float(np.mean(moved)), 3),
            "median_closest_tip_object_m": round(float(np.median(closest)), 3)}


def summarize(results: list[dict]) -> dict:
    return {"final_dist": mean_std([r["final_dist"] for r in results]),
            "start_dist": mean_std([r["start_dist"] for r in results]),
            "improvement": mean_std([r["start_dist"] - r["final_dist"] for r in results]),
            "success_rate": round(float(np.mean([r["success"] for r in results])), 3),
            "plan_s": mean_std([r["plan_s"] for r in results]), "n": len(results)}


def markdown(result: dict) -> str:
    lines = [f"# Bring your own env: {result['env']}\n",
             f"Visual Foresight (SNA, `external` preset) trained on {result['episodes']} random episodes of "
             f"{result['length']} frames ({result['train_steps']} steps, {result['train_s'] / 60:.1f} min of training; "
             f"collection {(result['collect_s'] or float('nan')) / 60:.1f} min) on this machine: {result['machine']}. "
             f"{result['n_tasks']} held-out tasks (seeds {TASK_SEED}+), 15 MPC steps of 3 env steps, quick CEM. "
             f"Distances: the env's own measure, -reward_dist, in metres (object to goal; 0.048 m at best). "
             f"Success: final distance < {SUCCESS_M} m."
             + (f" keypoints_2d: descriptors2d + sds2d trained in {result['keypoints_train_s'] / 60:.1f} min, MPPI "
                f"to a goal image, 45 steps." if result.get("keypoints_train_s") else "") + "\n",
             "| row | start (m) | final (m) | improvement (m) | success | plan time (s) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, r in result["rows"].items():
        if "final_dist" not in r:
            lines.append(f"| {name} | {r.get('note', 'not run')} | | | | |")
            continue
        f = lambda ms: f"{ms[0]:.3f} ± {ms[1]:.3f}"  # noqa: E731
        lines.append(f"| {name} | {f(r['start_dist'])} | {f(r['final_dist'])} | {f(r['improvement'])} | "
                     f"{r['success_rate']:.2f} | {r['plan_s'][0]:.2f} |")
    c = result["data_check"]
    moved, near = 100 * c["object_moved_fraction"], c["median_closest_tip_object_m"]
    lines.append(f"\nWhat the random data holds (the collection policy replayed in the simulator, first "
                 f"{c['episodes']} episodes): the object moved more than 1 cm in {moved:.0f}% of them; the "
                 f"fingertip came no closer to it than {near:.2f} m (median).")
    lines.append(f"\nRerun: `{result['command']}`\n")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--length", type=int, default=30)
    ap.add_argument("--steps", type=int, default=1000, help="training steps of the SNA")
    ap.add_argument("--tasks", type=int, default=10)
    ap.add_argument("--workers", type=int, default=1, help="collection workers")
    ap.add_argument("--keypoints", action="store_true", help="also the depth-free keypoint row (descriptors2d + "
                    "sds2d + MPPI)")
    ap.add_argument("--descriptor-steps", type=int, default=500)
    ap.add_argument("--dynamics-epochs", type=int, default=120)
    ap.add_argument("--work", type=Path, default=Path("runs/byo"), help="dataset and model folder")
    ap.add_argument("--out", type=Path, default=Path("results/byo_env"))
    ap.add_argument("--gif", type=Path, default=Path("docs/byo_pusher.gif"))
    args = ap.parse_args()
    import os
    import platform

    from vismpc.api import train_method

    previous = json.loads(args.out.with_suffix(".json").read_text()) if args.out.with_suffix(".json").exists() else {}
    had = EpisodeStore.open(args.work / "pusher.zarr").n_episodes if (args.work / "pusher.zarr").exists() else 0
    t0 = time.perf_counter()
    store = collect(PUSHER, args.work / "pusher.zarr", args.episodes, args.length, workers=args.workers)
    collect_s = time.perf_counter() - t0 if had == 0 else previous.get("collect_s")  # a resumed run: the first's
    t0 = time.perf_counter()
    trained = train_method("sna", store.path, args.work / "sna", "external", {"train.steps": args.steps})
    train_s = float(trained.meta["training"].get("train_time_s", time.perf_counter() - t0))
    cache = Path("runs/cache") / args.out.with_suffix(".jobs.jsonl").name
    done = {}
    if cache.exists():
        for line in cache.read_text().splitlines():
            d = json.loads(line)
            done[d["key"]] = d["result"]
    from tqdm import tqdm

    check = data_check(min(50, args.episodes), args.length)
    row_names = ["video", "random"]
    digests = {"video": _weights_digest(args.work / "sna")}
    digests["random"] = digests["video"]
    kp_s = None
    if args.keypoints:
        train_method("descriptors2d", store.path, args.work / "kp2d" / "descriptors", None,
                     {"train.steps": args.descriptor_steps})
        train_method("sds2d", store.path, args.work / "kp2d", None, {"train.epochs": args.dynamics_epochs},
                     descriptors=args.work / "kp2d" / "descriptors")
        kp_s = round(sum(json.loads((args.work / "kp2d" / part / "meta.json").read_text())["training"]["train_time_s"]
                         for part in ("descriptors", "dynamics")), 1)  # as trained, also when resumed
        row_names.append("keypoints_2d")
        digests["keypoints_2d"] = _weights_digest(args.work / "kp2d" / "dynamics")
    key_of = lambda row, i: json.dumps([row, i, digests[row], asdict(QUICK)])  # noqa: E731
    jobs = [(row, i) for i in range(args.tasks) for row in row_names]
    for row, i in tqdm(jobs, desc="byo tasks"):
        key = key_of(row, i)
        if key in done:
            continue
        if row == "keypoints_2d":
            done[key] = run_keypoints(args.work / "kp2d", TASK_SEED + i)
        else:
            done[key] = run_row(row, args.work / "sna", TASK_SEED + i, args.gif if (row, i) == ("video", 0) else None)
        with cache.open("a") as f:
            f.write(json.dumps({"key": key, "result": done[key]}) + "\n")
    rows = {row: summarize([done[key_of(row, i)] for i in range(args.tasks)]) for row in row_names}
    if not args.keypoints:
        rows["keypoints_2d"] = {"note": "not run (--keypoints)"}
    kp_flags = (f" --keypoints --descriptor-steps {args.descriptor_steps} --dynamics-epochs {args.dynamics_epochs}"
                if args.keypoints else "")
    result = {"env": "Pusher-v5", "episodes": store.n_episodes, "length": args.length, "train_steps": args.steps,
              "train_s": round(train_s, 1), "keypoints_train_s": kp_s,
              "collect_s": None if collect_s is None else round(collect_s, 1),
              "n_tasks": args.tasks,
              "distance_unit": "m", "success_below": SUCCESS_M, "rows": rows,
              "data_check": check,
              "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
              "command": f"python benchmarks/paper/byo_env.py --episodes {args.episodes} --steps {args.steps} "
                         f"--tasks {args.tasks}" + kp_flags}
    write_report(args.out, stamp(result), markdown(result))


if __name__ == "__main__":
    main()
