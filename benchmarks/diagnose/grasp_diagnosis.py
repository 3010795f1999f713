"""Why the gripper planner does not grasp: the model's cost of a plan that does, beside the plan CEM finds.

For each gripper task (default `relocate_near`: the gripper 2-4 cm beside object 0, an easier start
than the benchmark's), from the task's first observation, three action sequences as long as one
plan (blocks x repeat real steps, 15 by default):
  zero      the gripper held still, open (the cost of doing nothing)
  scripted  the first actions of the scripted pick-and-place (`ScriptedPickPlace`, from the
            simulator's true state, one action a step): a plan that grasps the object and starts
            carrying it, i.e. one the planner should prefer
  cem       the first plan of the benchmark's CEM (quick or full settings), each action held `repeat` steps
Each is scored twice: by the video model (the planner's expected-distance cost, eq. 5, both views,
equal weights) and by the simulator (the sequence executed open loop from the same state: where
object 0's pixels end up, whether it moved 1 cm, whether it was lifted while held).

`--from-step K` is the drop test: the scripted pick-and-place runs K steps first (on `lift_near`,
K=12 has the object held above the table), the controller sees those K+1 observations as its
context and the task restarts there (designated pixels where the object now is), and a fourth
sequence joins: `scripted_open`, the scripted continuation with the gripper opened (the close
command at its open value). Where the simulator drops the object under `scripted_open` but the
model costs the two alike, the model does not foresee the drop, and a planner whose cost cannot
tell an open gripper from a closed one lets the object fall (the lift failure of
`results/grasp_relocate_near_final_runreflex.md`).

Reading it: where the model gives `scripted` a lower cost than `cem`, CEM missed a plan the model
already prefers (search); where the model scores `scripted` no better than `zero` although the
simulator says it brings the object nearer the goal, the model does not foresee the grasp (model).

    python benchmarks/diagnose/grasp_diagnosis.py --model assets/benchmark/sna-grasp --suite relocate_near
    python benchmarks/diagnose/grasp_diagnosis.py --model assets/benchmark/sna-grasp-h20 --suite lift_near \
        --from-step 12 --cost expected_final --tasks 10 --out experiments/2026-12-20-grasp-drop-test/grasp_drop_test
Writes results/grasp_diagnosis.{json,md} (one process; a few seconds a task in quick mode; the committed
records: experiments/2026-12-18-grasp-diagnosis/, experiments/2026-12-20-grasp-drop-test/).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from vismpc.actions import ActionSpec
from vismpc.envs import make_env
from vismpc.envs.grasp_tasks import GRASP_SAMPLERS, scripted_episode, scripted_midway
from vismpc.envs.wrappers import ResetToState
from vismpc.evaluate.report import write_report
from vismpc.evaluate.video_push import SCENES, add_cost_option, add_precision_option, sampler, suite_seed
from vismpc.metrics import mean_std
from vismpc.mpc import QUICK, PlanSettings, load_world, pixel_controller
from vismpc.nn.warp import expected_position

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

MODES = {"quick": QUICK, "full": PlanSettings()}
SEQUENCES = ("zero", "scripted", "cem")
DROP_SEQUENCES = ("zero", "scripted", "scripted_open", "cem")  # --from-step
MOVED_M = 0.01  # the object moved: its centre 1 cm from where it started (in 3-D: a lift counts)


def scripted_actions(env, task, steps: int) -> np.ndarray:
    """The scripted pick-and-place's first `steps` actions `[steps,A]` from `task.state` (executed to get them)."""
    return np.stack(scripted_episode(env, task, steps)[0])


def opened(actions: np.ndarray, spec: ActionSpec) -> np.ndarray:
    """`actions [T,A]` with every discrete (close) command at its first value, open."""
    out = actions.copy()
    for i in spec.discrete_index:
        out[:, i] = spec.dims[i].values[0]
    return out


def simulate(env, task, actions: np.ndarray) -> dict:
    """`actions [T,A]` open loop from `task.state`: object 0's final pixel distance to the goal (px,
    mean over views), whether its centre moved 1 cm (3-D), whether it was lifted while held at any
    step and whether it still is at the end."""
    _, info = ResetToState(env).reset(options={"state": task.state})
    start = env.object_poses()[task.objects[0], :3].copy()
    lifted = False
    for a in actions:
        _, _, _, _, info = env.step(a)
        lifted |= bool(env.object_lifted()[task.objects[0]])
    moved = float(np.linalg.norm(env.object_poses()[task.objects[0], :3] - start))
    final_px = np.linalg.norm(task.tracked_pixels(env, info["object_points"]) - task.goals, axis=1)
    held = bool(env.object_lifted()[task.objects[0]])
    return {"final_px": float(final_px.mean()), "moved": moved >= MOVED_M, "lifted": lifted, "held_at_end": held}


