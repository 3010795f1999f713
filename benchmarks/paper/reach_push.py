"""Planning from anywhere (issue 41): the paper's CEM against iCEM and iCEM + the reach term, on the
Visual Foresight Table 1 tasks (`pushing`: the pusher placed 2-4 cm from the object) and on the
`anywhere` suite (the scene as `env.reset` makes it, the pusher wherever it starts; a user's click).

Run (SNA, the shipped checkpoint; resumable, every finished episode cached):
    nice -n 10 python benchmarks/paper/reach_push.py --workers 2

Rows: `cem` is the paper's (200 samples, 10 elites, 3 iterations, horizon 5 blocks x 3 steps, eq. 5);
`icem` is iCEM (100 -> 80 -> 64 samples, beta 2, 30 % elites kept) with the same cost; `icem_reach`
adds the reach term (ours, weight 1: `vismpc.costs.reach_cost`); `icem_reach_retrying` also re-finds the
designated pixel with the registration network before every plan (VF §5.2). Per row and suite: `touched`
(fraction of episodes whose object moved >= 1 cm), `halved` and `success` (final true distance
<= 1/2 and <= 1/3 of the start), `gain_px` (start - final distance, 64x64 image), `rollouts_per_step`
(model rollouts per MPC step), `plan_s`. The `cem` row on `pushing` is the Table 1 run's
(`results/video_push.json`, its cache): those episodes were recorded before the object's motion
was, so their `touched` is the proxy |start - final distance| >= 1 px (marked). Writes
results/reach_push.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from vismpc.device import resolve_device, resolve_precision
from vismpc.evaluate.report import write_report
from vismpc.evaluate.video_push import (
    PLANNER_ROWS,
    JobCache,
    add_precision_option,
    job_key,
    run_jobs,
    suite_jobs,
)
from vismpc.metrics import mean_std
from vismpc.mpc import PlanSettings
from vismpc.viz import write_gif

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import machine, stamp  # noqa: E402

CEM = PlanSettings()  # the paper's (VF §6 via its predecessors)
ROWS = {"cem": CEM, **{name: replace(CEM, **changes) for name, changes in PLANNER_ROWS.items()}}
# added after the icem_reach row's anywhere run, whose failures went with the propagated pixel's drift (tracking
# error 13-22 px in the 5 episodes that ended farther than they started): the same with retrying (VF §5.2),
# the registration network re-finding the pixel in the start image before every plan
ROWS["icem_reach_retrying"] = replace(ROWS["icem_reach"], tracker="registration",
                                      registration="assets/demo/registration-angled")
SUITES = ("pushing", "anywhere")
TABLE1_CACHE = "runs/cache/video_push_full.jobs.jsonl"  # the Table 1 run's episodes (the cem row on pushing)


def summarize(results, settings: PlanSettings) -> dict:
    """The row's figures over its finished episodes."""
    start = np.array([r.start_dist_px[0] for r in results])
    final = np.array([r.final_dist_px[0] for r in results])
    measured = all(r.moved_cm is not None for r in results)
    touched = [r.moved_cm >= 1.0 for r in results] if measured else list(np.abs(start - final) >= 1.0)
    rollouts = [n for r in results for n in (r.rollouts or [])]
    times = [t for r in results for t in r.plan_times_s]
    return {"n": len(results), "touched": float(np.mean(touched)), "touched_measured": measured,
            "halved": float(np.mean(final <= start / 2)), "success": float(np.mean(final <= start / 3)),
            "gain_px": mean_std(start - final), "start_px": mean_std(start), "final_px": mean_std(final),
            "rollouts_per_step": float(np.mean(rollouts)) if rollouts else settings.population * settings.iterations,
            "rollouts_counted": bool(rollouts), "plan_s": mean_std(times),
            "tasks": [{"start": s, "final": f, "moved_cm": r.moved_cm}
                      for s, f, r in zip(start, final, results, strict=True)]}


