"""Video model speed on this machine, side by side in one run: training steps/s of today's path
(eager fp32, 1 thread, NCHW) against the new default (the `--preset`'s execution settings:
precision auto = bf16 only where the CPU has it natively, every core, channels-last) and the paths
between them, torch.compile of the training step included; and one MPC step of the paper's CEM
(200 samples, 10 elites, 3 iterations, 5 blocks x 3 steps) through today's path vs the new ones.

    .venv/bin/python benchmarks/speed/video_speed.py --model assets/demo/sna-angled \
        --data runs/data/angled-2l-contact-200.zarr

Training: each path's steady-state rate (`training_speed`) on the checkpoint's own training config
through the shared trainer, the median of `--rounds` alternating rounds. CEM: on each of `--states`
paper-distance pushing configurations, a warm-up call of every path, then `--cem-rounds` interleaved
timed calls of each (the fastest kept), same planner seed for every path; `plan_agreement`
is the mean relative difference between the fp32 reference cost of the plan a path chose and that of
today's path's plan (0: the same quality). Writes results/video_speed.{json,md}; the machine's CPU
model and flags are in `machine`.
"""

from __future__ import annotations

import argparse
import inspect
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from vismpc.config import from_dict, override
from vismpc.device import cpu_has_native_bf16, resolve_precision
from vismpc.envs.visual_tasks import make_benchmark_env, sample_pushing_task
from vismpc.envs.wrappers import ResetToState
from vismpc.evaluate.report import write_report
from vismpc.evaluate.video_push import suite_seed
from vismpc.methods.video.model import VideoRecipe, load_video_model
from vismpc.methods.video.world import VideoWorldModel
from vismpc.mpc import PlanSettings, pixel_controller
from vismpc.train import TrainConfig, train

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import machine, stamp  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
NEW_CHANNELS_LAST = inspect.signature(VideoWorldModel).parameters["channels_last"].default
PATHS = {  # name -> (precision, threads, channels_last, torch.compile of the model's core)
    "today_fp32_1thread": ("fp32", 1, False, False),
    "auto_1thread_cl": ("auto", 1, True, False),
    "new_auto_2threads_cl": ("auto", 2, NEW_CHANNELS_LAST, False),  # VideoWorldModel's defaults, every core
    "fp32_2threads_cl": ("fp32", 2, True, False),
    "bf16_2threads_cl": ("bf16", 2, True, False),
    "compiled_fp32_1thread": ("fp32", 1, False, True),   # the warm-up plan pays the compile
    "compiled_auto_2threads": ("auto", 2, False, True),
}


# training paths: name -> TrainConfig changes (precision, threads, memory format, torch.compile of the step)
TRAIN_PATHS = {
    "today_fp32_1thread": {"precision": "fp32", "threads": 1, "channels_last": False, "compile": False},
    "auto_1thread": {"precision": "auto", "threads": 1, "channels_last": False, "compile": False},
    "auto_1thread_cl": {"precision": "auto", "threads": 1, "channels_last": True, "compile": False},
    "fp32_all_threads": {"precision": "fp32", "threads": 0, "channels_last": False, "compile": False},
    "auto_all_threads": {"precision": "auto", "threads": 0, "channels_last": False, "compile": False},
    "auto_all_threads_cl": {"precision": "auto", "threads": 0, "channels_last": True, "compile": False},
    "compiled_auto_all_threads": {"precision": "auto", "threads": 0, "channels_last": False, "compile": True},
}
EXECUTION = ("precision", "threads", "channels_last", "compile")
DEFAULT_THREADS = torch.get_num_threads()  # what train.threads = 0 leaves in a fresh process (before main sets 1)


