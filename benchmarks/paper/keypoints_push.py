"""Keypoints into the Future's simulated pushing benchmark (Table 1) in vismpc's MuJoCo scenes.

Run:  .venv/bin/python benchmarks/paper/keypoints_push.py [--task top-down] [--pairs 200 | --quick]
Writes results/keypoints_push.json and results/keypoints_push.md (and GIFs under runs/keypoints_push/).

CPU budget configuration (`vismpc.evaluate.keypoints_suite.KeypointsPushSuite`, every budget in
steps or epochs, so the figures do not depend on machine load): 500 random-policy trajectories x
40 steps, 1400 descriptor-training steps, 120 dynamics epochs per method with a cosine lr decay
(lr 1e-3, batch 512; paper: 1000 epochs at 1e-4), 1500 steps for the Transporter and for the
autoencoder; 200 init/goal pairs per task (--quick: 50), 30 MPC steps of MPPI (N=1000, M=3,
H=10) per pair with the final-latent L2 cost, the same pairs for every method (mugs, the category
task: trained on mug models 0-6, evaluated on the held-out 7-9 with goals at least 30 deg away,
the paper's larger rotations). Methods: GT-3D,
DS, SDS, WDS, WSDS by default; the Table 2 baselines on request (--methods ...,"Transporter 2D",
"Transporter 3D",Autoencoder). --merge adds or replaces tasks in an existing report, so tasks
can be run one at a time. --workers N (default 2) collects, trains the models (on a CPU; in three
phases of independent trainings: `keypoints_suite.training_phases`) and runs the closed-loop
episodes on N Ray actors (--ray-address: a cluster); the figures do not depend on N (each training
is seeded alone, pair i's planner from (seed, i)), only the times do.
Models, and each method's closed-loop results once it finishes, are cached under runs/models/<task>/
(delete it to retrain; a stopped run resumes at the method it was on). JSON shape:
{"tasks": {"<task>": {"mode", "task", "n_pairs", "seed", "wall_s", "avg_trajectory": {"pos_cm", "angle_deg"},
 "methods": {"GT-3D": {"pos_cm", "angle_deg", "success_rate", ...}, "DS": ..., "SDS": ..., ...}}, ...}}.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vismpc.envs.tasks import TASK_STARTS
from vismpc.evaluate.keypoints_suite import ALL_METHODS, KeypointsPushSuite, run_suite, train_suite, write_reports
from vismpc.methods.keypoints.keypoint_sets import SPATIAL_SELECTIONS, KeypointSetConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp_file  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", action="append", help="top-down (default), angled, occlusions, mugs; repeatable")
    p.add_argument("--pairs", type=int, default=200)
    p.add_argument("--quick", action="store_true", help="50 pairs, labelled quick")
    p.add_argument("--steps", type=int, default=30, help="MPC steps per pair")
    p.add_argument("--task-start", default="contact", choices=list(TASK_STARTS),
                   help="init state once the random pusher reaches the object (default) or right after reset")
    p.add_argument("--methods", default=",".join(ALL_METHODS))
    p.add_argument("--seed", type=int, default=0, help="the data, the init/goal pairs and the planners "
                   "(default %(default)s)")
    p.add_argument("--train-seed", type=int, default=None, help="every training and the keypoint selection "
                   "(default: --seed): the same configuration retrained on the same data and pairs; needs its "
                   "own --models-dir")
    p.add_argument("--precision", default="bf16", choices=["fp32", "bf16"])
    p.add_argument("--device", default="auto")
    p.add_argument("--out", type=Path, default=Path("results/keypoints_push"))
    p.add_argument("--merge", action="store_true", help="keep the other tasks already in <out>.json")
    p.add_argument("--workers", type=int, default=2,
                   help="Ray workers for collection, training and episodes (1: in process)")
    p.add_argument("--ray-address", default=None, help="run the workers on this Ray cluster")
    p.add_argument("--dynamics-epochs", type=int, default=KeypointsPushSuite.dynamics_epochs,
                   help="epochs of each method's dynamics (cosine decay from 1e-3; paper: 1000 at 1e-4); "
                   "another budget needs its own --models-dir")
    p.add_argument("--autoencoder-steps", type=int, default=KeypointsPushSuite.autoencoder_steps,
                   help="joint steps of the Autoencoder baseline (batch 8; ~0.9 epochs at the default); another "
                   "budget needs its own --models-dir")
    p.add_argument("--autoencoder-patience", type=int, default=0, help="stop the Autoencoder's training once this "
                   "many evaluations (250 steps each) in a row have not improved its held-out loss, "
                   "--autoencoder-steps the most (default 0: the whole budget); needs its own --models-dir")
    p.add_argument("--selection", default="confidence", choices=list(SPATIAL_SELECTIONS),
                   help="how SDS / WSDS choose their keypoints among the candidates: the paper's (most confident, "
                   "min separation apart) or ours (farthest point among the more confident half); spread needs "
                   "its own --models-dir")
    p.add_argument("--image-size", type=int, default=KeypointsPushSuite.image_size,
                   help="camera images (height = width) of the data and the evaluation; another than 64 collects "
                   "and trains its own (runs/data/<task>-<N>px.zarr, runs/models/<task>-<N>px)")
    p.add_argument("--train-only", action="store_true", help="collect and train what the methods need, then stop "
                   "(no closed loop, no report): e.g. to measure the keypoints before the planning runs")
    p.add_argument("--models-dir", default=None, help="where models and finished results are cached "
                   "(default runs/models/<task>; one task only); the dataset stays runs/data/<task>.zarr")
    a = p.parse_args()
    if a.models_dir and len(a.task or ["top-down"]) > 1:
        p.error("--models-dir holds one task's models: give one --task")
    if a.train_seed is not None and not a.models_dir:
        p.error("--train-seed trains other models: give them their own --models-dir")
    if a.selection != "confidence" and not a.models_dir:
        p.error("--selection spread trains other SDS / WSDS models: give them their own --models-dir")
    reports = []
    for task in a.task or ["top-down"]:
        suite = KeypointsPushSuite(task=task, n_pairs=50 if a.quick else a.pairs, mpc_steps=a.steps,
                                   task_start=a.task_start, methods=tuple(a.methods.split(",")), seed=a.seed,
                                   train_seed=a.train_seed, precision=a.precision, device=a.device,
                                   workers=a.workers,
                                   ray_address=a.ray_address, dynamics_epochs=a.dynamics_epochs,
                                   autoencoder_steps=a.autoencoder_steps,
                                   autoencoder_patience=a.autoencoder_patience, models_dir=a.models_dir,
                                   image_size=a.image_size,
                                   keypoints=KeypointSetConfig(selection=a.selection))
        if a.train_only:
            for method, paths in train_suite(suite)[2].items():
                print(f"{task} {method}: {', '.join(f'{k} {v}' for k, v in paths.items())}")
            continue
        reports.append(run_suite(suite, Path("runs/keypoints_push") / task))
    if a.train_only:
        return
    write_reports(reports, a.out, merge=a.merge)
    stamp_file(a.out.with_suffix(".json"))
    print(a.out.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
