"""Training speed of the shared trainer in fp32 and in bf16 autocast, side by side in one run.

For each training (the video model's `cpu` preset, the descriptors' `small` preset, the dynamics'
`cpu` preset on GT-3D points) and each precision, trains `--steps` optimiser steps through
`vismpc.train.train` on a small dataset this script collects (cached under `runs/bench`), in
alternating order over `--rounds` rounds, and reports the best steps/s of each and their ratio.
Times are the trainer's own (`training.train_time_s`: the steps, one evaluation at the end and the
checkpoint write). One intra-op thread per run unless `--threads`.

    .venv/bin/python benchmarks/speed/train_speed.py            # -> results/train_speed.{json,md}
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

from vismpc.config import override
from vismpc.data.collect import collect
from vismpc.data.store import EpisodeStore
from vismpc.train import train

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def datasets(folder: Path) -> dict[str, Path]:
    """Small datasets for the three trainings (collected once)."""
    video = collect("angled", folder / "video.zarr", 40, 30, workers=2, seed=1, progress=False,
                    env_overrides={"objects": "l-shape", "n_objects": 2, "depth": False})
    push = collect("top-down", folder / "top-down.zarr", 40, 40, workers=2, seed=1, progress=False)
    return {"video": Path(video.path), "push": Path(push.path)}


def recipes(data: dict[str, Path]) -> dict:
    """name -> (recipe factory, TrainConfig) at each training's CPU preset."""
    from vismpc.methods.keypoints import descriptors, dynamics
    from vismpc.methods.video import model as video

    v = override(video.PRESETS.make("cpu"), {"model.eval_windows": 8})
    d = override(descriptors.PRESETS.make("small"), {"loss.val_pairs": 16})
    k = dynamics.PRESETS.make("cpu")
    gt3d = dynamics.gt3d_arrays(EpisodeStore.open(data["push"]))
    return {
        "video": (lambda: video.VideoRecipe(data["video"], v.model), v.train),
        "descriptors": (lambda: descriptors.DescriptorRecipe(data["push"], d.net, d.loss), d.train),
        "dynamics": (lambda: dynamics.DynamicsRecipe(gt3d, k.model), k.train),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, nargs=3, default=(20, 40, 150), metavar=("VIDEO", "DESC", "DYN"))
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=ROOT / "results" / "train_speed")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    data = datasets(ROOT / "runs" / "bench")
    runs = recipes(data)
    steps = dict(zip(runs, a.steps, strict=False))
    best: dict[str, dict[str, float]] = {name: {} for name in runs}
    start = time.perf_counter()
    for r in range(a.rounds):
        for name, (make, cfg) in runs.items():
            order = ("fp32", "bf16") if r % 2 == 0 else ("bf16", "fp32")
            for precision in order:
                run_cfg = override(cfg, {"steps": steps[name], "epochs": 0, "precision": precision,
                                         "eval_every": steps[name], "device": "cpu", "threads": a.threads,
                                         "log_every": 10_000})
                with tempfile.TemporaryDirectory() as tmp:
                    meta = train(make(), tmp, run_cfg, progress=False).meta
                rate = steps[name] / meta["training"]["train_time_s"]
                best[name][precision] = max(best[name].get(precision, 0.0), rate)
                print(f"round {r + 1} {name:11s} {precision}: {rate:.2f} steps/s", flush=True)
    out = {"machine": f"{platform.machine()} CPU, {os.cpu_count()} cores, torch {torch.__version__}",
           "threads": a.threads, "rounds": a.rounds, "steps": steps, "wall_s": round(time.perf_counter() - start, 1)}
    for name, rates in best.items():
        out[f"{name}_fp32_steps_per_s"] = round(rates["fp32"], 3)
        out[f"{name}_bf16_steps_per_s"] = round(rates["bf16"], 3)
        out[f"{name}_bf16_speedup"] = round(rates["bf16"] / rates["fp32"], 3)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(stamp(out), indent=2) + "\n")
    lines = ["# Training speed, fp32 vs bf16 autocast (shared trainer)", "",
             f"{out['machine']}, {a.threads} thread(s), best of {a.rounds} alternating rounds, steps {steps}.", "",
             "| training | fp32 steps/s | bf16 steps/s | bf16 speedup |", "|---|---|---|---|"]
    for name in runs:
        lines.append(f"| {name} | {out[f'{name}_fp32_steps_per_s']} | {out[f'{name}_bf16_steps_per_s']} | "
                     f"{out[f'{name}_bf16_speedup']}x |")
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