def training_speed(model_path: str, data: str, steps: int, rounds: int, preset: str) -> dict:
    """Steady-state training steps/s of each path (`TRAIN_PATHS`, plus `new_default`: the execution
    settings of `preset`) on the checkpoint's training config (batch, horizon, lr), the median of
    `rounds` alternating rounds (a difference of two timed runs on a shared VM is noisy both ways, so
    not the best round). Each measure is two fresh runs of `steps` and `3 x steps` steps through the
    shared trainer: the rate is their step difference over their time difference, so a compile's
    warm-up and the final evaluation (the same in both) cancel."""
    from vismpc.methods.video.model import PRESETS

    model = load_video_model(model_path)
    cfg = from_dict(TrainConfig, model.meta["training"]["config"], "training config")
    default = {k: getattr(PRESETS.make(preset).train, k) for k in EXECUTION}
    paths = {name: {**changes, "threads": changes["threads"] or DEFAULT_THREADS}  # 0: a fresh process's threads
             for name, changes in {**TRAIN_PATHS, "new_default": default}.items()}
    recipe = VideoRecipe(data, replace(model.config, eval_windows=4, foresight_windows=0))

    def seconds(n: int, changes: dict) -> float:
        run = override(cfg, {"steps": n, "epochs": 0, "eval_every": n, "checkpoint_every": n, "device": "cpu",
                             "max_time_s": None, "log_every": 10_000, **changes})
        with tempfile.TemporaryDirectory() as tmp:
            return train(recipe, tmp, run, progress=False).meta["training"]["train_time_s"]

    rates: dict[str, list[float]] = {name: [] for name in paths}
    names = list(paths)
    for r in range(rounds):
        for name in (names if r % 2 == 0 else names[::-1]):
            threads = torch.get_num_threads()
            rate = 2 * steps / max(seconds(3 * steps, paths[name]) - seconds(steps, paths[name]), 1e-9)
            torch.set_num_threads(threads)
            rates[name].append(rate)
            print(f"train round {r + 1} {name}: {rate:.3f} steps/s", flush=True)
    best = {name: float(np.median(v)) for name, v in rates.items()}
    out = {"train_batch": cfg.batch_size, "train_horizon": model.config.horizon, "train_steps_measured": steps,
           "train_paths": paths, "train_default_preset": preset, "train_rounds": rounds,
           "train_steps_per_s_rounds": {k: [round(x, 4) for x in v] for k, v in rates.items()},
           **{f"train_steps_per_s_{k}": round(v, 4) for k, v in best.items()}}
    out["train_speedup"] = round(best["new_default"] / best["today_fp32_1thread"], 3)
    out["train_compile_speedup"] = round(best["compiled_auto_all_threads"] / best["auto_all_threads"], 3)
    out["train_channels_last_speedup"] = round(best["auto_all_threads_cl"] / best["auto_all_threads"], 3)
    return out


def cem_step(model_path: str, states: int, settings: PlanSettings, rounds: int = 2) -> dict:
    """Time of one planning call per path (per state the fastest of `rounds` interleaved rounds, after
    one warm-up call of every path; then the mean over states) and the fp32 reference cost of each
    path's chosen plan."""
    env = make_benchmark_env()
    times: dict[str, list[float]] = {k: [] for k in PATHS}
    costs: dict[str, list[float]] = {k: [] for k in PATHS}
    reference = VideoWorldModel(load_video_model(model_path), repeat=settings.repeat, precision="fp32")
    for i in range(states):
        task = sample_pushing_task(env, suite_seed(0, i))
        obs, _ = ResetToState(env).reset(options={"state": task.state})
        reference.set_designated(task.designated)
        ref_state = reference.observe([obs])  # the fp32 model every path's chosen plan is scored with
        controllers = {}
        for name, (precision, threads, channels_last, compiled) in PATHS.items():
            torch.set_num_threads(threads)
            world = VideoWorldModel(load_video_model(model_path), repeat=settings.repeat, precision=precision,
                                    channels_last=channels_last, compile=compiled)
            controller = pixel_controller(world, replace(settings, precision=precision), task.weights,
                                         _spec(env))
            world.set_designated(task.designated)
            controller.observe(obs)
            controller.plan(world.to_model(task.goals))  # warm-up (oneDNN primitives, a compile)
            controllers[name] = (controller, world.to_model(task.goals))
        seconds: dict[str, list[float]] = {k: [] for k in PATHS}
        for r in range(rounds):
            for name in (list(PATHS) if r % 2 == 0 else list(PATHS)[::-1]):
                controller, goal = controllers[name]
                torch.set_num_threads(PATHS[name][1])
                controller.reset()  # every path plans with the same RNG state
                controller.observe(obs)
                start = time.perf_counter()
                record, state = controller.plan(goal)
                seconds[name].append(time.perf_counter() - start)
                torch.set_num_threads(1)
                if r == 0:
                    costs[name].append(float(controller.cost(reference.rollout(ref_state, record.plan[None]), goal)[0]))
                print(f"state {i} round {r + 1} {name}: {seconds[name][-1]:.2f} s, reference cost "
                      f"{costs[name][-1]:.2f}", flush=True)
        for name in PATHS:
            times[name].append(min(seconds[name]))
    env.close()
    base = np.array(costs["today_fp32_1thread"])
    out = {"cem_states": states, "cem_rounds": rounds,
           "cem_setting": {"population": settings.population, "elites": settings.elites,
                           "iterations": settings.iterations, "blocks": settings.blocks, "repeat": settings.repeat}}
    for name in PATHS:
        out[f"cem_step_s_{name}"] = round(float(np.mean(times[name])), 3)
        out[f"plan_agreement_{name}"] = round(float(np.mean(np.abs(np.array(costs[name]) - base) / np.abs(base))), 4)
    out["cem_step_s"] = out["cem_step_s_new_auto_2threads_cl"]
    out["cem_step_speedup"] = round(out["cem_step_s_today_fp32_1thread"] / out["cem_step_s"], 3)
    out["plan_agreement"] = out["plan_agreement_new_auto_2threads_cl"]
    out["cem_step_speedup_compiled"] = round(out["cem_step_s_today_fp32_1thread"]
                                             / out["cem_step_s_compiled_auto_2threads"], 3)
    return out


