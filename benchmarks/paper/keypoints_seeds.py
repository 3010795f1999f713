"""Keypoints into the Future, Table 1 over training seeds (issue 45, part 2): is a method's gap to GT-3D larger
than what retraining the same configuration moves?

    nice -n 19 python benchmarks/paper/keypoints_seeds.py                      # top-down, GT-3D and SDS, 3 seeds
    python benchmarks/paper/keypoints_seeds.py --task top-down --methods GT-3D,SDS --seeds 0,1,2 --pairs 200
    python benchmarks/paper/keypoints_seeds.py --report-only                   # the tables from what finished

Each training seed N is `benchmarks/paper/keypoints_push.py --train-seed N` (`KeypointsPushSuite.train_seed`):
the same data (seed 0's collection, `runs/data/<task>.zarr`), the same init/goal pairs and planner seeds, every
model retrained (descriptors, the keypoint selection, dynamics) into `runs/models/<task>-trainseed<N>/`. A
stopped run resumes: finished models and each method's finished closed-loop results are cached there
(`keypoints_suite.run_suite`). Per method: each seed's mean final position / angle error over the pairs, the
mean and std over seeds, and the paired difference to GT-3D seed by seed (the same pairs, so what differs is
the training). Writes results/keypoints_seeds.{json,md}.

Time (2-core AMD EPYC, from the full top-down table's parts): ~80 min per seed for GT-3D + SDS at 200 pairs
(descriptors 13 min, each dynamics ~10 min, the closed loop ~20 min per method on two workers).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from vismpc.evaluate.keypoints_suite import PAPER_TABLE1, SUITE_METHODS, KeypointsPushSuite, run_suite
from vismpc.evaluate.report import write_report

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

REFERENCE = "GT-3D"


def models_dir(task: str, seed: int, root: Path = Path("runs")) -> Path:
    return root / "models" / f"{task}-trainseed{seed}"


def summarise(per_seed: dict[int, dict], methods: list[str]) -> dict:
    """{seed: report} -> per method the seeds' values, mean and std (over seeds, ddof 1), and the paired
    difference to GT-3D's."""
    out = {}
    for m in methods:
        seeds = [s for s in per_seed if m in per_seed[s]["methods"]]
        if not seeds:
            continue
        row = {"seeds": seeds}
        for metric in ("pos_cm", "angle_deg", "success_rate"):
            v = np.array([per_seed[s]["methods"][m][metric] for s in seeds])
            row[metric] = {"per_seed": v.round(3).tolist(), "mean": float(v.mean()),
                           "std": float(v.std(ddof=1)) if len(v) > 1 else None}
        paired = [s for s in seeds if REFERENCE in per_seed[s]["methods"]]
        if m != REFERENCE and paired:
            for metric in ("pos_cm", "angle_deg"):
                d = np.array([per_seed[s]["methods"][m][metric] - per_seed[s]["methods"][REFERENCE][metric]
                              for s in paired])
                row[f"minus_gt3d_{metric}"] = {"per_seed": d.round(3).tolist(), "mean": float(d.mean()),
                                               "std": float(d.std(ddof=1)) if len(d) > 1 else None}
        out[m] = row
    return out


def markdown(result: dict) -> str:
    def ms(x, d=2):
        return f"{x['mean']:.{d}f}" + ("" if x["std"] is None else f" ± {x['std']:.{d}f}")

    task, paper = result["task"], PAPER_TABLE1.get(result["task"], {})
    lines = [f"# Keypoints into the Future over training seeds: {task}\n",
             f"{result['n_pairs']} init/goal pairs (the same for every seed), {result['mpc_steps']} MPC steps; "
             f"training seeds {result['seeds']} (mean ± std over seeds). Paired: the method minus GT-3D on the "
             "same seed.\n",
             "| method | seeds | position (cm) | angle (deg) | success | − GT-3D position | − GT-3D angle "
             "| per seed (cm / deg) | paper |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m, r in result["methods"].items():
        per = ", ".join(f"{p:.2f} / {a:.2f}" for p, a in zip(r["pos_cm"]["per_seed"], r["angle_deg"]["per_seed"],
                                                              strict=True))
        dp, da = r.get("minus_gt3d_pos_cm"), r.get("minus_gt3d_angle_deg")
        ref = paper.get(m)
        lines.append(f"| {m} | {len(r['seeds'])} | {ms(r['pos_cm'])} | {ms(r['angle_deg'])} | "
                     f"{ms(r['success_rate'])} | {'–' if dp is None else ms(dp)} | {'–' if da is None else ms(da)} | "
                     f"{per} | {'–' if ref is None else f'{ref[0]:.2f} / {ref[1]:.2f}'} |")
    lines.append(f"\nTraining time per seed: {result['train_s']}.\n")
    lines.append(f"Rerun: `{result.get('command', 'python benchmarks/paper/keypoints_seeds.py')}`\n")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="top-down", help="a keypoints-push task (default %(default)s)")
    ap.add_argument("--methods", default=f"{REFERENCE},SDS", help="comma-separated (default %(default)s)")
    ap.add_argument("--seeds", default="0,1,2", help="training seeds (default %(default)s)")
    ap.add_argument("--pairs", type=int, default=200, help="init/goal pairs (default %(default)s)")
    ap.add_argument("--workers", type=int, default=2, help="Ray workers (default %(default)s)")
    ap.add_argument("--out", type=Path, default=Path("results/keypoints_seeds"))
    ap.add_argument("--root", type=Path, default=Path("runs"), help="where each seed's models and closed-loop "
                    "results go, ROOT/models/<task>-trainseed<N>/ (default %(default)s; a folder kept in git "
                    "survives a change of machine)")
    ap.add_argument("--report-only", action="store_true", help="report the seeds whose every method has "
                    "finished (nothing is trained or run)")
    a = ap.parse_args()
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in SUITE_METHODS]
    if unknown:
        ap.error(f"unknown methods {unknown}: choose from {', '.join(SUITE_METHODS)}")
    try:
        seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--seeds takes comma-separated integers, got {a.seeds!r}")
    per_seed, train_s = {}, {}
    for seed in seeds:
        suite = KeypointsPushSuite(task=a.task, n_pairs=a.pairs, methods=tuple(methods), train_seed=seed,
                                   models_dir=str(models_dir(a.task, seed, a.root)), workers=a.workers)
        if a.report_only:
            finished = suite.models_path / "results"
            if not all((finished / f"{m}.json").is_file() for m in suite.methods):
                print(f"seed {seed}: not finished, left out")
                continue
        report = run_suite(suite, a.root / "keypoints_seeds" / f"{a.task}-trainseed{seed}")
        per_seed[seed] = report
        train_s[seed] = report["training"]
    if not per_seed:
        sys.exit("error: no seed has finished yet (run without --report-only)")
    first = next(iter(per_seed.values()))
    result = stamp({"task": a.task, "n_pairs": a.pairs, "mpc_steps": first["mpc_steps"], "seeds": list(per_seed),
                    "methods": summarise(per_seed, methods), "train_s": train_s,
                    "per_seed": {s: r["methods"] for s, r in per_seed.items()}})
    write_report(a.out, result, markdown(result))
    print(a.out.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
