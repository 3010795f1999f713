"""Video model speed on this machine, side by side in one run: training steps/s in fp32 vs bf16
autocast, and one MPC step of the paper's CEM (200 samples, 10 elites, 3 iterations, 5 blocks x 3
steps) through today's path (fp32, 1 thread, NCHW) vs the new path (precision auto, 2 threads,
channels-last), plus forced bf16 for reference.

    .venv/bin/python benchmarks/speed/video_speed.py --model runs/video/sna --data runs/data/angled-2l-contact-3k.zarr

Training: `--train-steps` optimiser steps of the checkpoint's own training config through the shared
trainer (its time includes one small evaluation), best of `--rounds` alternating rounds. CEM: one
planning call on each of `--states` paper-distance pushing configurations, same planner seed for every
path; `plan_agreement` is the mean relative difference between the fp32 reference cost of the plan a
path chose and that of today's path's plan (0: the same quality). Writes results/video_speed.{json,md}.
"""

from __future__ import annotations

import argparse
import os
import platform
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
from provenance import stamp  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PATHS = {  # name -> (precision, threads, channels_last, torch.compile of the model's core)
    "today_fp32_1thread": ("fp32", 1, False, False),
    "auto_1thread_cl": ("auto", 1, True, False),
    "new_auto_2threads_cl": ("auto", 2, True, False),
    "bf16_2threads_cl": ("bf16", 2, True, False),
    "compiled_fp32_1thread": ("fp32", 1, False, True),   # the warm-up plan pays the compile
    "compiled_auto_2threads": ("auto", 2, False, True),
}


def training_speed(model_path: str, data: str, steps: int, rounds: int) -> dict:
    """Best steps/s per precision of the checkpoint's training config (its batch, horizon, threads)."""
    model = load_video_model(model_path)
    cfg = from_dict(TrainConfig, model.meta["training"]["config"], "training config")
    recipe = VideoRecipe(data, replace(model.config, eval_windows=4, foresight_windows=0))
    best: dict[str, float] = {}
    variants = [("fp32", cfg.threads), ("bf16", cfg.threads), ("fp32", 2)]  # (precision, threads)
    for r in range(rounds):
        for precision, threads in (variants if r % 2 == 0 else variants[::-1]):
            run = override(cfg, {"steps": steps, "epochs": 0, "precision": precision, "eval_every": steps,
                                 "checkpoint_every": steps, "device": "cpu", "max_time_s": None, "log_every": 10_000,
                                 "threads": threads})
            with tempfile.TemporaryDirectory() as tmp:
                meta = train(recipe, tmp, run, progress=False).meta
            rate = steps / meta["training"]["train_time_s"]
            key = f"{precision}_{threads}"
            best[key] = max(best.get(key, 0.0), rate)
            print(f"train round {r + 1} {precision} {threads} thread(s): {rate:.3f} steps/s", flush=True)
    one = cfg.threads
    return {"train_threads": one, "train_batch": cfg.batch_size, "train_horizon": model.config.horizon,
            "train_fp32_steps_per_s": round(best[f"fp32_{one}"], 4),
            "train_bf16_steps_per_s": round(best[f"bf16_{one}"], 4),
            "train_bf16_speedup": round(best[f"bf16_{one}"] / best[f"fp32_{one}"], 3),
            "train_fp32_2threads_steps_per_s": round(best["fp32_2"], 4)}


