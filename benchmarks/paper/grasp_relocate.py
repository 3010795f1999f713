"""Grasping and multi-view Visual Foresight (§7, §8.2.2) in the gripper scene: object relocation and
3-D lifts given by pixels in two camera views.

Rows, all through the one closed loop (`vismpc.evaluate.video_push.run_task`: mixed continuous +
discrete CEM over x-y-z velocity and the close command, with the §6 warm start, through one
two-view SNA; expected-distance cost over both views, equal weights):
  reflex     the model trained on data collected with the grasp reflex (~25% of episodes grasp)
  no_reflex  the model trained on data without it (random close commands; ~5% grasp)
  random     uniformly random actions on the same tasks: the floor
  reflex_oracle  the reflex model with the designated pixels put where the simulator says the object
             is in each view before every plan (the registration benchmark's oracle): how much of the
             gap is the model's own propagation of the pixels drifting from the real object
  scripted   a pick-and-place script reading the simulator's true state (`ScriptedPickPlace`), in the
             same number of real steps: the ceiling, which says whether the tasks can be done in time
Sections: `relocate`, 20 tasks moving object 0 to a target 10-18 cm away on the table (success:
its centre within 5 cm; how often the plan grasps vs pushes: `grasp_fraction`, the fraction of
episodes in which the object was lifted while held), and `lift`, raising object 0 by 10 cm where
it stands (success: 8 cm or more; a task the front view alone cannot tell from "push it away").
Distances from the simulator: cm in the world and px per view (64x64).
`--start near` runs the same tasks with the gripper starting beside object 0 and above the table
(`grasp_tasks.place_gripper_near`, `NEAR_RANGE` and `NEAR_HEIGHT`; an easier benchmark than the
paper's, written to its own --out): whether the planner grasps once the object is within a plan's reach.
`--run-reflex` keeps the grasp reflex on the robot in the planned episodes (`vismpc.envs.reflex`:
it closes below the collector's 1.2 cm whatever the plan says, and the rollouts apply the same rule,
so CEM never asks the model about an open gripper at table level, which the reflex data never
shows; not the paper's, which uses the reflex for collection only; its own --out).

Run (the two shipped models; the README's "Grasping" section rebuilds data and models):
    python benchmarks/paper/grasp_relocate.py --reflex assets/benchmark/sna-grasp \
        --no-reflex assets/benchmark/sna-grasp-noreflex --mode quick --workers 2 --compile
Configurations run on Ray workers and are cached one JSON line each (`--cache`), so a stopped run
resumes. Writes results/grasp_relocate.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from vismpc.envs import make_env
from vismpc.envs.grasp_tasks import LIFT_SUCCESS_CM, NEAR_HEIGHT, NEAR_RANGE, RELOCATE_SUCCESS_CM, success
from vismpc.envs.reflex import REFLEX_HEIGHT
from vismpc.evaluate.report import write_report
from vismpc.evaluate.video_push import (
    SCENES,
    SUITE_PLANS,
    add_cost_option,
    add_precision_option,
    run_jobs,
    sampler,
    suite_jobs,
    suite_seed,
)
from vismpc.metrics import mean_std
from vismpc.mpc import QUICK, PlanSettings, run_scripted_task
from vismpc.viz import write_gif

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

# where --start near puts the gripper, for the report and --help
NEAR = (f"{NEAR_RANGE[0] * 100:.0f}-{NEAR_RANGE[1] * 100:.0f} cm beside it, {NEAR_HEIGHT[0] * 100:.0f}-"
        f"{NEAR_HEIGHT[1] * 100:.0f} cm above the table")
MODES = {"quick": (QUICK, 20, 10), "full": (PlanSettings(), 20, 10)}  # settings, relocate / lift tasks
SECTIONS = {"relocate": ("reflex", "no_reflex", "random", "reflex_oracle"),
            "lift": ("reflex", "random", "reflex_oracle")}
# row -> (model, planner, how the designated pixels are found before each plan)
ROWS = {"reflex": ("reflex", "cem", "propagation"), "no_reflex": ("no_reflex", "cem", "propagation"),
        "random": ("reflex", "uniform", "propagation"), "reflex_oracle": ("reflex", "cem", "oracle")}
UPPER_BOUND = "scripted"  # run in this process after the planners' rows (physics only, seconds)


def summarize(kind: str, results) -> dict:
    cm = np.array([r.final_dist_cm for r in results])
    lift = np.array([r.lift_cm for r in results])
    px = np.array([r.final_dist_px for r in results])  # [n,V]
    start = np.array([r.start_dist_px for r in results])
    ok = [success(kind, c, h) for c, h in zip(cm, lift, strict=True)]
    return {"success": round(float(np.mean(ok)), 3), "final_dist_cm": mean_std(cm), "lift_cm": mean_std(lift),
            "final_dist_px": [mean_std(px[:, v]) for v in range(px.shape[1])],
            "start_dist_px": [mean_std(start[:, v]) for v in range(px.shape[1])],
            "grasp_fraction": round(float(np.mean([bool(r.grasped) for r in results])), 3),
            "moved_at_step": [r.moved_at_step for r in results],  # first step the object was 1 cm off (None: never)
            "plan_time_s": mean_std(times) if (times := [t for r in results for t in r.plan_times_s]) else None,
            "final_cm": cm.round(2).tolist()}


def grasp_fraction(model: str) -> float | None:
    """The grasp episode fraction of the dataset `model` was trained on, where it is on this machine."""
    from vismpc.data.store import EpisodeStore
    from vismpc.errors import VismpcError

    try:
        return round(EpisodeStore.open(_config(model)["dataset"]).grasp_episode_fraction(), 4)
    except (VismpcError, OSError, KeyError, ValueError, TypeError):
        return None


def trained_horizon(model: str) -> int | None:
    """How many steps ahead the video model at `model` was trained to predict (its config's horizon)."""
    try:
        return int(_config(model)["model"]["horizon"])
    except (OSError, KeyError, ValueError, TypeError):
        return None


def _config(model: str) -> dict:
    """The checkpoint's config.json (what it was trained with and on)."""
    return json.loads((Path(model) / "config.json").read_text())


def scripted(kind: str, n: int, seed: int, steps: int, gif: bool) -> list:
    """The upper-bound row: `run_scripted_task` on the suite's `n` tasks (the planners' scenes and seeds)."""
    env = make_env(SCENES[kind])
    try:
        return [run_scripted_task(env, sampler(kind)(env, suite_seed(seed, i)), steps, record=gif and i == 0)
                for i in range(n)]
    finally:
        env.close()


def moved(steps: list) -> str:
    """'k of n, step m' for the tasks whose object moved 1 cm (m: their median first step)."""
    hit = [t for t in steps if t is not None]
    return f"{len(hit)} of {len(steps)}" + (f", step {np.median(hit):.0f}" if hit else "")


def markdown(res: dict) -> str:
    fmt = lambda ms: f"{ms[0]:.2f} ± {ms[1]:.2f}"  # noqa: E731
    s = res["settings"]
    frac = lambda f: "an unknown fraction: its dataset is not on this machine" if f is None else f  # noqa: E731
    lines = [f"# Grasping and two-view Visual Foresight ({res['mode']} mode, seed {res['seed']}, "
             f"{res['wall_s']:.0f} s, {res['workers']} workers)", "",
             f"Models: reflex {res['models']['reflex']} (trained on data whose episodes grasp "
             f"{frac(res['grasp_episode_fraction'])}), no reflex "
             + (f"{res['models']['no_reflex']} ({frac(res['grasp_episode_fraction_no_reflex'])})"
                if res["models"]["no_reflex"] else "not run") + "; steps each was trained to predict: "
             f"{res.get('model_horizons')}. CEM {s['population']} samples x {s['iterations']} "
             f"iterations over x-y-z velocity and the close command, {s['blocks']} blocks x {s['repeat']} steps; "
             f"{s['cost']} pixel cost in both views, equal weights. Unseen seeds."
             + (f" **Gripper started near object 0** ({NEAR}): an easier benchmark than the paper's."
                if res.get("start") == "near" else "")
             + (" **The robot keeps the grasp reflex at run time** (`--run-reflex`: it closes below "
                f"{100 * REFLEX_HEIGHT:.1f} cm whatever the plan says, and the planner's rollouts apply the same "
                "rule; not the paper's, which uses the reflex for data collection)."
                if s.get("run_reflex") else ""), ""]
    for kind, title, crit in (("relocate", "Object relocation", f"centre within {RELOCATE_SUCCESS_CM:.0f} cm"),
                              ("lift", "Lift by 10 cm", f"raised {LIFT_SUCCESS_CM:.0f} cm or more")):
        if kind not in res:
            continue
        sec = res[kind]
        lines += [f"## {title}: {sec['n']} tasks, {sec['plans']} MPC steps (success: {crit})", "",
                  "| row | success | final dist. (cm) | lift (cm) | final px front / side | start px front / side "
                  "| grasped | moved 1 cm: tasks, median step |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for name, r in sec["rows"].items():
            lines.append(f"| {name} | {r['success']:.2f} | {fmt(r['final_dist_cm'])} | {fmt(r['lift_cm'])} | "
                         + " / ".join(fmt(v) for v in r["final_dist_px"]) + " | "
                         + " / ".join(fmt(v) for v in r["start_dist_px"]) + f" | {r['grasp_fraction']:.2f} | "
                         + moved(r["moved_at_step"]) + " |")
        lines.append("")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reflex", required=True, help="two-view video model trained on data with the grasp reflex")
    ap.add_argument("--no-reflex", default=None, help="the same model trained on data without the reflex (needed "
                    "for the no_reflex row)")
    ap.add_argument("--mode", choices=list(MODES), default="quick")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    add_precision_option(ap)
    add_cost_option(ap)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--ray-address", default=None)
    ap.add_argument("--out", default="results/grasp_relocate")
    ap.add_argument("--cache", default=None,
                    help="finished configurations (default runs/cache/<name of OUT>.jobs.jsonl)")
    ap.add_argument("--tasks", type=int, default=None, help="at most this many tasks per section (trying the "
                    "script; not the benchmark)")
    ap.add_argument("--plans", type=int, default=None, help="MPC steps per episode instead of the suites' "
                    "(trying the script; not the benchmark)")
    ap.add_argument("--blocks", type=int, default=None, help="planning horizon in action blocks of 3 steps instead "
                    "of the mode's 5 (a longer look ahead than the models were trained for; use another --out)")
    ap.add_argument("--start", choices=("scene", "near"), default="scene", help="where the gripper starts: "
                    f"where the scene put it (the benchmark), or 'near' object 0 ({NEAR}; easier, "
                    "tells finding the object from grasping it; use another --out)")
    ap.add_argument("--run-reflex", action="store_true", help="the robot keeps the grasp reflex in the planned "
                    "episodes too (closes below the collector's height whatever the plan says; the rollouts apply "
                    "the same rule, so the model only sees actions of the kind its data has; use another --out)")
    ap.add_argument("--gifs", default=None, help="folder for a GIF of each row's first task (both views)")
    ap.add_argument("--compile", action="store_true", help="torch.compile the video model's core (faster after "
                    "a minute's compile per worker; equal to eager within 1e-5; cached apart)")
    ap.add_argument("--rows", default=None, help=f"comma-separated subset of the planners' rows ({', '.join(ROWS)}; "
                    "default all), e.g. a new reflex model's rows with their own --out; the scripted ceiling "
                    "always runs")
    args = ap.parse_args()
    wanted = set(args.rows.split(",")) if args.rows else set(ROWS)
    if unknown := wanted - set(ROWS):
        ap.error(f"unknown rows {', '.join(sorted(unknown))}: choose from {', '.join(ROWS)}")
    if "no_reflex" in wanted and args.no_reflex is None:
        ap.error("the no_reflex row needs --no-reflex (or leave it out with --rows)")
    base, n_relocate, n_lift = MODES[args.mode]
    base = replace(base, seed=args.seed, plans=args.plans, compile=args.compile, precision=args.precision,
                   cost=args.cost, blocks=args.blocks or base.blocks, run_reflex=args.run_reflex)
    models = {"reflex": args.reflex, "no_reflex": args.no_reflex}
    counts = {"relocate": n_relocate, "lift": n_lift}
    rows = [(kind, name) for kind, names in SECTIONS.items() for name in names if name in wanted]
    suite = {kind: kind if args.start == "scene" else f"{kind}_near" for kind in SECTIONS}  # section -> tasks
    jobs = [suite_jobs(suite[kind], models[ROWS[name][0]], min(counts[kind], args.tasks or 10**9),
                       replace(base, planner=ROWS[name][1], tracker=ROWS[name][2]), args.seed,
                       gif=args.gifs is not None) for kind, name in rows]
    cache = Path(args.cache or f"runs/cache/{Path(args.out).name}.jobs.jsonl")
    start = time.perf_counter()
    results = run_jobs([j for row in jobs for j in row], args.device, args.workers, args.ray_address, cache=cache)
    res = {"mode": args.mode, "seed": args.seed, "start": args.start, "wall_s": round(time.perf_counter() - start, 1),
           "workers": args.workers, "settings": asdict(base), "cache": str(cache),
           "grasp_episode_fraction": grasp_fraction(args.reflex),
           "grasp_episode_fraction_no_reflex": grasp_fraction(args.no_reflex) if args.no_reflex else None,
           "models": models, "model_horizons": {k: trained_horizon(v) for k, v in models.items() if v}}
    k = 0
    for (kind, name), row in zip(rows, jobs, strict=True):
        part, k = results[k:k + len(row)], k + len(row)
        if args.gifs:
            write_gif(Path(args.gifs) / f"{kind}_{name}.gif", part[0].frames, fps=4)
        sec = res.setdefault(kind, {"n": len(row), "plans": base.plans or SUITE_PLANS[kind], "rows": {}})
        sec["rows"][name] = summarize(kind, part)
    for kind in (k for k in SECTIONS if k in res):
        sec = res[kind]
        part = scripted(suite[kind], sec["n"], args.seed, sec["plans"] * base.repeat, args.gifs is not None)
        if args.gifs:
            big = part[0].frames.repeat(4, axis=1).repeat(4, axis=2)  # the 64x64 camera images, 4x
            write_gif(Path(args.gifs) / f"{kind}_{UPPER_BOUND}.gif", big, fps=8)
        sec["rows"][UPPER_BOUND] = summarize(kind, part)
    write_report(args.out, stamp(res), markdown(res))


if __name__ == "__main__":
    main()