def diagnose(env, world, settings: PlanSettings, task, from_step: int = 0) -> dict:
    """The sequences of one task (three, or four with `from_step`), each with its model cost and its
    simulated outcome."""
    steps = settings.blocks * settings.repeat
    spec = ActionSpec.from_space(env.action_space)
    controller = pixel_controller(world, settings, task.weights, spec, world.device)
    if from_step:
        task, history, scripted = scripted_midway(env, task, from_step, steps)
    else:
        obs, _ = ResetToState(env).reset(options={"state": task.state})
        history, scripted = [obs], scripted_actions(env, task, steps)
    world.set_designated(task.designated)
    goals = world.to_model(task.goals).to(world.device)
    for obs in history:
        controller.observe(obs)
    record, state = controller.plan(goals)
    cem = record.plan.numpy().repeat(settings.repeat, axis=0)  # [H,A] blocks -> [steps,A] real steps
    zero = np.zeros_like(cem)
    seqs = {"zero": zero, "scripted": scripted, "cem": cem}
    if from_step:
        seqs["scripted_open"] = opened(scripted, spec)
    names = DROP_SEQUENCES if from_step else SEQUENCES
    repeat, world.repeat = world.repeat, 1  # score real-step sequences: each action held one step
    try:
        batch = torch.as_tensor(np.stack([seqs[k] for k in names]), dtype=torch.float32)
        pred = world.rollout(state, batch)
    finally:
        world.repeat = repeat
    costs = controller.cost(pred, goals).float().cpu().numpy()
    final = world.to_obs(expected_position(pred.pixel_dists[:, -1].float()))  # [3,V*P,2] the model's last step
    final_px = np.linalg.norm(final.numpy() - task.goals[None], axis=-1).mean(1)
    out = {k: {"model_cost": float(c), "model_final_px": float(f), **simulate(env, task, seqs[k])}
           for k, c, f in zip(names, costs, final_px, strict=True)}
    return out | {"cem_planned_cost": record.predicted_cost}


def summarize(tasks: list[dict]) -> dict:
    names = [k for k in DROP_SEQUENCES if k in tasks[0]]
    share_of = lambda k, field: round(float(np.mean([t[k][field] for t in tasks])), 3)  # noqa: E731
    out = {k: {"model_cost": mean_std([t[k]["model_cost"] for t in tasks]),
               "model_final_px": mean_std([t[k]["model_final_px"] for t in tasks]),
               "final_px": mean_std([t[k]["final_px"] for t in tasks]),
               "moved": share_of(k, "moved"), "lifted": share_of(k, "lifted"),
               "held_at_end": share_of(k, "held_at_end")} for k in names}
    share = lambda field, a, b: round(float(np.mean([t[a][field] < t[b][field] for t in tasks])), 3)  # noqa: E731
    out["model_prefers_scripted_to_cem"] = share("model_cost", "scripted", "cem")
    out["model_prefers_scripted_to_zero"] = share("model_cost", "scripted", "zero")
    out["sim_scripted_nearer_than_zero"] = share("final_px", "scripted", "zero")
    out["sim_cem_nearer_than_zero"] = share("final_px", "cem", "zero")
    if "scripted_open" in names:
        out["model_prefers_scripted_to_open"] = share("model_cost", "scripted", "scripted_open")
        out["sim_scripted_nearer_than_open"] = share("final_px", "scripted", "scripted_open")
        gap = lambda field: mean_std([t["scripted_open"][field] - t["scripted"][field] for t in tasks])  # noqa: E731
        out["open_minus_scripted"] = {"model_cost": gap("model_cost"), "final_px": gap("final_px")}
    return out


