"""Trajectory tracking of one demonstration (Keypoints into the Future §3.4 eq. 19, §4.4, Fig. 4/7,
Table 4): for each of the four scripted references (`vismpc.evaluate.tracking_tasks.REFERENCES`),
MPPI with the tracking cost over a receding window of H = 10, from `--trials` initial box poses
perturbed by up to ±4 cm in x and y and ±30° in yaw (trial 0: the demonstration's own start).
Success: the final pose within 3 cm and 30° of the demonstration's final pose.

Methods: SDS (the shipped top-down model, or `--sds DIR`) and, when `--gt3d DIR` is given (a GT-3D
dynamics checkpoint, `vismpc train gt3d`), the ground-truth 3-D point baseline. Trials run on Ray
workers. Writes results/trajectory_tracking.{json,md} and docs/trajectory_tracking.png (Fig. 7's
scatter plots: x and y offsets against the yaw offset, coloured by cost = Δpos/3 + Δangle/30).

    .venv/bin/python benchmarks/paper/trajectory_tracking.py [--trials 32] [--workers 2] [--gt3d GT3D_DYNAMICS_DIR]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from vismpc.evaluate.report import write_report
from vismpc.evaluate.tracking_tasks import REFERENCES, perturbations
from vismpc.parallel import parallel_map

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


class TrackingRunner:
    """One worker: the top-down env, the model, the recorded demonstrations; `runner((ref, k))`."""

    def __init__(self, method: str, path: str, samples: int, seed: int, trials: int) -> None:
        import torch

        from vismpc.envs import make_env
        from vismpc.evaluate.keypoints_push import KeypointModelFactory, gt3d_factory
        from vismpc.evaluate.tracking_tasks import record_demonstration
        from vismpc.mpc import wrap_env

        torch.set_num_threads(1)
        base = make_env("top-down")
        if method == "GT-3D":
            factory = gt3d_factory(path)
        else:
            folder = Path(path)
            factory = KeypointModelFactory(folder / "dynamics", folder / "keypoints", folder / "descriptors", "bf16")
        self.env = wrap_env(base, factory.ground_truth)
        self.model = factory(base)
        self.demos = {name: record_demonstration(self.env, name) for name in REFERENCES}
        self.offsets = perturbations(trials, seed)
        self.samples, self.seed = samples, seed

    def __call__(self, job):
        from vismpc.evaluate.tracking_tasks import track
        from vismpc.mpc import KEYPOINT

        name, k = job
        settings = KEYPOINT.with_planner("mppi", {"samples": self.samples})
        return track(self.env, self.model, self.demos[name], self.offsets[k], settings, seed=self.seed + k)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=32)
    parser.add_argument("--sds", default=str(ROOT / "assets" / "demo" / "top-down-sds"))
    parser.add_argument("--gt3d", default=None)
    parser.add_argument("--samples", type=int, default=1000, help="MPPI samples (the paper's N)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "trajectory_tracking")
    args = parser.parse_args()
    start = time.time()
    methods = {"SDS": args.sds, **({"GT-3D": args.gt3d} if args.gt3d else {})}
    jobs = [(name, k) for name in REFERENCES for k in range(args.trials)]
    report = {"trials": args.trials, "seed": args.seed, "mppi_samples": args.samples, "workers": args.workers,
              "gt3d": args.gt3d, "machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "methods": {}}
    for method, path in methods.items():
        t0 = time.time()
        make = lambda m=method, p=path: TrackingRunner(m, p, args.samples, args.seed, args.trials)
        results = parallel_map(make, jobs, args.workers, progress=f"tracking {method}")
        rows = {}
        for name in REFERENCES:
            mine = [r for r in results if r.reference == name]
            ok = [r for r in mine if r.success]
            rows[name] = {"success_rate": float(np.mean([r.success for r in mine])), "trials": len(mine),
                          "pos_cm": float(np.mean([r.final_cm for r in ok])) if ok else None,
                          "angle_deg": float(np.mean([r.final_deg for r in ok])) if ok else None,
                          "trials_detail": [asdict(r) for r in mine]}
        report["methods"][method] = {"references": rows, "wall_s": round(time.time() - t0, 1)}
    report["wall_s"] = round(time.time() - start, 1)
    write_report(args.out, stamp(report), markdown(report))
    scatter(report, ROOT / "docs" / "trajectory_tracking.png")


def markdown(report: dict) -> str:
    lines = ["# Trajectory tracking of one demonstration (keypoint paper §3.4, Fig. 7, Table 4)", "",
             f"{report['trials']} trials per reference (box offsets up to ±4 cm, ±30°; trial 0 unperturbed), MPPI "
             f"{report['mppi_samples']} samples, H = 10; success within 3 cm and 30° of the demonstration's end. "
             "pos / angle: means over the successful trials (as the paper's Table 4).", "",
             "| method | reference | success rate | pos (cm) | angle (°) |", "| --- | --- | --- | --- | --- |"]
    fmt = lambda v: "–" if v is None else f"{v:.2f}"
    for method, m in report["methods"].items():
        for name, row in m["references"].items():
            lines.append(f"| {method} | {name} | {row['success_rate']:.2f} | {fmt(row['pos_cm'])} | "
                         f"{fmt(row['angle_deg'])} |")
    walls = ", ".join(f"{m} {v['wall_s']:.0f} s" for m, v in report["methods"].items())
    lines += ["", f"Wall time {report['wall_s']:.0f} s ({walls}) on {report.get('machine', 'this machine')} with "
              f"{report.get('workers', '?')} worker(s); rerun with "
              f"`.venv/bin/python benchmarks/paper/trajectory_tracking.py --trials {report['trials']} "
              f"--samples {report['mppi_samples']}" + (f" --gt3d {report['gt3d']}" if report.get("gt3d") else "")
              + "`."]
    return "\n".join(lines) + "\n"


def scatter(report: dict, path: Path) -> None:
    """Fig. 7: per method and reference, x offset (top) and y offset (bottom) against the yaw offset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(report["methods"])
    fig, axes = plt.subplots(2 * len(methods), len(REFERENCES), figsize=(3.2 * len(REFERENCES), 5.6 * len(methods)),
                             squeeze=False, constrained_layout=True)
    for i, method in enumerate(methods):
        for j, name in enumerate(REFERENCES):
            trials = report["methods"][method]["references"][name]["trials_detail"]
            off = np.array([t["offset"] for t in trials])
            cost = np.clip([t["cost"] / 2 for t in trials], 0, 1)  # 1 = twice the success threshold or worse
            for row, axis in ((0, "x"), (1, "y")):
                ax = axes[2 * i + row, j]
                sc = ax.scatter(off[:, 2], off[:, row], c=cost, cmap="viridis", vmin=0, vmax=1, s=30,
                                edgecolors=["k" if t["success"] else "r" for t in trials])
                ax.set_xlabel("yaw offset (°)")
                ax.set_ylabel(f"{axis} offset (cm)")
                ax.set_title(f"{method}: {name}", fontsize=9)
    fig.colorbar(sc, ax=axes, shrink=0.6, label="cost = (Δpos/3 + Δangle/30) / 2, clipped; red edge: failure")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
