"""How well each keypoint selection tracks the object: DS, the paper's SDS (confidence only) and
vismpc's SDS (confidence among the most rigid half of the candidates).

Run:  .venv/bin/python benchmarks/paper/keypoint_tracking.py [--task top-down --task angled]
after benchmarks/paper/keypoints_push.py has trained the task's descriptors (runs/models/<task>/descriptors)
on its dataset (runs/data/<task>.zarr). Writes results/keypoint_tracking.{json,md}.

Tracking error (`vismpc.evaluate.keypoints_push.tracking_error_cm`): each keypoint's median
distance, in cm, from a fixed point of the object (simulator pose, for evaluation only) over every
`--stride`-th frame of the dataset. JSON: {"tasks": {task: {selection: {"median_cm", "max_cm",
"per_keypoint_cm"}}}, "frames": {task: n}, "wall_s"}.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from vismpc.data.store import EpisodeStore
from vismpc.errors import ConfigError
from vismpc.evaluate.keypoints_push import tracking_error_cm
from vismpc.evaluate.report import write_report
from vismpc.methods.keypoints.descriptors import load_descriptor_net
from vismpc.methods.keypoints.keypoint_sets import (
    KeypointSetConfig,
    build_reference_descriptors,
    camera_dict,
    localize_frames,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

SELECTIONS = {"DS": ("DS", KeypointSetConfig()),
              "SDS (paper: confidence only)": ("SDS", KeypointSetConfig(rigid_fraction=1.0)),
              "SDS (vismpc: most rigid half)": ("SDS", KeypointSetConfig())}


def task_tracking(task: str, stride: int) -> tuple[dict, int]:
    """{selection: summary} for one task's dataset and descriptors, and the number of frames scored."""
    data, desc = Path(f"runs/data/{task}.zarr"), Path(f"runs/models/{task}/descriptors")
    if not (desc / "model.safetensors").exists():
        raise ConfigError(f"{desc} not found: run benchmarks/paper/keypoints_push.py --task {task} first")
    store = EpisodeStore.open(data)
    net, cfg = load_descriptor_net(desc, "cpu")
    eta = float(cfg.get("train", {}).get("eta", 1.0))
    camera = store.camera_names[0]
    frames = np.arange(0, store.n_steps, stride)
    rgb, depth = store.array(f"rgb/{camera}")[frames], store.array(f"depth/{camera}")[frames]
    pose = store.array("object_pose")[frames, 0].astype(np.float64)
    out = {}
    for name, (method, config) in SELECTIONS.items():
        ref = build_reference_descriptors(net, store, camera, method, eta, config, progress=True)
        world, _ = localize_frames(net, ref, rgb, depth, camera_dict(store, camera), progress=True)
        err = tracking_error_cm(world.astype(np.float64), pose)
        out[name] = {"median_cm": float(np.median(err)), "max_cm": float(err.max()),
                     "per_keypoint_cm": [round(float(e), 3) for e in err]}
    return out, len(frames)


def markdown(result: dict) -> str:
    lines = ["# Keypoint tracking error per selection", "",
             f"Median over keypoints of each keypoint's median distance from a fixed object point, every "
             f"{result['stride']}th dataset frame ({result['wall_s'] / 60:.1f} min on CPU).", "",
             "| task | selection | median, cm | worst keypoint, cm |", "|---|---|---|---|"]
    for task, rows in result["tasks"].items():
        lines += [f"| {task} | {name} | {r['median_cm']:.2f} | {r['max_cm']:.2f} |" for name, r in rows.items()]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", action="append", help="top-down (default), angled, occlusions; repeatable")
    p.add_argument("--stride", type=int, default=5, help="score every stride-th frame")
    p.add_argument("--out", type=Path, default=Path("results/keypoint_tracking"))
    a = p.parse_args()
    torch.manual_seed(0)
    start, result = time.perf_counter(), {"tasks": {}, "frames": {}, "stride": a.stride}
    for task in a.task or ["top-down"]:
        result["tasks"][task], result["frames"][task] = task_tracking(task, a.stride)
    result["wall_s"] = time.perf_counter() - start
    write_report(a.out, stamp(result), markdown(result))


if __name__ == "__main__":
    main()
