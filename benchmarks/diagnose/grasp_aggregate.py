"""Data aggregation for the gripper planner: does training on the planner's own episodes make it grasp?

The two-view SNA trained on random grasp-reflex data predicts the scripted grasp well but not the
plans CEM picks (`grasp_diagnosis.py`: ~7 px model error on CEM's plans, which end 10 px from the
goal for real and rarely lift). This benchmark adds the planner's own closed-loop episodes to the
data and fine-tunes (DAgger, Ross et al. 2011; `vismpc.data.aggregate`; the paper instead collects
far more random data), then measures the closed loop again. Per round r (--rounds):
  1. --episodes closed-loop episodes of the current model (QUICK CEM, the expected_final cost, both
     views, equal weights) on training tasks: relocate, relocate_near and lift_near in turn, scene
     seeds `suite_seed(100 + r, i)`, apart from every benchmark's (seeds < 100) and the collector's;
     each recorded as a dataset episode (`StoreRecorder`, the store's 30 frames);
  2. appended to a copy of the previous round's data (round 0: --data) at OUT_DIR/data-r<r>.zarr,
     which records the random data's episode count so that the appended episodes train and the
     held-out episodes stay the random data's (before 2026-12-20 the appended episodes were the
     last ones and so the held-out ones: `experiments/2026-12-20-grasp-dagger-e48-void/` never trained on them);
  3. the model fine-tuned on the mix from the current weights (`train.init`), --steps steps at
     --lr (cosine), into OUT_DIR/model-r<r>.
Then every model's prediction error on the same windows of the last round's data (the random
held-out episodes and the planned ones: does fine-tuning learn the planner's episodes, and what
does it cost on the random ones), and the base model and every round's model run the
`grasp_relocate.py --start near` tasks, unseen seeds: relocate_near (20; success within 5 cm) and
lift_near (10; raised 8 cm), QUICK CEM, same cost. Every stage resumes (episodes already in the
store are not rerun; finished checkpoints are kept; evaluated configurations are cached in
runs/cache/<name of OUT>.jobs.jsonl).

Run (the base data: `vismpc collect --env grasp --episodes 1000 --length 30 --out
runs/data/grasp-reflex-1k.zarr`, the first 1000 episodes of the README's 3000-episode dataset):
    python benchmarks/diagnose/grasp_aggregate.py --model assets/benchmark/sna-grasp-h20 \\
        --data runs/data/grasp-reflex-1k.zarr --workers 2 --compile
Cost on this 2-core machine: one round of 120 episodes and 1000 steps plus the 30 evaluation
episodes of its model took 64 min on both cores with --compile and --run-reflex (2026-12-20: 41
min of episodes, 17 min of fine-tuning at ~1 s a step, 8 min of evaluation; the base model's
evaluation cached; partly beside a test run).
Writes results/grasp_aggregate.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, replace
from functools import partial
from pathlib import Path

import numpy as np

from vismpc.control import StoreRecorder
from vismpc.data.aggregate import aggregate
from vismpc.data.store import EpisodeStore
from vismpc.envs.grasp_tasks import success
from vismpc.evaluate.report import write_report
from vismpc.evaluate.video_push import SuiteRunner, add_precision_option, run_jobs, suite_jobs, suite_seed
from vismpc.metrics import mean_std
from vismpc.mpc import QUICK
from vismpc.parallel import parallel_imap

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

TRAIN_SUITES = ("relocate", "relocate_near", "lift_near")
EVAL_SUITES = {"relocate_near": 20, "lift_near": 10}
ROUND_SEED = 100  # round r's training tasks use seed ROUND_SEED + r; the benchmarks use seeds below it


class RecordingRunner(SuiteRunner):
    """A `SuiteRunner` whose jobs also return the episode as store arrays: `(TaskResult, arrays)`."""

    def __init__(self, device: str, length: int) -> None:
        super().__init__(device)
        self.length = length

    def __call__(self, job):
        recorder = StoreRecorder(self.length)
        result = super().__call__(job, hooks=[recorder])
        return replace(result, frames=None), recorder.episode


def training_jobs(model: str, n: int, settings, rnd: int) -> list[tuple]:
    """The n closed-loop training episodes of round `rnd`: the TRAIN_SUITES' tasks in turn."""
    per_suite = [suite_jobs(kind, model, -(-n // len(TRAIN_SUITES)), settings, ROUND_SEED + rnd)
                 for kind in TRAIN_SUITES]
    return [job for group in zip(*per_suite, strict=True) for job in group][:n]


def collect_round(model: str, data: Path, out: Path, n: int, settings, rnd: int, device: str, workers: int,
                  log: Path) -> dict:
    """Steps 1-2 of a round: planned episodes appended to a copy of `data` at `out`. Each episode's
    outcome is logged (one JSON line in `log`) right after its append; a resumed round starts after
    the logged ones (a stop between the two leaves one episode twice in the data, no gap)."""
    base_n = EpisodeStore.open(data).n_episodes
    store = aggregate(data, out, [])
    length = int(store.attrs["episode_length"])
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()] if log.is_file() else []
    todo = training_jobs(model, n, settings, rnd)[len(rows):]

    def planned():
        results = parallel_imap(partial(RecordingRunner, device, length), todo, workers,
                                progress=f"round {rnd} planned episodes", done=len(rows))
        for job, (result, arrays) in zip(todo, results, strict=True):
            kind, seed = job[0], suite_seed(job[3], job[4])
            if arrays is not None:
                yield seed, arrays
            row = {"suite": kind, "seed": seed, "final_dist_cm": result.final_dist_cm, "lift_cm": result.lift_cm,
                   "grasped": bool(result.grasped), "success": success(kind, result.final_dist_cm, result.lift_cm),
                   "kept": arrays is not None}
            with log.open("a") as f:
                f.write(json.dumps(row) + "\n")
            rows.append(row)

    store = aggregate(data, out, planned())
    return {"data": str(out), "base_episodes": base_n, "episodes": store.n_episodes,
            "planned": len(rows), "kept": sum(r["kept"] for r in rows),
            "success": float(np.mean([r["success"] for r in rows])) if rows else None,
            "grasped": float(np.mean([r["grasped"] for r in rows])) if rows else None}


def fine_tune(model: str, data: Path, out: Path, steps: int, lr: float, seed: int, device: str) -> dict:
    """Step 3: `model`'s configuration and weights trained on `data` for `steps` more steps."""
    from vismpc.methods.video.model import PRESETS, train_video

    config = json.loads((Path(model) / "config.json").read_text())["model"]
    training = PRESETS.make("grasp", {**{f"model.{k}": v for k, v in config.items()}, "train.init": str(model),
                                      "train.steps": steps, "train.lr": lr, "train.seed": seed,
                                      "train.device": device})
    result = train_video(data, out, training)
    metrics = result.meta.get("metrics", {})
    return {"model": str(out), "steps": steps, "lr": lr, "val_l2": metrics.get("val_l2"),
            "psnr_last_step": (metrics.get("psnr_per_step") or [None])[-1],
            "train_s": result.meta["training"].get("train_time_s")}


def prediction_error(models: dict[str, str], data: Path, device: str, windows: int = 128) -> dict:
    """Every model's L2 and last-step PSNR on the same windows of the last round's data `data`: the
    random data's held-out episodes and the planned episodes (`VideoSequences.val` and `.appended`;
    no teacher forcing). Where --data is part of the base model's own training data (the README's
    1000-episode subset of its 3000), the random held-out figure is a training error for every
    model; the rounds' figure on the planned episodes too (they trained on them)."""
    from vismpc.device import resolve_device
    from vismpc.methods.video.model import VideoSequences, evaluate_video, load_video_model

    device, out = resolve_device(device), {}
    for name, path in models.items():
        model = load_video_model(path, device)
        seqs = VideoSequences(data, model.config)
        out[name] = {k: {"l2": m["val_l2"], "psnr_last_step": m["psnr_per_step"][-1], "windows": m["val_windows"]}
                     for k, m in (("random_held_out", evaluate_video(model, seqs, windows, device)),
                                  ("planned", evaluate_video(model, seqs, windows, device, pool=seqs.appended)))}
    return out


def evaluate(models: dict[str, str], settings, device: str, workers: int, cache: Path, most: int | None = None) -> dict:
    """Every model on the EVAL_SUITES' unseen tasks (seed 0: `grasp_relocate --start near`'s; at most
    `most` per suite)."""
    jobs = {(name, kind): suite_jobs(kind, path, min(n, most or n), settings, 0) for name, path in models.items()
            for kind, n in EVAL_SUITES.items()}
    results = run_jobs([j for js in jobs.values() for j in js], device, workers, cache=cache)
    out, k = {}, 0
    for (name, kind), js in jobs.items():
        part, k = results[k:k + len(js)], k + len(js)
        out.setdefault(name, {})[kind] = {
            "n": len(part), "success": float(np.mean([success(kind, r.final_dist_cm, r.lift_cm) for r in part])),
            "final_dist_cm": mean_std([r.final_dist_cm for r in part]),
            "lift_cm": mean_std([r.lift_cm for r in part]),
            "grasped": float(np.mean([bool(r.grasped) for r in part]))}
    return out


def markdown(res: dict) -> str:
    lines = [f"# Data aggregation for the gripper planner ({res['rounds']} round(s), seed {res['seed']}, "
             f"{res['wall_s']:.0f} s in this invocation, stages finished before it resumed, "
             f"{res['workers']} workers)", "",
             f"Base model {res['model']} on {res['data']}; per round {res['episodes']} planned episodes "
             f"({', '.join(TRAIN_SUITES)} in turn, training seeds) appended, then {res['steps']} fine-tuning steps "
             f"at lr {res['lr']}. CEM {res['settings']['population']} samples x {res['settings']['iterations']} "
             f"iterations, {res['settings']['blocks']} blocks x {res['settings']['repeat']} steps, "
             f"{res['settings']['cost']} cost in both views"
             + ("; **the robot keeps the grasp reflex at run time** (`--run-reflex`)."
                if res["settings"].get("run_reflex") else ".")
             + " The appended episodes train; the held-out episodes are the random data's.", "",
             "## Rounds (training tasks)", "",
             "| round | planned episodes: success | grasped | data episodes | fine-tuned val L2 | last-step PSNR |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in res["round_log"]:
        c, t = r["collect"], r["train"]
        lines.append(f"| {r['round']} | {c['success']:.2f} | {c['grasped']:.2f} | {c['episodes']} "
                     f"({c['kept']} planned) | {t['val_l2']:.2e} | {t['psnr_last_step']:.2f} |")
    if res.get("prediction"):
        lines += ["", "## Prediction error on the last round's data (same windows for every model)", "",
                  "| model | random held-out: L2 | last-step PSNR | planned episodes: L2 | last-step PSNR |",
                  "| --- | --- | --- | --- | --- |"]
        for name, r in res["prediction"].items():
            h, p = r["random_held_out"], r["planned"]
            lines.append(f"| {name} | {h['l2']:.2e} | {h['psnr_last_step']:.2f} | {p['l2']:.2e} | "
                         f"{p['psnr_last_step']:.2f} |")
        lines += ["", "(Where the random data is part of the base model's own (the README's 1000-episode subset "
                  "of its 3000), every model has seen those episodes in training; every round trained on the "
                  "planned ones.)"]
    counts = next(iter(res["evaluation"].values()))
    lines += ["", f"## Unseen tasks, gripper starting near object 0 ({counts['relocate_near']['n']} relocate_near, "
              f"{counts['lift_near']['n']} lift_near)", "",
              "| model | relocate_near: success | final dist. (cm) | grasped | lift_near: success | lift (cm) "
              "| grasped |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, row in res["evaluation"].items():
        rel, lift = row["relocate_near"], row["lift_near"]
        lines.append(f"| {name} | {rel['success']:.2f} | {rel['final_dist_cm'][0]:.2f} ± {rel['final_dist_cm'][1]:.2f} "
                     f"| {rel['grasped']:.2f} | {lift['success']:.2f} | {lift['lift_cm'][0]:.2f} ± "
                     f"{lift['lift_cm'][1]:.2f} | {lift['grasped']:.2f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="the two-view gripper video model to start from")
    ap.add_argument("--data", type=Path, required=True, help="the random-policy grasp dataset it was trained on")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=120, help="planned episodes added per round")
    ap.add_argument("--steps", type=int, default=1000, help="fine-tuning steps per round")
    ap.add_argument("--lr", type=float, default=3e-4, help="fine-tuning learning rate (cosine decay)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    add_precision_option(ap)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--compile", action="store_true", help="torch.compile the video model's core for the episodes "
                    "(faster after a minute's compile per worker; equal to eager within 1e-5)")
    ap.add_argument("--run-reflex", action="store_true", help="the robot keeps the grasp reflex in every planned "
                    "episode, training and evaluation (grasp_relocate.py --run-reflex; use another --work-dir "
                    "and --out)")
    ap.add_argument("--work-dir", type=Path, default=Path("runs/aggregate"), help="aggregated data and models")
    ap.add_argument("--out", default="results/grasp_aggregate")
    ap.add_argument("--tasks", type=int, default=None, help="at most this many evaluation tasks per suite (trying "
                    "the script; not the benchmark)")
    args = ap.parse_args()
    for name, value in (("--rounds", args.rounds), ("--episodes", args.episodes), ("--steps", args.steps)):
        if value < 1:
            ap.error(f"{name} must be at least 1, got {value}")
    if not (Path(args.model) / "config.json").is_file():
        ap.error(f"--model {args.model}: not a checkpoint folder (no config.json)")
    settings = replace(QUICK, cost="expected_final", seed=args.seed, precision=args.precision, compile=args.compile,
                       run_reflex=args.run_reflex)
    start = time.perf_counter()
    args.work_dir.mkdir(parents=True, exist_ok=True)
    model, data, log, models = args.model, args.data, [], {"base": args.model}
    for rnd in range(args.rounds):
        out_data, out_model = args.work_dir / f"data-r{rnd}.zarr", args.work_dir / f"model-r{rnd}"
        collected = collect_round(model, data, out_data, args.episodes, settings, rnd, args.device, args.workers,
                                  args.work_dir / f"r{rnd}.episodes.jsonl")
        trained = fine_tune(model, out_data, out_model, args.steps, args.lr, args.seed, args.device)
        log.append({"round": rnd, "collect": collected, "train": trained})
        model, data, models[f"round {rnd}"] = str(out_model), out_data, str(out_model)
    evaluation = evaluate(models, settings, args.device, args.workers,
                          Path(f"runs/cache/{Path(args.out).name}.jobs.jsonl"), args.tasks)
    res = {"rounds": args.rounds, "seed": args.seed, "workers": args.workers, "model": args.model,
           "data": str(args.data), "episodes": args.episodes, "steps": args.steps, "lr": args.lr,
           "eval_tasks": args.tasks, "settings": asdict(settings), "round_log": log, "evaluation": evaluation,
           "prediction": prediction_error(models, data, args.device),
           "wall_s": round(time.perf_counter() - start, 1)}
    write_report(args.out, stamp(res), markdown(res))


if __name__ == "__main__":
    main()