def markdown(res: dict) -> str:
    lines = [f"# Planning from anywhere: CEM, iCEM, iCEM + reach (SNA, {res['n']} tasks per suite)", "",
             f"Machine: {res['machine_name']}; {res['precision']} rollouts (the Table 1 "
             "CEM row: fp32). `cem` is the paper's planner and cost; `icem`, `icem_reach` and "
             "`icem_reach_retrying` (+ the registration network re-finding the pixel before every plan) are ours. "
             "Distances in pixels of the 64x64 image from projected ground truth. success: final distance "
             "<= 1/3 of the start; halved: <= 1/2; touched: the object moved >= 1 cm.", ""]
    for suite in SUITES:
        lines += [f"## {suite}", "", "| row | n | touched | halved | success | gain (px) | start (px) | "
                  "rollouts / step | plan time / step (s) |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for name, row in res["suites"][suite].items():
            mark = "" if row["touched_measured"] else " (proxy)"
            lines.append(f"| {name} | {row['n']} | {row['touched']:.2f}{mark} | {row['halved']:.2f} | "
                         f"{row['success']:.2f} | {row['gain_px'][0]:.2f} ± {row['gain_px'][1]:.2f} | "
                         f"{row['start_px'][0]:.1f} | {row['rollouts_per_step']:.0f} | "
                         f"{row['plan_s'][0]:.2f} ± {row['plan_s'][1]:.2f} |")
        lines += [f"\n{name}: {row['from']}." for name, row in res["suites"][suite].items() if "from" in row]
        lines.append("")
    lines += ["## Goals (issue 41)", "", *[f"- {g}" for g in res["goals"]], ""]
    return "\n".join(lines)


def goals(suites: dict) -> list[str]:
    """The issue's goals, tested on the rows that finished."""
    out = []
    any_rows = {k: v for k, v in suites["anywhere"].items() if v["n"]}
    if any_rows:
        best = max(any_rows, key=lambda k: (any_rows[k]["success"], any_rows[k]["gain_px"][0]))
        b = any_rows[best]
        ok = b["touched"] >= 0.9 and b["halved"] >= 0.7
        out.append(f"anywhere, best row ({best}) touched >= 0.9 and halved >= 0.7: {'holds' if ok else 'does not hold'}"
                   f" (touched {b['touched']:.2f}, halved {b['halved']:.2f}, n = {b['n']})")
    push = suites["pushing"]
    if push.get("cem", {}).get("n") and push.get("icem", {}).get("n"):
        c, i = push["cem"], push["icem"]
        se = (c["gain_px"][1] ** 2 / c["n"] + i["gain_px"][1] ** 2 / i["n"]) ** 0.5
        match = i["gain_px"][0] >= c["gain_px"][0] - se
        ratio = i["rollouts_per_step"] / c["rollouts_per_step"]
        out.append(f"pushing, icem's gain within one standard error of cem's with <= 0.5x its rollouts: "
                   f"{'holds' if match and ratio <= 0.5 else 'does not hold'} (gain {i['gain_px'][0]:.2f} vs "
                   f"{c['gain_px'][0]:.2f} px, s.e. {se:.2f}; rollouts {ratio:.2f}x)")
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sna", default="assets/demo/sna-angled", help="the SNA checkpoint (the Table 1 row's)")
    ap.add_argument("--n", type=int, default=20, help="tasks per suite")
    ap.add_argument("--rows", default=",".join(ROWS), help=f"rows to run, in this order (of {', '.join(ROWS)})")
    ap.add_argument("--suites", default=",".join(SUITES), help="suites to run")
    ap.add_argument("--workers", type=int, default=1, help="Ray workers (1: in this process)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--cache", default="runs/cache/reach_push.jobs.jsonl", help="finished episodes (resumable)")
    ap.add_argument("--report-only", action="store_true", help="write the report from the caches, run nothing")
    ap.add_argument("--gif", default=None, help="also write this GIF: `icem_reach` on the first task of the anywhere "
                    "suite run with seed 1 (a scene no table uses), real image | prediction | heatmap")
    ap.add_argument("--out", default="results/reach_push")
    add_precision_option(ap)
    args = ap.parse_args(argv)
    rows, suites = args.rows.split(","), args.suites.split(",")
    if args.gif:
        settings = replace(ROWS["icem_reach"], precision=args.precision)
        result = run_jobs(suite_jobs("anywhere", args.sna, 1, settings, seed=1, gif=True), args.device)[0]
        write_gif(args.gif, result.frames, fps=4)
        print(f"{args.gif}: {result.start_dist_px[0]:.1f} -> {result.final_dist_px[0]:.1f} px, object moved "
              f"{result.moved_cm:.1f} cm")
        return
    start = time.perf_counter()
    m = machine()
    gpu = f"GPU {m['gpu']}" if m["gpu"] else "no GPU"
    res = {"n": args.n, "checkpoint": args.sna, "machine_name": f"{m['cpu']}, {m['cores']} cores, {gpu}",
           "precision": resolve_precision(args.precision, resolve_device(args.device)),
           "rows": {k: asdict(v) for k, v in ROWS.items()}, "suites": {s: {} for s in SUITES}}
    for suite in SUITES:
        for name in ROWS:
            settings = replace(ROWS[name], precision=args.precision)
            cache = args.cache
            if (name, suite) == ("cem", "pushing"):  # the Table 1 run's episodes, as it ran them (compiled, fp32)
                settings, cache = replace(settings, compile=True, precision="fp32"), TABLE1_CACHE
            jobs = suite_jobs(suite, args.sna, args.n, settings)
            if not args.report_only and name in rows and suite in suites:
                print(f"{suite} / {name}", flush=True)
                run_jobs(jobs, args.device, args.workers, cache=cache)
            store = JobCache(cache).results
            done = [store[k] for k in (job_key(j, args.device) for j in jobs) if k in store]
            res["suites"][suite][name] = summarize(done, settings) if done else {"n": 0}
            if done and cache == TABLE1_CACHE:
                res["suites"][suite][name]["from"] = ("the Table 1 run (results/video_push.json): fp32 compiled "
                                                      "rollouts in an earlier session, its plan times under that "
                                                      "run's load")
    res["suites"] = {s: {k: v for k, v in rows_.items() if v["n"]} for s, rows_ in res["suites"].items()}
    res["goals"] = goals(res["suites"])
    res["wall_s"] = time.perf_counter() - start
    out = Path(args.out)
    res = stamp(res)
    write_report(out, res, markdown(res))


if __name__ == "__main__":
    main()
