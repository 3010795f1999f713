"""Scaling study of the SNA (issue 42, part 2; after VP², Tian et al. ICLR 2023): model width x training
data x training steps against foresight and planning success, and the configuration to train for about
4 hours of this CPU.

Run (the data: docs/visual_foresight.md's contact-placement collection, 3000 episodes of 30 steps):
    nice -n 19 python benchmarks/paper/video_scaling.py --dry-run      # the cells and their estimated cost
    nice -n 19 python benchmarks/paper/video_scaling.py --workers 2    # hours; the same command resumes it
    python benchmarks/paper/video_scaling.py --report-only             # the tables from what has finished

Cells: every `--widths` (ConvLSTM widths, `model.channels`) x `--episodes` (the first N of the dataset's
training episodes, `model.train_episodes`; `all`; the held-out episodes are the whole dataset's, so every
cell is measured on the same windows) x `--steps` (the budget in optimiser steps), each an SNA of the
`cpu` preset (32x32, horizon 10, batch 12, cosine schedule) trained through the one trainer
(`train_video`) into its own checkpoint folder `<runs>/<cell>/`, cheapest first. A finished cell is
skipped (its `cell.json` must match the settings asked for), an unfinished one resumes exactly from the
trainer's resume state; the planning episodes are cached one JSON line each (`<runs>/episodes.jobs.jsonl`,
`vismpc.evaluate.video_push.JobCache`), so a stopped study resumes where it was.

Why each step budget is its own run rather than a checkpoint taken inside the longest: the cosine
schedule decays the learning rate to 0 over the budget, so step 3000 of a 9000-step run (learning rate
still 0.75x) is not the model a 3000-step budget trains; the trainer also keeps one resume state and
writes a finished checkpoint only at the end. Training both costs 4/3 of the longest run alone.

Per cell: held-out PSNR per step, the foresight metric (`vismpc.methods.video.foresight_metric`: error
of the propagated designated pixel after 5 / 10 / 15 steps for objects pushed by the pusher, by another
object, and still ones, and the ratio of predicted to true motion), training time, epochs and steps/s
(meta.json), and quick-mode (`vismpc.mpc.QUICK` CEM) VF Table 1 (`pushing`, SNA + expected distance:
improvement, final distance) and Table 2 (`multi`: moved / stationary improvement) on `--tasks` (20)
configurations each; `success` is `summarize_suite`'s (the object within 1/3 of its start distance; on
Table 2 with the obstacle kept within 2 px) and a cell's planning success is the mean of the two.
Why the widths are 6/12, 12/24 (the `cpu` preset's half) and 24/48 (the preset's): a 48/96 SNA was the third width
first, and the study's own estimate after its first cells (measured steps/s, scaled by width²) put its four cells
at 33 h of training on the 2-core machine (12.5 h per 9000-step cell), more than the study's other eight cells
together and past the 4-hour budget the choice is for (3000 steps of it alone: 4.2 h); the grid was changed on
cost before any cell of width 48 or more had run, and the trend lines say how success extrapolates past 48.
Compute is width² x steps with width the bottleneck ConvLSTM's (`channels[1]`). The 4-hour choice: each
width's steps/s measured from its fastest cell's training time (on this machine; the cells that shared it
with other work ran slower),
the steps that fit the budget, and the best planning success among the cells within it; beside it,
each (width, data) line of success against log steps extrapolated to those steps.
Writes results/video_scaling.{json,md} and docs/video_scaling.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from vismpc.config import parse_sets, to_dict
from vismpc.data.store import EpisodeStore
from vismpc.data.windows import split_store
from vismpc.errors import ConfigError, VismpcError
from vismpc.evaluate.report import write_report
from vismpc.evaluate.video_push import SUITE_PLANS, JobCache, job_key, run_jobs, suite_jobs, summarize_suite
from vismpc.methods.video.foresight_metric import STEPS
from vismpc.methods.video.model import PRESETS, VideoTraining, train_video
from vismpc.mpc import QUICK, PlanSettings
from vismpc.train import LATER_DEFAULTS, STATE_FILE, finished_meta

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

PRESET = "cpu"
SUITES = {"table1": "pushing", "table2": "multi"}
GRID_KEYS = ("model.model", "model.channels", "model.train_episodes", "train.steps", "train.epochs")
EXECUTION = ("device", "threads", "channels_last", "compile", "max_time_s")  # not part of a run (`run_key`)
# before any cell of a width has finished, the cost of the cpu preset's SNA (24/48) is read from
# results/video_speed.json (its machine named): seconds per training step of the preset's default execution,
# and per quick-CEM MPC step on one thread (a Ray worker's) as the paper CEM's times QUICK's share of its
# rollouts; without it, the shipped checkpoint's 3000 steps in 3581 s (fp32, beside a second training) and 13 s.
# Both are scaled by width²; measured cells of the nearest width replace them.
SPEED = Path(__file__).resolve().parents[2] / "results" / "video_speed.json"
FALLBACK = {"width": 48, "step_s": 3581.0 / 3000, "plan_s": 13.0, "env_s_per_plan": 0.5, "source": "constants"}


def reference() -> dict:
    """The per-step costs of the 24/48 SNA the estimate starts from (see `SPEED`)."""
    try:
        speed = json.loads(SPEED.read_text())
        cem = speed["cem_setting"]
        share = QUICK.population * QUICK.iterations / (cem["population"] * cem["iterations"])
        return {**FALLBACK, "step_s": 1.0 / speed["train_steps_per_s_new_default"],
                "plan_s": speed["cem_step_s_auto_1thread_cl"] * share,
                "source": f"results/video_speed.json on {speed['machine']['cpu']} ({speed.get('date', 'undated')})"}
    except (OSError, KeyError, TypeError, ValueError, ZeroDivisionError):
        return FALLBACK


@dataclass(frozen=True)
class Cell:
    """One training run of the grid: ConvLSTM widths, training episodes (0: all) and steps."""

    channels: tuple[int, int]
    episodes: int
    steps: int

    @property
    def name(self) -> str:
        return f"sna-{self.channels[0]}x{self.channels[1]}-ep{self.episodes or 'all'}-{self.steps}steps"

    @property
    def width(self) -> int:
        return self.channels[1]

    @property
    def compute(self) -> int:
        """width² x steps (width: the bottleneck ConvLSTM's)."""
        return self.width ** 2 * self.steps


def parse_grid(widths: str, episodes: str, steps: str) -> list[Cell]:
    """The cells of `--widths 6x12,24x48 --episodes 1500,all --steps 3000,9000`, cheapest first."""
    try:
        w = [tuple(int(x) for x in item.split("x")) for item in widths.split(",")]
        e = [0 if item == "all" else int(item) for item in episodes.split(",")]
        s = [int(item) for item in steps.split(",")]
    except ValueError as exc:
        raise ConfigError(f"--widths AxB,..., --episodes N,...|all and --steps N,... ({exc})") from exc
    if any(len(c) != 2 or min(c) < 1 for c in w) or min(e) < 0 or min(s) < 1:
        raise ConfigError(f"widths are two positive numbers AxB, episodes >= 1 or all, steps >= 1: got "
                          f"{widths!r}, {episodes!r}, {steps!r}")
    cells = [Cell(c, n, k) for c in dict.fromkeys(w) for n in dict.fromkeys(e) for k in dict.fromkeys(s)]
    return sorted(cells, key=lambda c: (c.compute, c.episodes or float("inf")))


def cell_training(cell: Cell, sets: dict) -> VideoTraining:
    """The cpu preset with `sets` (`--set`) and the cell's width, episodes and steps."""
    return PRESETS.make(PRESET, {**sets, "model.model": "sna", "model.channels": cell.channels,
                                 "model.train_episodes": cell.episodes, "train.steps": cell.steps})


def cell_record(training: VideoTraining, fingerprint: str | None) -> dict:
    """What `<cell>/cell.json` holds: the settings that make the run (less how it executes) and the data."""
    run = to_dict(training)
    run["train"] = {k: v for k, v in run["train"].items()
                    if k not in EXECUTION and not (k in LATER_DEFAULTS and v == LATER_DEFAULTS[k])}
    return {"training": run, "dataset_fingerprint": fingerprint}


def cell_status(folder: Path, record: dict) -> tuple[str, int]:
    """('finished' | 'unverified' | 'training' | 'pending', steps done) of a cell's folder; one line
    when its cell.json records other settings."""
    path = folder / "cell.json"
    if path.is_file():
        mine = json.loads(path.read_text())
        if mine != record:
            diff = next((k for k in sorted({**mine["training"]["model"], **record["training"]["model"]})
                         if mine["training"]["model"].get(k) != record["training"]["model"].get(k)), None)
            what = f"model.{diff}" if diff else "its training settings or dataset"
            raise ConfigError(f"{folder} holds a run of other settings ({what} differs): rerun with the settings "
                              f"it was started with, or choose another --runs")
    if (meta := finished_meta(folder)) is not None:  # without cell.json: the trainer checks its run key
        return ("finished" if path.is_file() else "unverified"), int(meta["training"]["steps"])
    if (folder / STATE_FILE).is_file():
        from safetensors import safe_open

        with safe_open(str(folder / STATE_FILE), framework="pt") as f:
            return "training", int(json.loads(f.metadata()["state"])["step"])
    return "pending", 0


def cell_jobs(cell_dir: Path, tasks: int, settings: PlanSettings, seed: int) -> dict[str, list]:
    """The quick-mode Table 1 and Table 2 episodes of a finished cell, per table."""
    return {table: suite_jobs(kind, cell_dir, tasks, settings, seed) for table, kind in SUITES.items()}


def foresight_summary(foresight: dict) -> dict:
    """Per class: error after 5 / 10 / 15 steps (mean px) and the predicted/true motion ratios."""
    return {name: {**{f"step{t}_px": m[f"step{t}_px"][0] for t in STEPS},
                   **{f"motion_ratio_step{t}": m.get(f"motion_ratio_step{t}") for t in STEPS}}
            for name, m in foresight.items()}


def table_figures(kind: str, results) -> dict:
    """The figures of one table kept per cell (summarize_suite's, less the per-task lists)."""
    out = {k: v for k, v in summarize_suite(kind, results).items() if k != "tasks"}
    return {"n": len(results), **out}


def cell_result(cell: Cell, folder: Path, status: tuple[str, int], cache: JobCache, tasks: int,
                settings: PlanSettings, seed: int, n_train: int | None) -> dict:
    """One cell's row: training figures from meta.json and the tables from the cached episodes."""
    row = {"name": cell.name, "channels": list(cell.channels), "width": cell.width,
           "train_episodes": cell.episodes or n_train, "episodes_option": cell.episodes or "all",
           "steps": cell.steps, "compute": cell.compute, "checkpoint": str(folder), "status": status[0],
           "steps_done": status[1]}
    if status[0] != "finished":
        return row
    meta = finished_meta(folder)
    t, metrics = meta["training"], meta["metrics"]
    psnr = metrics.get("psnr_per_step", [])
    row.update(train_time_s=t["train_time_s"], epochs=t["epochs"], precision=t.get("precision"),
               cut_short=t.get("cut_short"),
               best_step=t.get("best_step"), steps_per_s=round(t["steps"] / max(t["train_time_s"], 1e-9), 4),
               psnr_per_step=psnr, psnr_mean=round(float(np.mean(psnr)), 3) if psnr else None,
               foresight=metrics.get("foresight", {}))
    row["foresight_summary"] = foresight_summary(row["foresight"])
    for table, jobs in cell_jobs(folder, tasks, settings, seed).items():
        done = [cache.results[k] for k in (job_key(j) for j in jobs) if k in cache.results]
        row[table] = table_figures(SUITES[table], done) if done else {"n": 0}
    complete = all(row[t]["n"] == tasks for t in SUITES)
    row["planning_success"] = round(float(np.mean([row[t]["success"] for t in SUITES])), 4) if complete else None
    if complete:  # binomial standard error over the cell's episodes of both tables
        p, n = row["planning_success"], sum(row[t]["n"] for t in SUITES)
        row["planning_success_se"] = round(float(np.sqrt(p * (1 - p) / n)), 4)
    return row


# ---- trends and the budget's choice -------------------------------------------------------------
def fit_log(x, y) -> tuple[float, float] | None:
    """(intercept, slope per decade) of y against log10 x by least squares; None with < 2 distinct x."""
    x, y = np.log10(np.asarray(x, float)), np.asarray(y, float)
    if len(set(x.tolist())) < 2:
        return None
    slope, intercept = np.polyfit(x, y, 1)
    return float(intercept), float(slope)


def measures(row: dict) -> dict:
    """The figures the trends follow, for an evaluated row (None where not measured)."""
    obj = row.get("foresight_summary", {}).get("object", {})
    return {"planning_success": row.get("planning_success"),
            "table1_improvement_px": row.get("table1", {}).get("improvement_px", [None])[0],
            "table2_moved_improvement_px": row.get("table2", {}).get("moved_improvement_px", [None])[0],
            "object_step15_px": obj.get("step15_px"), "object_motion_ratio_step15": obj.get("motion_ratio_step15"),
            "psnr_mean": row.get("psnr_mean")}


def trends(rows: list[dict]) -> dict:
    """Slopes per decade of compute (all cells, and per data size) and the mean change from the smaller
    to the larger dataset over cells of the same width and steps."""
    done = [r for r in rows if r["status"] == "finished"]
    out = {"vs_compute": {}, "vs_data": {}}
    sizes = sorted({r["train_episodes"] for r in done if r["train_episodes"]})
    for name in measures({}):
        pts = [(r["compute"], measures(r)[name], r["train_episodes"]) for r in done if measures(r)[name] is not None]
        groups = {"all_cells": pts, **{f"episodes_{n}": [p for p in pts if p[2] == n] for n in sizes}}
        out["vs_compute"][name] = {g: (None if (f := fit_log([p[0] for p in v], [p[1] for p in v])) is None
                                       else round(f[1], 4)) for g, v in groups.items()}
        by = {(r["width"], r["steps"], r["train_episodes"]): measures(r)[name] for r in done}
        if len(sizes) >= 2:
            diffs = [by[(w, s, sizes[-1])] - by[(w, s, sizes[0])] for (w, s, n) in by if n == sizes[0]
                     and by.get((w, s, sizes[-1])) is not None and by[(w, s, sizes[0])] is not None]
            out["vs_data"][name] = {"from": sizes[0], "to": sizes[-1], "pairs": len(diffs),
                                    "mean_change": round(float(np.mean(diffs)), 4) if diffs else None}
    return out


def budget_choice(rows: list[dict], budget_h: float) -> dict:
    """Each width's measured steps/s (its fastest cell's: the one least slowed by other work on the
    machine) and the steps that fit `budget_h` hours; the best planning success
    (then Table 1 improvement) among the cells within the budget; per (width, data) the success line
    against log steps extrapolated to the budget's steps."""
    done = [r for r in rows if r["status"] == "finished"]
    widths = {}
    for w in sorted({r["width"] for r in done}):
        rate = float(max(r["steps_per_s"] for r in done if r["width"] == w))  # the least disturbed by other work
        widths[w] = {"steps_per_s": round(rate, 4), "steps_in_budget": int(rate * budget_h * 3600)}
    score = lambda r: (r["planning_success"], measures(r)["table1_improvement_px"] or 0.0)  # noqa: E731
    evaluated = [r for r in done if r.get("planning_success") is not None]
    within = [r for r in evaluated if r["steps"] <= widths[r["width"]]["steps_in_budget"]]
    best = max(within, key=score) if within else None
    se = lambda r: r.get("planning_success_se") or 0.0  # noqa: E731
    tied = [r["name"] for r in within if best is not None and r is not best
            and best["planning_success"] - r["planning_success"] < 2 * np.hypot(se(best), se(r))]
    lines = []
    for w, n in sorted({(r["width"], r["train_episodes"]) for r in evaluated}):
        pts = [r for r in evaluated if (r["width"], r["train_episodes"]) == (w, n)]
        steps = widths[w]["steps_in_budget"]
        fit = fit_log([r["steps"] for r in pts], [r["planning_success"] for r in pts])
        lines.append({"width": w, "channels": pts[0]["channels"], "train_episodes": n, "steps_in_budget": steps,
                      "measured_steps": sorted(r["steps"] for r in pts),
                      "slope_per_decade_of_steps": None if fit is None else round(fit[1], 4),
                      "predicted_success": None if fit is None else
                      round(float(np.clip(fit[0] + fit[1] * np.log10(max(steps, 1)), 0, 1)), 4),
                      "extrapolated": steps > max(r["steps"] for r in pts)})
    choice = None
    if best is not None:
        steps = widths[best["width"]]["steps_in_budget"]
        choice = {"channels": best["channels"], "train_episodes": best["train_episodes"], "steps": steps,
                  "hours": budget_h, "from_cell": best["name"], "cell_planning_success": best["planning_success"],
                  "cell_table1_improvement_px": measures(best)["table1_improvement_px"]}
    top = max((x for x in lines if x["predicted_success"] is not None), key=lambda x: x["predicted_success"],
              default=None)
    return {"budget_hours": budget_h, "widths": {str(w): v for w, v in widths.items()}, "chosen": choice,
            "cells_within_budget": [r["name"] for r in within], "within_two_se_of_chosen": tied,
            "extrapolation": lines,
            "extrapolated_best": top}


# ---- cost estimate (--dry-run) --------------------------------------------------------------------
def estimate(cells: list[Cell], statuses: list[tuple[str, int]], rows: list[dict], tasks: int,
             settings: PlanSettings, cached: list[int], workers: int = 1) -> list[dict]:
    """Per cell: training and planning seconds still to spend (planning on `workers` Ray workers of one
    thread each), from measured cells of its width
    (else of the nearest width, else `reference()`), scaled by width²."""
    done, ref = [r for r in rows if r["status"] == "finished"], reference()

    def per(width: int, key, reference: str) -> float:
        pts = [(r["width"], v) for r in done if (v := key(r)) is not None]
        if not pts:
            ref_w, value = ref["width"], ref[reference]
        else:
            ref_w = min({w for w, _ in pts}, key=lambda w: abs(np.log(w / width)))
            value = float(np.mean([v for w, v in pts if w == ref_w]))
        return value * (width / ref_w) ** 2

    def step_s(r):
        return 1.0 / r["steps_per_s"] if r.get("steps_per_s") else None

    def plan_s(r):
        times = [r[t]["plan_time_s"][0] for t in SUITES if r.get(t, {}).get("n")]
        return float(np.mean(times)) if times else None

    plans = sum(tasks * (settings.plans or SUITE_PLANS[kind]) for kind in SUITES.values())
    out = []
    for cell, (state, step), n_cached in zip(cells, statuses, cached, strict=True):
        train_s = 0.0 if state == "finished" else (cell.steps - step) * per(cell.width, step_s, "step_s")
        left = plans * (1 - n_cached / (2 * tasks))
        eval_s = left * (per(cell.width, plan_s, "plan_s") + ref["env_s_per_plan"]) / workers
        out.append({"cell": cell.name, "status": state, "steps_done": step, "train_s": round(train_s),
                    "eval_s": round(eval_s)})
    return out


# ---- report -------------------------------------------------------------------------------------------
def fmt(x, digits=2) -> str:
    if x is None:
        return "-"
    if isinstance(x, (list, tuple)):
        return f"{x[0]:.{digits}f} ± {x[1]:.{digits}f}"
    return f"{x:.{digits}f}"


def markdown(res: dict) -> str:
    s = res["settings"]
    lines = [f"# Scaling study: SNA width x data x steps ({len(res['cells'])} cells, "
             f"{sum(r['status'] == 'finished' for r in res['cells'])} finished)", "",
             f"`cpu` preset SNA ({res['model_size']}) on `{res['data']}` ({res['n_train_episodes']} training "
             f"episodes, the held-out ones the same for every cell), trained through the one trainer; quick-mode "
             f"CEM ({s['population']} samples, {s['elites']} elites, {s['iterations']} iterations, "
             f"{s['blocks']} blocks x {s['repeat']} steps) on {res['tasks']} configurations each of VF Table 1 "
             f"(pushing, SNA + expected distance) and Table 2 (multi-objective). Success: the object within 1/3 "
             f"of its start distance (Table 2: with the obstacle within 2 px); planning success: the mean of the "
             f"two. Compute: width² x steps (width = channels[1]). Training times on {res['machine']['cpu']} "
             f"({res['machine']['cores']} cores), beside whatever else ran.", "",
             "| cell | channels | train episodes | steps | status | train time (min) | epochs | steps/s "
             "| PSNR mean / last (dB) | T1 success | T1 improvement (px) | T2 success | T2 moved / stationary (px) "
             "| planning success |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- "
             "| --- |"]
    for r in res["cells"]:
        if r["status"] != "finished":
            lines.append(f"| {r['name']} | {r['channels']} | {r['train_episodes']} | {r['steps']} | {r['status']} "
                         f"({r['steps_done']} steps) |" + " - |" * 9)
            continue
        t1, t2 = r["table1"], r["table2"]
        psnr = f"{fmt(r['psnr_mean'])} / {fmt(r['psnr_per_step'][-1] if r['psnr_per_step'] else None)}"
        status = f"CUT SHORT: {r['cut_short']}" if r.get("cut_short") else "finished"
        lines.append(f"| {r['name']} | {r['channels']} | {r['train_episodes']} | {r['steps']} | {status} "
                     f"| {r['train_time_s'] / 60:.1f} | {r['epochs']:g} | {r['steps_per_s']:.3f} | {psnr} "
                     f"| {fmt(t1.get('success'))} (n={t1['n']}) | {fmt(t1.get('improvement_px'))} "
                     f"| {fmt(t2.get('success'))} (n={t2['n']}) | {fmt(t2.get('moved_improvement_px'))} / "
                     f"{fmt(t2.get('stationary_improvement_px'))} | {fmt(r.get('planning_success'))}"
                     + (f" ± {fmt(r['planning_success_se'])}" if r.get("planning_success_se") is not None else "")
                     + " |")
    lines += ["", "## Foresight per cell", "", "Held-out error (px of the dataset's camera image) of the "
              "propagated designated pixel after 5 / 10 / 15 predicted steps, and the ratio of predicted to true "
              "motion after 15 steps (1: as far as the object went). `pusher`: pushed by the pusher; `object`: by "
              "another object only; `still`: did not move.", "",
              "| cell | pusher 5/10/15 | object 5/10/15 | still 5/10/15 | motion ratio 15: pusher / object |",
              "| --- | --- | --- | --- | --- |"]
    for r in res["cells"]:
        f = r.get("foresight_summary")
        if not f:
            continue
        err = {c: " / ".join(fmt(f[c][f"step{t}_px"]) for t in STEPS) if c in f else "-"
               for c in ("pusher", "object", "still")}
        ratio = {c: fmt(f.get(c, {}).get("motion_ratio_step15")) for c in ("pusher", "object")}
        lines.append(f"| {r['name']} | {err['pusher']} | {err['object']} | {err['still']} "
                     f"| {ratio['pusher']} / {ratio['object']} |")
    tr = res["trends"]
    lines += ["", "## Trends", "", "Least-squares slope per decade of compute (width² x steps), over all cells and "
              "per data size; and the mean change from the smaller to the larger dataset at the same width and "
              "steps.", "", "| measure | slope / decade, all | per data size | more data: mean change (pairs) |",
              "| --- | --- | --- | --- |"]
    for name, slopes in tr["vs_compute"].items():
        per = ", ".join(f"{k.removeprefix('episodes_')} ep. {fmt(v, 3)}" for k, v in slopes.items() if k != "all_cells")
        d = tr["vs_data"].get(name, {})
        change = f"{fmt(d.get('mean_change'), 3)} ({d.get('pairs', 0)})" if d else "-"
        lines.append(f"| {name} | {fmt(slopes['all_cells'], 3)} | {per or '-'} | {change} |")
    b = res["budget"]
    lines += ["", f"## The configuration for about {b['budget_hours']:g} hours of this CPU", "",
              "Steps/s per width from its fastest finished cell's training time (evaluations included; cells that "
              "shared the machine with other work ran slower): "
              + (", ".join(f"width {w}: {v['steps_per_s']:.3f} steps/s, {v['steps_in_budget']} steps in "
                           f"{b['budget_hours']:g} h" for w, v in b["widths"].items()) or "none finished yet") + "."]
    c = b["chosen"]
    if c:
        lines += ["", f"**Chosen: channels {c['channels']}, {c['train_episodes']} training episodes, {c['steps']} "
                  f"steps** — the best planning success among the cells that fit the budget ({c['from_cell']}: "
                  f"{fmt(c['cell_planning_success'])}, Table 1 improvement {fmt(c['cell_table1_improvement_px'])} px), "
                  f"trained for the steps its width fits in {c['hours']:g} h."]
        if b.get("within_two_se_of_chosen"):
            lines += ["", f"Within two standard errors of it (planning success ± its binomial standard error above): "
                      f"{', '.join(b['within_two_se_of_chosen'])}; planning success does not tell these apart at "
                      f"{res['tasks']} configurations per table."]
    else:
        lines += ["", "No evaluated cell fits the budget yet."]
    if b["extrapolation"]:
        lines += ["", "Planning success against log10(steps) per width and data, extrapolated to the budget's steps "
                  "(a line through two or three points: a direction, not a promise):", "",
                  "| channels | train episodes | measured steps | slope / decade of steps | budget's steps "
                  "| predicted success |", "| --- | --- | --- | --- | --- | --- |"]
        for x in b["extrapolation"]:
            lines.append(f"| {x['channels']} | {x['train_episodes']} | {x['measured_steps']} "
                         f"| {fmt(x['slope_per_decade_of_steps'], 3)} | {x['steps_in_budget']}"
                         f"{' (extrapolated)' if x['extrapolated'] else ''} | {fmt(x['predicted_success'])} |")
        top = b["extrapolated_best"]
        mine = next((x for x in b["extrapolation"] if c and (x["channels"], x["train_episodes"])
                     == (c["channels"], c["train_episodes"])), None)
        if top and mine and top["predicted_success"] > (mine["predicted_success"] or 0.0):
            lines += ["", f"The extrapolation favours channels {top['channels']} with {top['train_episodes']} "
                      f"episodes instead (predicted {fmt(top['predicted_success'])} at {top['steps_in_budget']} "
                      "steps)."]
    lines += ["", f"![planning success and foresight against compute]({res['plot_link']})"]
    return "\n".join(lines) + "\n"


def plot(res: dict, path: Path) -> None:
    """Planning success, Table 1 improvement, object-pushed-by-object foresight error and motion ratio
    (15 steps) against compute; a line per width and data size through its step budgets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("planning_success", "planning success (T1, T2 mean; bars: ± 1 standard error)"),
              ("table1_improvement_px", "Table 1 improvement (px)"),
              ("object_step15_px", "foresight error, object pushed by object, 15 steps (px)"),
              ("object_motion_ratio_step15", "predicted / true motion, object pushed by object, 15 steps")]
    done = [r for r in res["cells"] if r["status"] == "finished"]
    widths = sorted({r["width"] for r in done})
    sizes = sorted({r["train_episodes"] for r in done})
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5))
    for ax, (key, title) in zip(axes.flat, panels, strict=True):
        for i, w in enumerate(widths):
            for j, n in enumerate(sizes):
                pts = sorted((r["compute"], measures(r)[key], r.get("planning_success_se") or 0.0) for r in done
                             if (r["width"], r["train_episodes"]) == (w, n) and measures(r)[key] is not None)
                if pts:  # planning success with its binomial standard error
                    x, y, se = zip(*pts, strict=True)
                    ax.errorbar(x, y, yerr=se if key == "planning_success" else None, marker="o", capsize=3,
                                color=f"C{i}", label=f"width {w}, {n} ep.",
                                linestyle="-" if j == len(sizes) - 1 else "--")
        if not ax.lines:
            ax.text(0.5, 0.5, "not measured yet", transform=ax.transAxes, ha="center", color="gray")
        ax.set_xscale("log")
        ax.set_xlabel("compute: width² x steps")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    labelled = [ax for ax in axes.flat if ax.get_legend_handles_labels()[0]]
    if labelled:
        labelled[0].legend(fontsize=7)
    fig.suptitle("SNA scaling: width x data x steps (dashed: fewer episodes)", fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ---- the study ------------------------------------------------------------------------------------------
def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--widths", default="6x12,12x24,24x48", help="ConvLSTM widths (model.channels) A x B, "
                    "comma-separated (default: %(default)s)")
    ap.add_argument("--episodes", default="1500,all", help="training episodes per cell: the first N of the "
                    "dataset's training episodes (model.train_episodes), or all (default: %(default)s)")
    ap.add_argument("--steps", default="3000,9000", help="training budgets in optimiser steps (default: %(default)s)")
    ap.add_argument("--tasks", type=int, default=20, help="configurations of each of Table 1 and Table 2 per "
                    "cell (default: %(default)s, raised from 10 after the first two cells for the precision of a "
                    "success rate: 40 episodes per cell, standard error ~0.06 at 0.2; the first 10 are reused from "
                    "the cache)")
    ap.add_argument("--plans", type=int, default=None, help="MPC steps per episode (default: the suites' own, "
                    "15 on Table 1 and 10 on Table 2)")
    ap.add_argument("--data", default="runs/data/angled-2l-contact-3k.zarr", help="the pushing dataset, collected "
                    "with the contact placement (default: %(default)s)")
    ap.add_argument("--runs", default="runs/video_scaling", help="a checkpoint folder per cell and the episode "
                    "cache (default: %(default)s)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more overrides of the cpu "
                    "preset (e.g. train.threads=1 beside other work); not the grid's own keys")
    ap.add_argument("--workers", type=int, default=1, help="Ray workers for the planning episodes (1: in this "
                    "process); training runs in this process")
    ap.add_argument("--threads", type=int, default=None, help="torch threads of this process (default: torch's, "
                    "every core; the cpu preset trains on all of them)")
    ap.add_argument("--seed", type=int, default=0, help="the suites' seed (scenes and planner)")
    ap.add_argument("--budget-hours", type=float, default=4.0, help="the training budget the choice is made for "
                    "(default: %(default)s)")
    ap.add_argument("--out", default="results/video_scaling", help="the report, OUT.json and OUT.md")
    ap.add_argument("--plot", default="docs/video_scaling.png", help="the plot (default: %(default)s)")
    ap.add_argument("--report-only", action="store_true", help="write the report from the finished cells and "
                    "cached episodes; train and run nothing")
    ap.add_argument("--dry-run", action="store_true", help="print the cells, their state and the estimated cost; "
                    "run and write nothing")
    return ap


def main(argv: list[str] | None = None) -> dict | None:
    args = parser().parse_args(argv)
    try:
        return study(args)
    except VismpcError as exc:
        raise SystemExit(f"video_scaling: {exc}") from None


def study(args) -> dict | None:
    cells = parse_grid(args.widths, args.episodes, args.steps)
    sets = parse_sets(args.set)
    if bad := [k for k in sets if k in GRID_KEYS]:
        raise ConfigError(f"--set {bad[0]} is the grid's: use --widths, --episodes and --steps")
    if args.tasks < 1:
        raise ConfigError(f"--tasks must be >= 1, got {args.tasks}")
    settings = replace(QUICK, seed=args.seed, plans=args.plans)
    runs, data = Path(args.runs), Path(args.data)
    if not data.exists() and not args.dry_run:
        raise ConfigError(f"no dataset at {data}: collect it first (docs/visual_foresight.md: vismpc collect --env "
                          f"angled ... --set placement=contact --episodes 3000 --length 30 --out {data})")
    store = EpisodeStore.open(data) if data.exists() else None
    trainings = [cell_training(c, sets) for c in cells]
    n_train = len(split_store(store, trainings[0].model.val_fraction)[0]) if store is not None else None
    if n_train is not None and (over := [c for c in cells if c.episodes > n_train]):
        raise ConfigError(f"--episodes {over[0].episodes}: {data} has {n_train} training episodes")
    fingerprint = store.fingerprint() if store is not None else None
    records = [cell_record(t, fingerprint) for t in trainings]
    cache_path = runs / "episodes.jobs.jsonl"
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    start, trained, before = time.perf_counter(), [], set(JobCache(cache_path).results)

    def report() -> list[dict]:
        cache = JobCache(cache_path)
        return [cell_result(c, runs / c.name, cell_status(runs / c.name, rec), cache, args.tasks, settings, args.seed,
                            n_train) for c, rec in zip(cells, records, strict=True)]

    if args.dry_run:
        rows = report()
        cache = JobCache(cache_path)
        cached = [sum(job_key(j) in cache.results for jobs in cell_jobs(runs / r["name"], args.tasks, settings,
                                                                          args.seed).values() for j in jobs)
                  if r["status"] == "finished" else 0 for r in rows]
        est = estimate(cells, [(r["status"], r["steps_done"]) for r in rows], rows, args.tasks, settings, cached,
                       args.workers)
        for e in est:
            print(f"{e['cell']:32s} {e['status']:10s} {e['steps_done']:6d} steps done   "
                  f"train ~{e['train_s'] / 3600:6.2f} h   plan ~{e['eval_s'] / 3600:5.2f} h")
        total = sum(e["train_s"] + e["eval_s"] for e in est)
        print(f"costs from measured cells of the nearest width, else {reference()['source']}, scaled by width²")
        print(f"{len(cells)} cells; estimated {total / 3600:.1f} h to go (training "
              f"{sum(e['train_s'] for e in est) / 3600:.1f} h in this process, planning "
              f"{sum(e['eval_s'] for e in est) / 3600:.1f} h on {args.workers} worker(s))"
              + ("" if store is not None else f"; {data} does not exist yet"))
        return None

    if not args.report_only:
        for cell, training, record in zip(cells, trainings, records, strict=True):
            folder = runs / cell.name
            state, step = cell_status(folder, record)
            if state != "finished":
                print(f"video_scaling: {cell.name}: " + (f"resuming at step {step}" if step else "training"),
                      flush=True)
                folder.mkdir(parents=True, exist_ok=True)
                (folder / "cell.json").write_text(json.dumps(record, indent=1) + "\n")
                train_video(data, folder, training)
                trained.append(cell.name)
            jobs = [j for js in cell_jobs(folder, args.tasks, settings, args.seed).values() for j in js]
            cached = JobCache(cache_path).results
            if state != "finished" or any(job_key(j) not in cached for j in jobs):  # the report as it stands
                run_jobs(jobs, "cpu", args.workers, cache=cache_path)
                write(args, cells, report(), settings, n_train, trainings, trained, before, start, cache_path)
    return write(args, cells, report(), settings, n_train, trainings, trained, before, start, cache_path)


def write(args, cells, rows, settings, n_train, trainings, trained, before, start, cache_path) -> dict:
    """The JSON, Markdown and plot of the study as it stands."""
    model = trainings[0].model
    res = {"data": str(args.data), "n_train_episodes": n_train, "preset": PRESET,
           "model_size": f"{model.height}x{model.width}, horizon {model.horizon}, batch "
                         f"{trainings[0].train.batch_size}, {trainings[0].train.schedule} schedule",
           "grid": {"widths": args.widths, "episodes": args.episodes, "steps": args.steps},
           "overrides": args.set, "tasks": args.tasks, "seed": args.seed, "settings": asdict(settings),
           "runs": str(args.runs), "cache": str(cache_path), "plot": str(args.plot),
           "plot_link": os.path.relpath(Path(args.plot).resolve(), Path(args.out).resolve().parent),
           "cells": rows, "trends": trends(rows),
           "budget": budget_choice(rows, args.budget_hours),
           "ran": {"trained": trained, "episodes": len(set(JobCache(cache_path).results) - before),
                   "wall_s": round(time.perf_counter() - start, 1)}}
    res = stamp(res)
    write_report(args.out, res, markdown(res), echo=False)
    plot(res, Path(args.plot))
    return res


if __name__ == "__main__":
    main()
