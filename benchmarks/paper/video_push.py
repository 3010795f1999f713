"""Visual Foresight Tables 1 and 2 in simulation: DNA/SNA with pixel-distance costs, CEM, closed loop.

Run (after training a DNA and an SNA checkpoint on the benchmark scene, see the README):
    python benchmarks/paper/video_push.py --dna runs/video/dna --sna runs/video/sna --mode quick --workers 2
    python benchmarks/paper/video_push.py --dna ... --sna ... --mode full --compile --out results/video_push_full

Every configuration of every row is one episode of `vismpc.control.run_episode`; `--workers N` runs
them on N Ray actors (one torch thread each; `--ray-address` for a cluster), and the results do not
depend on N.

Measures, from the simulator's projected ground-truth object points, in pixels of the 64x64 camera
image: pushing at the paper's start distances (20-30 px, ~25 cm; final distance to goal and
improvement; rows DNA + goal-point cost, DNA + expected distance, SNA + expected distance), the
first set's short pushes (6-9 cm, ~8 px; `pushing_short`, same rows) and multi-objective with
occlusion (improvement of the moved and of the stationary object; rows DNA, SNA, both with expected
distance). `--planner-rows icem_reach` adds each row again as `ROW/icem_reach`, planned with our
planner (issue 41), the paper's rows unchanged. Each model's foresight metric (held-out prediction
error of the propagated designated pixel after 5/10/15 steps, per kind of push;
`vismpc.methods.video.foresight`) is reported beside it. Writes results/video_push.json and results/video_push.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch

from vismpc.device import PRECISIONS
from vismpc.errors import DatasetError
from vismpc.evaluate.report import write_report
from vismpc.evaluate.video_push import (
    PLANNER_ROWS,
    SUITE_PLANS,
    JobCache,
    add_precision_option,
    job_key,
    run_jobs,
    suite_jobs,
    summarize_suite,
)
from vismpc.methods.video.foresight import checkpoint_foresight
from vismpc.methods.video.model import load_video_model
from vismpc.mpc import QUICK, PlanSettings
from vismpc.train import describe_training
from vismpc.viz import write_gif

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

MODES = {"quick": (QUICK, 20, 8), "full": (PlanSettings(), 20, 8)}  # settings, configurations per pushing / multi suite
PUSH_ROWS = {"dna_goalpoint": ("dna", "goal_point"), "dna_expected": ("dna", "expected"),
             "sna_expected": ("sna", "expected")}
PAPER = {"dna_goalpoint": "24.6 ± 10.6 / 2.1 ± 12.4", "dna_expected": "17.5 ± 10.2 / 8.3 ± 11.8",
         "sna_expected": "18.18 ± 9.5 / 7.7 ± 10.5", "dna": "0.83 ± 1.13 / -1.1 ± 0.9",
         "sna": "10.6 ± 3.7 / -1.5 ± 0.9"}


def fmt(ms) -> str:
    return f"{ms[0]:.2f} ± {ms[1]:.2f}"


def model_info(path: str) -> dict:
    model = load_video_model(path)
    meta, cfg = model.meta, model.config
    training = meta.get("training", {})
    return {"checkpoint": path, "model": cfg.model, "size": [cfg.height, cfg.width], "channels": list(cfg.channels),
            "train_steps": training.get("steps", meta.get("step")),
            "train_time_s": training.get("train_time_s", meta.get("train_time_s")), "training": describe_training(meta),
            "dataset": meta.get("dataset") or json.loads((Path(path) / "config.json").read_text()).get("dataset"),
            "dataset_fingerprint": meta.get("dataset_fingerprint"),
            "psnr_per_step": meta["metrics"]["psnr_per_step"], "ssim_per_step": meta["metrics"]["ssim_per_step"],
            "foresight": foresight_of(path, meta)}


def foresight_of(path: str, meta: dict) -> dict:
    """The foresight metric on the checkpoint's held-out episodes; without its dataset on this
    machine, the figures its training wrote to the checkpoint (same windows, no no-motion column)."""
    try:
        return checkpoint_foresight(path)
    except DatasetError as e:
        print(f"video_push: {e}; the foresight figures come from the checkpoint's meta.json")
        return meta["metrics"].get("foresight", {})


def markdown(res: dict) -> str:
    m = res["multi_objective"]
    lines = [f"# Video-prediction pushing benchmarks ({res['mode']} mode, seed {res['seed']}, "
             f"{res['wall_s']:.0f} s on {res['device']}"
             + (f" in this process, {res['resumed_configurations']} configurations from earlier runs' cache"
                if res.get("resumed_configurations") else "") + ")", "",
             f"CEM: {res['settings']['population']} samples, {res['settings']['iterations']} iterations, "
             f"{res['settings']['blocks']} blocks x {res['settings']['repeat']} steps, "
             "MPC steps per episode as given per table (each executes one block). Distances in pixels "
             "of the 64x64 `angled_south` image, from projected ground-truth object points (mean of each "
             "object's top points). Scene: two random L-shapes, unseen seeds (held-out shapes and colours); "
             "models trained only on random-collector data of the same scene. The paper's column is its "
             "real-robot result, for reference only.", "",
             ]
    for key, title in (("pushing", "Pushing at the paper's distances (20-30 px, ~25 cm)"),
                       ("pushing_short", "Short pushes (the first set: 6-9 cm, ~8 px)")):
        if key not in res:
            continue
        sec = res[key]
        lines += [f"## {title}: {sec['n']} configurations, {sec['plans']} MPC steps, held-out shapes and colours", "",
                  "| row | start dist. (px) | final dist. (px) | improvement (px) | model's tracking error (px) "
                  "| plan time / MPC step (s) | paper (dist / imp.) |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for k, r in sec["rows"].items():
            lines.append(f"| {k} | {fmt(r['start_dist_px'])} | {fmt(r['final_dist_px'])} | {fmt(r['improvement_px'])} "
                         f"| {tracking(r)} | {fmt(r['plan_time_s'])} | {paper(k)} |")
        lines.append("")
    lines += [f"## Multi-objective with occlusion ({m['n']} configurations, {m['plans']} MPC steps)", "",
              "| row | moved imp. (px) | stationary imp. (px) | model's tracking error, moved / stat. (px) "
              "| plan time / MPC step (s) | paper (moved / stat.) |", "| --- | --- | --- | --- | --- | --- |"]
    for k, r in m["rows"].items():
        lines.append(f"| {k} | {fmt(r['moved_improvement_px'])} | {fmt(r['stationary_improvement_px'])} "
                     f"| {tracking(r)} | {fmt(r['plan_time_s'])} | {paper(k)} |")
    for v in res.get("planner_rows", []):
        lines += ["", f"Rows `ROW/{v}` (ours, issue 41): the same tasks and cost planned with "
                  + ", ".join(f"{k} {val}" for k, val in PLANNER_ROWS[v].items())
                  + (" (iCEM 100 -> 80 -> 64 samples; reach: the pusher's predicted pixel drawn to a spot behind "
                     "the object)" if v == "icem_reach" else "")
                  + f", {res.get('planner_rows_precision', res['settings']['precision'])} rollouts (the paper's rows: "
                  f"{res['settings']['precision']}); the paper column is the paper's CEM row."]
    lines += ["", "Model's tracking error: at the end of the episode, the distance between where the model's "
              "designated-pixel distribution (propagated through its predictions of the executed actions) puts "
              "its mean and where the object's ground-truth point is; large values mean the planner was "
              "steering by a wrong belief."]
    lines += ["", "## The paper's claims, tested", ""] + findings(res)
    for v in res.get("planner_rows", []):
        lines += ["", f"### The same claims with the rows planned by `{v}` (ours)", ""] + findings(res, f"/{v}")
    lines += ["", "## Models", "", "| model | size | training | training data "
              "| held-out PSNR per step (dB) | SSIM per step |", "| --- | --- | --- | --- | --- | --- |"]
    for k, info in res["models"].items():
        lines.append(f"| {k} | {info['size'][0]}x{info['size'][1]} {info['channels']} | "
                     f"{info.get('training', info['train_steps'])} | {info.get('dataset')} | {info['psnr_per_step']} | "
                     f"{info['ssim_per_step']} |")
    lines += ["", "## Foresight: prediction apart from planning", "",
              "Held-out episodes of the training data; a designated pixel on each object's true point in the "
              "last context frame, pushed through the model's prediction of the episode's real actions; error "
              "(px, 64x64 image) of its mean vs the true point after 5 / 10 / 15 predicted steps. `pusher`: the "
              "object moved and touched the pusher; `object`: it moved, touched another object, never the "
              "pusher; `still`: it did not move.", "",
              "In brackets: the error of predicting no motion (the true displacement).", "",
              "| model | class | n | 5 steps | 10 steps | 15 steps |", "| --- | --- | --- | --- | --- | --- |"]
    for k, info in res["models"].items():
        for name, f in (info.get("foresight") or {}).items():
            cells = [fmt(f[f"step{t}_px"]) + (f" ({f[f'no_motion_step{t}_px'][0]:.2f})" if f"no_motion_step{t}_px" in f
                                              else "") for t in (5, 10, 15)]
            lines.append(f"| {k} | {name} | {f['n']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def tracking(row: dict) -> str:
    """The model's end-of-episode tracking error per designated pixel, 'mean ± std / ...'."""
    return " / ".join(fmt(t) for t in row.get("tracking_error_px", [])) or "-"


