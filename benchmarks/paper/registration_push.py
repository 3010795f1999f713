"""Visual Foresight with retrying (§5.2, §8.2, Table 3; Appendix A.0.1): how the designated pixel is
found before each plan decides whether long pushes succeed.

Rows, all through the same closed loop (`vismpc.evaluate.video_push.run_task`, CEM through one SNA
model, expected-distance cost): `propagation` (the model's own prediction of what was executed,
prior work [29]), `mil` (OpenCV's MIL tracker on a box around the clicked pixel), `registration`
(the self-supervised registration network R to the start and the goal image, eq. 10 weights) and
`oracle` (the simulator's true pixel, the upper bound). Tasks are given as the paper's interface:
the designated pixel clicked in the start image, its goal in a goal image (the scene with the
object at its goal; propagation, MIL and the oracle use its goal pixel).

Table 3 in our sim: 15 short (15 cm) and 20 long (30 cm) pushes, 12 / 20 MPC steps (36 / 60 real
steps); success = the final designated pixel within `SUCCESS_PX` of the goal. The paper's threshold
is 15 px at 48x64; our image is 64x64 of a camera at ~1 px/cm, so the threshold scaled by the image
width stays 15 px (~15 cm): the short pushes start about at it, and the curve shows every threshold.
The simulated curve (Appendix A.0.1): `curve` tasks (paper-distance pushes, 20-30 px) run up to 120
real steps, the fraction within each distance threshold, for registration, propagation and oracle.

Configurations run on Ray workers and are cached one JSON line each (`--cache`), so a stopped run
resumes. Writes results/registration_push.{json,md} and, with the curve, registration_curve.png beside them.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from vismpc.device import PRECISIONS, resolve_device, resolve_precision
from vismpc.evaluate.report import write_report
from vismpc.evaluate.video_push import (
    PLANNER_ROWS,
    SUITE_PLANS,
    JobCache,
    add_precision_option,
    job_key,
    run_jobs,
    suite_jobs,
)
from vismpc.metrics import mean_std
from vismpc.mpc import QUICK, PlanSettings
from vismpc.viz import write_gif

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

MODES = {"quick": QUICK, "full": PlanSettings()}
SUCCESS_PX = 15.0
TABLE = {"short": ("push_15cm", 15), "long": ("push_30cm", 20)}
TABLE_ROWS = ("propagation", "mil", "registration", "oracle")
CURVE_ROWS = ("registration", "propagation", "oracle")
THRESHOLDS = np.arange(0.0, 30.5, 0.5)
PAPER = {"short": {"propagation": 0.83, "mil": 0.83, "registration": 0.83},  # Table 3 (real robot)
         "long": {"propagation": 0.20, "mil": 0.45, "registration": 0.66}}


def summarize(results) -> dict:
    final = np.array([r.final_dist_px[0] for r in results])
    start = np.array([r.start_dist_px[0] for r in results])
    track = np.array([r.tracking_error_px[0] for r in results])
    return {"success": round(float(np.mean(final <= SUCCESS_PX)), 3), "final_dist_px": mean_std(final),
            "start_dist_px": mean_std(start), "started_within_threshold": int(np.sum(start <= SUCCESS_PX)),
            "tracking_error_px": mean_std(track),
            "plan_time_s": mean_std([t for r in results for t in r.plan_times_s]),
            "final": final.round(3).tolist()}


def curve(final: list[float]) -> list[float]:
    """Fraction of tasks whose final distance is within each of `THRESHOLDS`."""
    f = np.asarray(final)
    return [round(float(np.mean(f <= t)), 4) for t in THRESHOLDS]


def plot_curve(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.6), dpi=120)
    for name, row in res["curve"]["rows"].items():
        ax.plot(res["curve"]["thresholds_px"], row["fraction_within"], label=name)
    ax.axvline(SUCCESS_PX, color="0.7", lw=0.8, ls="--")
    ax.set_xlabel("distance threshold (px, 64x64 image; ~1 cm each)")
    ax.set_ylabel("fraction of tasks within")
    ax.set_title(f"Retrying: {res['curve']['n']} pushes, up to {res['curve']['steps']} steps ({res['mode']})")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def markdown(res: dict) -> str:
    fmt = lambda ms: f"{ms[0]:.2f} ± {ms[1]:.2f}"  # noqa: E731
    planning = (f"; planning summed over all episodes {res['plan_time_total_s'] / 3600:.1f} h, cached ones included"
                if "plan_time_total_s" in res else "")
    lines = [f"# Visual Foresight with retrying ({res['mode']} mode, seed {res['seed']}, {res['wall_s']:.0f} s this "
             f"invocation on {res['device']}, {res['workers']} workers{planning})", "",
             f"Model {res['model']}; registration {res['registration']}. CEM {res['settings']['population']} samples x "
             f"{res['settings']['iterations']} iterations, {res['settings']['blocks']} blocks x "
             f"{res['settings']['repeat']} steps, {res.get('precision', 'fp32')} rollouts. "
             f"Success: final designated pixel within {SUCCESS_PX:.0f} px of "
             "the goal (the paper's 15 px at 48x64, scaled by image width to our 64x64; ~1 px/cm here). "
             "Distances from projected ground truth; unseen seeds (held-out shapes and colours).", ""]
    variants = sorted({n.partition("/")[2] for k in ("short", "long") if k in res for n in res[k]["rows"]} - {""})
    for v in variants:
        lines += [f"Rows `TRACKER/{v}` (ours, issue 41): the same closed loop with "
                  + ", ".join(f"{k} {val}" for k, val in PLANNER_ROWS[v].items())
                  + (" (iCEM 100 -> 80 -> 64 samples, 0.41x the paper's rollouts; reach: the pusher's predicted "
                     "pixel drawn to a spot behind the object)" if v == "icem_reach" else "")
                  + f"; {'torch.compile-d model core (cached apart)' if res.get('compile_variants') else 'eager'}.", ""]
    if res.get("rows_subset"):
        lines += [f"**Rows run**: only {', '.join(res['rows_subset'])} (`--rows`); the claims below test what "
                  "these rows can tell.", ""]
    if res.get("partial"):
        lines += ["**Partial**: written from the cache of a run still in progress; each section covers only the "
                  "tasks that every row has finished (n below), so the figures will change.", ""]
    for key, title in (("short", "Short pushes (15 cm)"), ("long", "Long pushes (30 cm)")):
        if key not in res:
            continue
        sec = res[key]
        lines += [f"## {title}: {sec['n']} tasks, {sec['plans']} MPC steps", "",
                  "| row | success | final dist. (px) | start dist. (px) | started within | tracking error (px) "
                  "| paper success |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for name, r in sec["rows"].items():
            paper = PAPER[key].get(name)
            lines.append(f"| {name} | {r['success']:.2f} | {fmt(r['final_dist_px'])} | {fmt(r['start_dist_px'])} "
                         f"| {r['started_within_threshold']} | {fmt(r['tracking_error_px'])} "
                         f"| {'-' if paper is None else f'{paper:.2f}'} |")
        lines.append("")
    if "curve" in res:
        c = res["curve"]
        lines += [f"## Threshold curve (Appendix A.0.1): {c['n']} tasks, up to {c['steps']} real steps, "
                  f"{c.get('precision', 'fp32')} rollouts", "",
                  "![curve](registration_curve.png)", "",
                  "| row | within 5 px | within 10 px | within 15 px | final dist. (px) |",
                  "| --- | --- | --- | --- | --- |"]
        idx = {t: int(np.argmin(np.abs(np.array(c["thresholds_px"]) - t))) for t in (5, 10, 15)}
        for name, r in c["rows"].items():
            lines.append(f"| {name} | " + " | ".join(f"{r['fraction_within'][idx[t]]:.2f}" for t in (5, 10, 15))
                         + f" | {fmt(r['final_dist_px'])} |")
        lines.append("")
    q = res.get("registration_quality", {})
    if "val_registration_px" in q:
        lines += ["## The registration network", "",
                  f"{q['checkpoint']}: {q.get('training')}. On held-out pairs of its training data (frames up to "
                  f"its max gap apart): an object's true point found {q['val_registration_px']:.2f} px from its true "
                  f"position in the other frame (not registering: {q['val_no_motion_px']:.2f} px); photometric loss "
                  f"{q['val_photometric']:.4f} (zero flow: {q['val_photometric_identity']:.4f}).", ""]
    lines += ["## The paper's claims, tested", ""] + [f"- {c}" for c in res["claims"]]
    return "\n".join(lines) + "\n"


def claims(res: dict) -> list[str]:
    if "long" not in res:
        return ["Not tested yet: no long push has been finished by every row."]
    long = res["long"]["rows"]
    s = {k: long[k]["success"] for k in long}
    t = {k: long[k]["tracking_error_px"][0] for k in long}
    out = []
    if set(TABLE_ROWS) <= set(s):
        out += [f"Long pushes: registration > MIL > propagation (paper 0.66 / 0.45 / 0.20): "
                f"{'holds' if s['registration'] > s['mil'] > s['propagation'] else 'does not hold'} here "
                f"({s['registration']:.2f} / {s['mil']:.2f} / {s['propagation']:.2f}; oracle {s['oracle']:.2f}; "
                f"end-of-episode tracking error {t['registration']:.2f} / {t['mil']:.2f} / {t['propagation']:.2f} "
                f"px).",
                f"Registration close to the oracle on long pushes: {s['registration']:.2f} vs {s['oracle']:.2f} "
                f"(gap {s['oracle'] - s['registration']:+.2f})."]
    for variant in sorted({n.partition("/")[2] for n in long} - {""}):
        v = {k: s.get(f"{k}/{variant}") for k in ("registration", "mil", "propagation", "oracle")}
        if None in v.values():
            continue
        out.append(f"With {variant} (ours): registration > MIL > propagation on long pushes: "
                   f"{'holds' if v['registration'] > v['mil'] > v['propagation'] else 'does not hold'} "
                   f"({v['registration']:.2f} / {v['mil']:.2f} / {v['propagation']:.2f}; oracle {v['oracle']:.2f}); "
                   f"registration >= 0.66 (issue 41's goal): "
                   f"{'holds' if v['registration'] >= 0.66 else 'does not hold'}.")
    if "short" in res:
        out.append("Short pushes: all comparable (paper 0.83 each): success "
                   + ", ".join(f"{k} {v['success']:.2f}" for k, v in res["short"]["rows"].items()) + ".")
    else:
        out.append("Short pushes: not measured yet.")
    if "curve" in res:
        rows = res["curve"]["rows"]
        area = {k: float(np.mean(v["fraction_within"])) for k, v in rows.items()}  # mean over 0-30 px
        i = int(np.argmin(np.abs(np.array(res["curve"]["thresholds_px"]) - SUCCESS_PX)))
        out.append(f"Threshold curve ({res['curve']['n']} tasks, up to {res['curve']['steps']} steps): within "
                   f"{SUCCESS_PX:.0f} px " + ", ".join(f"{k} {v['fraction_within'][i]:.2f}" for k, v in rows.items())
                   + "; mean fraction over the 0-30 px thresholds " + ", ".join(f"{k} {v:.2f}" for k, v in area.items())
                   + (f" (registration {area['registration'] - area['oracle']:+.2f} from the oracle, "
                      f"{area['registration'] - area['propagation']:+.2f} from propagation)."
                      if {"registration", "oracle", "propagation"} <= set(area) else "."))
    return out


def row_settings(base: PlanSettings, name: str, compile_variants: bool = False) -> PlanSettings:
    """A row's settings: `TRACKER` (the paper's CEM) or `TRACKER/VARIANT` (`PLANNER_ROWS`); with
    `compile_variants` the variant rows' model core is compiled (cached apart), the paper's rows as cached."""
    tracker, _, variant = name.partition("/")
    compiled = {"compile": True} if compile_variants and variant else {}
    return replace(base, tracker=tracker, **PLANNER_ROWS.get(variant, {}), **compiled)


def finished_tasks(rows: list[tuple[str, str]], jobs: list[list[tuple]], cache: Path,
                   device: str = "cpu") -> list[list[tuple]]:
    """The jobs of each section cut to the tasks that every row of it has in the cache."""
    done = set(JobCache(cache).results)
    keep = {}
    for (key, _), row in zip(rows, jobs, strict=True):
        ok = {i for i, j in enumerate(row) if job_key(j, device) in done}
        keep[key] = ok if key not in keep else keep[key] & ok
    return [[j for i, j in enumerate(row) if i in keep[key]] for (key, _), row in zip(rows, jobs, strict=True)]


def registration_quality(path: str) -> dict:
    """R's held-out figures on its own training data (`checkpoint_registration`), or, where that
    dataset is not on this machine, the ones its training recorded."""
    from vismpc.errors import VismpcError
    from vismpc.methods.video.registration import checkpoint_registration, load_registration
    from vismpc.train import describe_training

    try:
        return checkpoint_registration(path)
    except (VismpcError, OSError):
        meta = load_registration(path).meta
        return {"checkpoint": path, "training": describe_training(meta), "recorded_in_training": True,
                **{k: v for k, v in meta.get("metrics", {}).items() if isinstance(v, (int, float))}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="assets/demo/sna-angled", help="video model checkpoint (SNA)")
    ap.add_argument("--registration", default="assets/demo/registration-angled", help="registration checkpoint")
    ap.add_argument("--mode", choices=list(MODES), default="quick")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    add_precision_option(ap)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--ray-address", default=None)
    ap.add_argument("--curve-tasks", type=int, default=50, help="tasks of the threshold curve (0: skip it)")
    ap.add_argument("--curve-precision", choices=PRECISIONS, default=None, help="the curve's rollout precision "
                    "(default: --precision); the curve is its own experiment, so it may run in bf16 where the CPU "
                    "has it (2x faster CEM here) while the table extends an fp32 cache")
    ap.add_argument("--out", default="results/registration_push")
    ap.add_argument("--cache", default=None,
                    help="finished configurations (default runs/cache/<name of OUT>.jobs.jsonl)")
    ap.add_argument("--tasks", type=int, default=None, help="at most this many tasks per section (trying the "
                    "script; not the benchmark)")
    ap.add_argument("--plans", type=int, default=None, help="MPC steps per episode instead of the suites' "
                    "(trying the script; not the benchmark)")
    ap.add_argument("--gifs", default=None, help="folder for a GIF of each row's first long push (real image | "
                    "registration: the real image warped onto the start and the goal image | prediction | heatmaps)")
    ap.add_argument("--partial", action="store_true", help="run nothing: write the tables from the cache, each "
                    "section over the tasks that every row has finished (labelled partial)")
    ap.add_argument("--rows", default=None, help="run and report only these rows, comma-separated (e.g. the baselines "
                    "while R trains, or a second seed's new rows); the report names them and its claims test only "
                    "what they can tell")
    ap.add_argument("--planner-rows", default="", help="also the table's rows with our planners (issue 41), "
                    f"named TRACKER/VARIANT, comma-separated variants of {', '.join(PLANNER_ROWS)} (the paper's rows "
                    "unchanged)")
    ap.add_argument("--compile", action="store_true", help="torch.compile the video model's core (about 1.8x "
                    "faster CEM here after a minute's compile per worker; equal to eager within 1e-5; cached apart)")
    ap.add_argument("--compile-variants", action="store_true", help="torch.compile only the --planner-rows rows "
                    "(new, so cached apart anyway), the paper's rows read from their eager cache")
    args = ap.parse_args()
    base = replace(MODES[args.mode], seed=args.seed, registration=args.registration, plans=args.plans,
                   compile=args.compile, precision=args.precision)
    variants = [v for v in args.planner_rows.split(",") if v]
    if set(variants) - set(PLANNER_ROWS):
        ap.error(f"unknown planner rows {args.planner_rows}: choose from {', '.join(PLANNER_ROWS)}")
    names = [*TABLE_ROWS, *(f"{t}/{v}" for v in variants for t in TABLE_ROWS)]
    rows = [(key, name) for key in TABLE for name in names]
    rows += [("curve", name) for name in CURVE_ROWS] if args.curve_tasks > 0 else []
    if args.rows:
        wanted = set(args.rows.split(","))
        unknown = wanted - set(names)
        if unknown:
            ap.error(f"unknown rows {', '.join(sorted(unknown))}: choose from {', '.join(names)}")
        rows = [(key, name) for key, name in rows if name in wanted]
    count = lambda key: min(TABLE[key][1] if key in TABLE else args.curve_tasks, args.tasks or 10**9)  # noqa: E731
    curve_base = replace(base, precision=args.curve_precision or args.precision)
    jobs = [suite_jobs(TABLE[key][0] if key in TABLE else "curve", args.model, count(key),
                       row_settings(base if key in TABLE else curve_base, name, args.compile_variants), args.seed,
                       gif=args.gifs is not None and key == "long")
            for key, name in rows]
    cache = Path(args.cache or f"runs/cache/{Path(args.out).name}.jobs.jsonl")
    start = time.perf_counter()
    # run order: long pushes first, then short, then the curve; within each, task by task across the rows,
    # so a stopped run (resumed from the cache) has compared the rows on the same tasks
    priority = {"long": 0, "short": 1, "curve": 2}
    order = sorted(((priority[key], i, r) for r, ((key, _), row) in enumerate(zip(rows, jobs, strict=True))
                    for i in range(len(row))))
    if args.partial:
        jobs = finished_tasks(rows, jobs, cache, args.device)
        store = JobCache(cache)
        results = [store.results[job_key(j, args.device)] for row in jobs for j in row]
    else:
        flat = run_jobs([jobs[r][i] for _, i, r in order], args.device, args.workers, args.ray_address, cache=cache)
        by_job = {(r, i): result for (_, i, r), result in zip(order, flat, strict=True)}
        results = [by_job[(r, i)] for r, row in enumerate(jobs) for i in range(len(row))]
    res = {"mode": args.mode, "partial": args.partial, "seed": args.seed, "device": args.device,
           "workers": args.workers, "compile_variants": args.compile_variants,
           "wall_s": round(time.perf_counter() - start, 1), "model": args.model, "registration": args.registration,
           "settings": asdict(base), "success_px": SUCCESS_PX, "cache": str(cache),
           "precision": resolve_precision(base.precision, resolve_device(args.device)),
           "plan_time_total_s": round(sum(sum(r.plan_times_s) for r in results), 1)}
    k = 0
    for (key, name), row in zip(rows, jobs, strict=True):
        part, k = results[k:k + len(row)], k + len(row)
        if not part:
            continue
        if args.gifs and key == "long" and not args.partial:
            write_gif(Path(args.gifs) / f"retrying_long0_{name}.gif", part[0].frames, fps=4)
        kind = TABLE[key][0] if key in TABLE else "curve"
        plans = base.plans or SUITE_PLANS[kind]
        sec = res.setdefault(key, {"n": len(row), "plans": plans, "rows": {}})
        summary = summarize(part)
        if key == "curve":
            sec.update(steps=plans * base.repeat, thresholds_px=THRESHOLDS.tolist(),
                       precision=resolve_precision(curve_base.precision, resolve_device(args.device)))
            summary["fraction_within"] = curve(summary["final"])
        sec["rows"][name] = summary
    if args.rows:  # a part of the benchmark: its tables say so, and its claims test only the rows it has
        res["rows_subset"] = sorted(set(args.rows.split(",")))
    res["registration_quality"] = registration_quality(args.registration)
    res["claims"] = claims(res)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if "curve" in res:
        plot_curve(res, out.parent / "registration_curve.png")
    write_report(out, stamp(res), markdown(res))


if __name__ == "__main__":
    main()