def _spec(env):
    from vismpc.actions import ActionSpec

    return ActionSpec.from_space(env.action_space)


def markdown(res: dict) -> str:
    lines = ["# Video model speed (side by side in one run)", "",
             f"{res['machine']['cpu']}, {res['machine']['cores']} cores, flags {' '.join(res['machine']['flags'])}, "
             f"torch {res['machine']['torch']}; native bf16: {res['native_bf16']} "
             f"(so `auto` means {res['auto_precision']}). "
             f"Model: `{res['model']}` ({res['model_config']}). Command: `{res['command']}`. Training: the median "
             f"of {res.get('train_rounds', '?')} rounds; CEM: per state the fastest of {res.get('cem_rounds', 1)} "
             f"interleaved calls, the mean over {res['cem_states']} states (times on a shared 2-core VM vary by "
             f"tens of percent from minute to minute).", "",
             "| measure | value | goal |", "|---|---|---|"]
    for name, changes in res["train_paths"].items():
        how = ", ".join(f"{k} {v}" for k, v in changes.items())
        lines.append(f"| training steps/s, {name} ({how}; batch {res['train_batch']}, horizon {res['train_horizon']}) "
                     f"| {res[f'train_steps_per_s_{name}']} | |")
    lines += [f"| `train_speedup` (new_default = the `{res['train_default_preset']}` preset's execution, vs "
              f"today_fp32_1thread) | {res['train_speedup']}x | >= 2 |",
              f"| `train_compile_speedup`: torch.compile of the training step (compiled vs eager, both auto, all "
              f"threads) | {res['train_compile_speedup']}x | |",
              f"| `train_channels_last_speedup` (channels-last vs NCHW, both auto, all threads) "
              f"| {res['train_channels_last_speedup']}x | |"]
    for name in PATHS:
        lines.append(f"| CEM step, {name} (s) | {res[f'cem_step_s_{name}']} | |")
    lines += [f"| `cem_step_speedup` (today / new) | {res['cem_step_speedup']}x | >= 3 |",
              f"| `cem_step_speedup_compiled` (today / compiled_auto_2threads, the benchmarks' `--compile`) "
              f"| {res['cem_step_speedup_compiled']}x | |",
              f"| `plan_agreement` (new vs today, relative cost) | {res['plan_agreement']} | <= 0.01 |",
              f"| plan agreement, forced bf16 | {res['plan_agreement_bf16_2threads_cl']} | |", ""]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="the benchmark's video checkpoint")
    p.add_argument("--data", required=True, help="its training dataset (for the training-speed runs)")
    p.add_argument("--train-steps", type=int, default=8, help="each training measure runs this many and 3x as "
                   "many steps (their difference is timed)")
    p.add_argument("--preset", default="cpu", help="the video preset whose execution settings are `new_default`")
    p.add_argument("--rounds", type=int, default=3, help="training: alternating rounds, the median kept")
    p.add_argument("--states", type=int, default=3, help="CEM: pushing configurations planned from")
    p.add_argument("--cem-rounds", type=int, default=2, help="CEM: interleaved timed calls per state and path, "
                   "the fastest kept")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "video_speed")
    a = p.parse_args()
    start = time.perf_counter()
    torch.set_num_threads(1)
    model = load_video_model(a.model)
    c = model.config
    res = {"machine": machine(),
           "native_bf16": cpu_has_native_bf16(), "auto_precision": resolve_precision("auto", "cpu"),
           "model": a.model, "model_config": f"{c.model} {c.height}x{c.width} channels {list(c.channels)}",
           "command": "benchmarks/speed/video_speed.py "
                      + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items() if k != "out")}
    res.update(training_speed(a.model, a.data, a.train_steps, a.rounds, a.preset))
    res.update(cem_step(a.model, a.states, PlanSettings(), a.cem_rounds))
    res["wall_s"] = round(time.perf_counter() - start, 1)
    res = stamp(res)
    write_report(a.out, res, markdown(res))


if __name__ == "__main__":
    main()