def cem_step(model_path: str, states: int, settings: PlanSettings) -> dict:
    """Time of one planning call per path and the fp32 reference cost of each path's chosen plan."""
    env = make_benchmark_env()
    times: dict[str, list[float]] = {k: [] for k in PATHS}
    costs: dict[str, list[float]] = {k: [] for k in PATHS}
    reference = VideoWorldModel(load_video_model(model_path), repeat=settings.repeat, precision="fp32")
    for i in range(states):
        task = sample_pushing_task(env, suite_seed(0, i))
        obs, _ = ResetToState(env).reset(options={"state": task.state})
        reference.set_designated(task.designated)
        ref_state = reference.observe([obs])  # the fp32 model every path's chosen plan is scored with
        for name, (precision, threads, channels_last, compiled) in PATHS.items():
            torch.set_num_threads(threads)
            world = VideoWorldModel(load_video_model(model_path), repeat=settings.repeat, precision=precision,
                                    channels_last=channels_last, compile=compiled)
            controller = pixel_controller(world, replace(settings, precision=precision), task.weights,
                                         _spec(env))
            world.set_designated(task.designated)
            goal = world.to_model(task.goals)
            controller.observe(obs)
            controller.plan(goal)  # warm-up (oneDNN primitives); every path then plans with the same RNG state
            controller.reset()
            controller.observe(obs)
            start = time.perf_counter()
            record, state = controller.plan(goal)
            times[name].append(time.perf_counter() - start)
            torch.set_num_threads(1)
            costs[name].append(float(controller.cost(reference.rollout(ref_state, record.plan[None]), goal)[0]))
            print(f"state {i} {name}: {times[name][-1]:.2f} s, reference cost {costs[name][-1]:.2f}", flush=True)
    env.close()
    base = np.array(costs["today_fp32_1thread"])
    out = {"cem_states": states, "cem_setting": {"population": settings.population, "elites": settings.elites,
                                                 "iterations": settings.iterations, "blocks": settings.blocks,
                                                 "repeat": settings.repeat}}
    for name in PATHS:
        out[f"cem_step_s_{name}"] = round(float(np.mean(times[name])), 3)
        out[f"plan_agreement_{name}"] = round(float(np.mean(np.abs(np.array(costs[name]) - base) / np.abs(base))), 4)
    out["cem_step_s"] = out["cem_step_s_new_auto_2threads_cl"]
    out["cem_step_speedup"] = round(out["cem_step_s_today_fp32_1thread"] / out["cem_step_s"], 3)
    out["plan_agreement"] = out["plan_agreement_new_auto_2threads_cl"]
    return out


def _spec(env):
    from vismpc.actions import ActionSpec

    return ActionSpec.from_space(env.action_space)


def markdown(res: dict) -> str:
    lines = ["# Video model speed (side by side in one run)", "",
             f"{res['machine']}; native bf16: {res['native_bf16']} (so `auto` means {res['auto_precision']}). "
             f"Model: `{res['model']}` ({res['model_config']}). Command: `{res['command']}`.", "",
             "| measure | value | goal |", "|---|---|---|",
             f"| training fp32 steps/s ({res['train_threads']} thread, batch {res['train_batch']}, horizon "
             f"{res['train_horizon']}) | {res['train_fp32_steps_per_s']} | |",
             f"| training bf16 steps/s | {res['train_bf16_steps_per_s']} | |",
             f"| `train_bf16_speedup` | {res['train_bf16_speedup']}x | >= 2 |",
             f"| training fp32 steps/s, one process with 2 threads | {res['train_fp32_2threads_steps_per_s']} "
             "| vs 2 x the 1-thread rate for two processes |"]
    for name in PATHS:
        lines.append(f"| CEM step, {name} (s) | {res[f'cem_step_s_{name}']} | |")
    lines += [f"| `cem_step_speedup` (today / new) | {res['cem_step_speedup']}x | >= 3 |",
              f"| `plan_agreement` (new vs today, relative cost) | {res['plan_agreement']} | <= 0.01 |",
              f"| plan agreement, forced bf16 | {res['plan_agreement_bf16_2threads_cl']} | |", ""]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="the benchmark's video checkpoint")
    p.add_argument("--data", required=True, help="its training dataset (for the training-speed runs)")
    p.add_argument("--train-steps", type=int, default=8)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--states", type=int, default=3)
    p.add_argument("--out", type=Path, default=ROOT / "results" / "video_speed")
    a = p.parse_args()
    start = time.perf_counter()
    torch.set_num_threads(1)
    model = load_video_model(a.model)
    c = model.config
    res = {"machine": f"{platform.machine()} CPU, {os.cpu_count()} cores, torch {torch.__version__}",
           "native_bf16": cpu_has_native_bf16(), "auto_precision": resolve_precision("auto", "cpu"),
           "model": a.model, "model_config": f"{c.model} {c.height}x{c.width} channels {list(c.channels)}",
           "command": "benchmarks/speed/video_speed.py "
                      + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items() if k != "out")}
    res.update(training_speed(a.model, a.data, a.train_steps, a.rounds))
    res.update(cem_step(a.model, a.states, PlanSettings()))
    res["wall_s"] = round(time.perf_counter() - start, 1)
    write_report(a.out, stamp(res), markdown(res))


if __name__ == "__main__":
    main()