def markdown(res: dict) -> str:
    fmt = lambda ms: f"{ms[0]:.1f} ± {ms[1]:.1f}"  # noqa: E731
    px = lambda ms: f"{ms[0]:.2f} ± {ms[1]:.2f}"  # noqa: E731
    s, sm = res["settings"], res["summary"]
    start = (f" after {res['from_step']} scripted steps (the drop test)" if res.get("from_step") else "")
    lines = [f"# Gripper planner diagnosis: {res['suite']}, {res['n']} tasks{start} ({res['mode']} CEM, seed "
             f"{res['seed']}, {res['wall_s']:.0f} s)", "",
             f"Model {res['model']}; CEM {s['population']} samples x {s['iterations']} iterations, "
             f"{s['blocks']} blocks x {s['repeat']} steps, {s['precision']} rollouts. One plan's worth "
             f"({s['blocks'] * s['repeat']} real steps) of each sequence from the task's "
             f"{'observation after the scripted steps' if res.get('from_step') else 'first observation'}; "
             f"model cost = the planner's {s['cost']} pixel cost (both views; lower is better); the "
             "simulator's figures from executing the sequence open loop.", "",
             "| sequence | model cost | model: final px to goal | sim: final px to goal | sim: object moved 1 cm "
             "| sim: lifted while held | sim: held at the end |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for k in [k for k in DROP_SEQUENCES if k in sm]:
        r = sm[k]
        lines.append(f"| {k} | {fmt(r['model_cost'])} | {px(r['model_final_px'])} | {px(r['final_px'])} | "
                     f"{r['moved']:.2f} | {r['lifted']:.2f} | {r['held_at_end']:.2f} |")
    lines += ["", f"- The model gives the scripted grasp a lower cost than CEM's plan in "
              f"**{sm['model_prefers_scripted_to_cem']:.2f}** of the tasks (search failures), and lower than "
              f"holding still in **{sm['model_prefers_scripted_to_zero']:.2f}**; in the simulator the scripted "
              f"sequence ends nearer the goal than holding still in {sm['sim_scripted_nearer_than_zero']:.2f}, "
              f"CEM's plan in {sm['sim_cem_nearer_than_zero']:.2f}.", ""]
    if "scripted_open" in sm:
        gap = sm["open_minus_scripted"]
        lines += [f"- Drop test: the model gives holding on (`scripted`) a lower cost than letting go "
                  f"(`scripted_open`) in **{sm['model_prefers_scripted_to_open']:.2f}** of the tasks (cost gap, "
                  f"open minus held: {fmt(gap['model_cost'])}); in the simulator holding on ends nearer the goal "
                  f"in {sm['sim_scripted_nearer_than_open']:.2f} (gap {px(gap['final_px'])} px).", ""]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="two-view video model of the grasp scene (e.g. "
                    "assets/benchmark/sna-grasp)")
    ap.add_argument("--suite", choices=list(GRASP_SAMPLERS), default="relocate_near")
    ap.add_argument("--tasks", type=int, default=20)
    ap.add_argument("--mode", choices=list(MODES), default="quick", help="the CEM's settings (the benchmark's)")
    ap.add_argument("--blocks", type=int, default=None, help="plan length in blocks instead of the mode's 5")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--from-step", type=int, default=0, metavar="K", help="the drop test: run the scripted "
                    "pick-and-place K steps first and add its continuation with the gripper opened (0: off)")
    ap.add_argument("--device", default="cpu")
    add_precision_option(ap)
    add_cost_option(ap)
    ap.add_argument("--out", default="results/grasp_diagnosis")
    args = ap.parse_args()
    if args.tasks < 1:
        ap.error("--tasks must be at least 1")
    if args.from_step < 0:
        ap.error("--from-step must be 0 or more")
    settings = replace(MODES[args.mode], seed=args.seed, precision=args.precision, cost=args.cost,
                       blocks=args.blocks or MODES[args.mode].blocks)
    env = make_env(SCENES[args.suite])
    world = load_world(args.model, settings, args.device)
    torch.manual_seed(settings.seed)
    start = time.perf_counter()
    tasks = [diagnose(env, world, settings, sampler(args.suite)(env, suite_seed(args.seed, i)), args.from_step)
             for i in tqdm(range(args.tasks), desc="tasks")]
    env.close()
    res = {"suite": args.suite, "n": args.tasks, "mode": args.mode, "seed": args.seed, "model": args.model,
           "from_step": args.from_step,
           "settings": asdict(settings) | {"precision": world.precision},
           "wall_s": round(time.perf_counter() - start, 1), "summary": summarize(tasks), "tasks": tasks}
    write_report(args.out, stamp(res), markdown(res))


if __name__ == "__main__":
    main()