def paper(row: str) -> str:
    """The paper's figures for `row` (`ROW` or `ROW/VARIANT`: the paper's row it extends)."""
    return PAPER[row.partition("/")[0]]


def findings(res: dict, variant: str = "") -> list[str]:
    """Whether each claim holds here, read off the means (std given, so overlap is visible); with
    `variant` ('/icem_reach'), on the rows planned by that planner."""
    p, m = res["pushing"]["rows"], res["multi_objective"]["rows"]
    gp, ex, sn = (p[k + variant]["improvement_px"] for k in ("dna_goalpoint", "dna_expected", "sna_expected"))
    dna, sna = m["dna" + variant]["moved_improvement_px"], m["sna" + variant]["moved_improvement_px"]
    sd, ss = m["dna" + variant]["stationary_improvement_px"], m["sna" + variant]["stationary_improvement_px"]
    holds = lambda ok: "holds on the means" if ok else "does not hold"  # noqa: E731
    return [f"- Expected distance (eq. 5) beats goal-point (eq. 6) with DNA: {holds(ex[0] > gp[0])} here "
            f"(improvement {fmt(ex)} vs {fmt(gp)} px).",
            f"- DNA + expected distance gains >= 8.3 px (the paper's Table 1) from the paper's start distance: "
            f"{holds(ex[0] >= 8.3)} here ({fmt(ex)} px from {fmt(p['dna_expected' + variant]['start_dist_px'])} px; "
            f"SNA {fmt(sn)} px, the paper's 7.7).",
            f"- Multi-objective: SNA moves its object >= 10.6 px while the obstacle stays within 2 px "
            f"(stationary improvement >= -2): {holds(sna[0] >= 10.6 and ss[0] >= -2.0)} here "
            f"(moved {fmt(sna)} px, stationary {fmt(ss)} px).",
            f"- SNA beats DNA on the occlusion task (total improvement, moved + stationary): "
            f"{holds(sna[0] + ss[0] > dna[0] + sd[0])} here "
            f"(moved {fmt(sna)} vs {fmt(dna)} px; stationary {fmt(ss)} vs {fmt(sd)} px)."]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dna", required=True)
    ap.add_argument("--sna", required=True)
    ap.add_argument("--mode", choices=list(MODES), default="quick")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    add_precision_option(ap)
    ap.add_argument("--out", default="results/video_push")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads with --workers 1 (Ray workers use 1)")
    ap.add_argument("--gifs", default=None, help="folder for a GIF of each row's first configuration "
                    "(real image | prediction of the chosen plan | designated-pixel heatmaps)")
    ap.add_argument("--workers", type=int, default=1, help="Ray workers for the episodes (1: in this process)")
    ap.add_argument("--ray-address", default=None, help="run the workers on this Ray cluster")
    ap.add_argument("--short", action="store_true", help="also run the first set's short pushes (6-9 cm)")
    ap.add_argument("--cache", default=None, help="finished configurations, one JSON line each, so a stopped "
                    "run resumes (default: runs/cache/<name of OUT>.jobs.jsonl; keyed on the checkpoints' weights "
                    "and the settings)")
    ap.add_argument("--compile", action="store_true", help="torch.compile the video model's core (about 1.8x "
                    "faster CEM on this CPU after a minute's compile per worker; outputs equal to eager within "
                    "1e-5, cached apart from eager runs)")
    ap.add_argument("--planner-rows", default="", help="also every row planned with our planners (issue 41), named "
                    f"ROW/VARIANT, comma-separated variants of {', '.join(PLANNER_ROWS)} (the paper's rows unchanged)")
    ap.add_argument("--planner-rows-precision", choices=PRECISIONS, default=None, help="the --planner-rows rows' "
                    "rollout precision (default: --precision): new rows are cached apart anyway, so they may run in "
                    "bf16 where the CPU has it natively while the paper's rows extend their fp32 cache")
    args = ap.parse_args()
    variants = [v for v in args.planner_rows.split(",") if v]
    if set(variants) - set(PLANNER_ROWS):
        ap.error(f"unknown planner rows {args.planner_rows}: choose from {', '.join(PLANNER_ROWS)}")
    settings, n_push, n_multi = MODES[args.mode]
    settings = replace(settings, seed=args.seed, compile=args.compile, precision=args.precision)
    ckpt = {"dna": args.dna, "sna": args.sna}
    suites = ["pushing"] + (["pushing_short"] if args.short else [])
    paper_rows = [(kind, name, model, cost) for kind in suites for name, (model, cost) in PUSH_ROWS.items()]
    paper_rows += [("multi", model, model, "expected") for model in ("dna", "sna")]
    rows = [(kind, name, model, cost, {}) for kind, name, model, cost in paper_rows]
    variant_precision = {"precision": args.planner_rows_precision or args.precision}
    rows += [(kind, f"{name}/{v}", model, cost, {**PLANNER_ROWS[v], **variant_precision})
             for v in variants for kind, name, model, cost in paper_rows]
    jobs = [suite_jobs(kind, ckpt[model], n_multi if kind == "multi" else n_push,
                       replace(settings, cost=cost, **changes), args.seed, gif=args.gifs is not None)
            for kind, name, model, cost, changes in rows]
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    cache = Path(args.cache or f"runs/cache/{Path(args.out).name}.jobs.jsonl")
    flat = [j for row in jobs for j in row]
    cached = len({job_key(j, args.device) for j in flat} & JobCache(cache).results.keys())
    if cached:
        print(f"resuming: {cached} of {len(flat)} configurations already finished in {cache}")
    results = run_jobs(flat, args.device, args.workers, args.ray_address, cache=cache)
    done, k = [], 0
    for (kind, name, *_), row in zip(rows, jobs, strict=True):
        part, k = results[k:k + len(row)], k + len(row)
        if args.gifs:
            write_gif(Path(args.gifs) / f"{kind}_{name.replace('/', '_')}.gif", part[0].frames, fps=4)
        done.append(summarize_suite(kind, part))
    res = {"mode": args.mode, "seed": args.seed, "wall_s": round(time.perf_counter() - start, 1),
           "device": args.device, "workers": args.workers, "settings": asdict(settings), "planner_rows": variants,
           "planner_rows_precision": variant_precision["precision"],
           "cache": str(cache), "resumed_configurations": cached}
    for kind in suites + ["multi"]:
        section = {name: r for (knd, name, *_), r in zip(rows, done, strict=True) if knd == kind}
        res["multi_objective" if kind == "multi" else kind] = {
            "n": n_multi if kind == "multi" else n_push, "plans": settings.plans or SUITE_PLANS[kind], "rows": section}
    res.update({
           "models": {k: model_info(v) for k, v in ckpt.items()}})
    write_report(args.out, stamp(res), markdown(res))


if __name__ == "__main__":
    main()
