"""Where SDS's angle error on top-down comes from (Keypoints into the Future, Table 1: SDS 5.4 deg
against GT-3D's 3.2 deg here; the paper's 3.9 vs 4.0): keypoint noise, undertrained dynamics, or
the latent's geometry, measured on the shipped SDS model (`assets/demo/top-down-sds`, the one
`benchmarks/paper/keypoints_push.py` trained) on fresh random-policy episodes (seeds no training used).

1. Perception: the keypoints of every frame, fitted rigidly (2-D Kabsch in the table plane) to
   their median positions in the object's frame; the fitted yaw against the simulator's yaw is the
   orientation error the latent carries before any dynamics (deg), the fitted origin's error the
   position error (cm); and the error of the yaw *between* two frames, what a final-latent cost to a
   goal image sees at its minimum.
2. Dynamics: from each window's first two latents, the dynamics MLP predicts k = 1..H steps under
   the executed actions; the predicted keypoints' fitted yaw against the simulator's at step k,
   beside the perception error of the encoded frame at the same step.
3. Geometry: how strongly the latent L2 cost sees a rotation. A rotation by theta moves a keypoint
   at radius r from the object's centre by about r * theta, so a latent's rotation "lever" is the
   rms radius of its points; SDS's keypoints against GT-3D's four simulator points.

    .venv/bin/python benchmarks/diagnose/sds_angle_gap.py [--episodes 24] [--length 40] [--horizon 10]
    .venv/bin/python benchmarks/diagnose/sds_angle_gap.py --task mugs --models runs/models/mugs --method DS \
        --out experiments/2026-12-20-mugs-angle-gap/mugs_angle_gap_ds

--task picks the scene (the evaluation protocol's env: mugs, the held-out mug models 7-9); --method
reads a `benchmarks/paper/keypoints_push.py` models folder (<models>/<method>/{keypoints,dynamics},
<models>/descriptors). On the category task each keypoint's place on the object is fitted per
episode (one mug each), and the two frames of (3) come from the same episode, as an init and a goal
do. Writes results/sds_angle_gap.{json,md} (the committed records: experiments/2026-12-17-sds-angle-gap/,
experiments/2026-12-20-sds-spread-selection/, experiments/2026-12-20-mugs-angle-gap/).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from vismpc.data.collect import collect
from vismpc.envs.tabletop import variant_config
from vismpc.envs.tasks import quat_yaw
from vismpc.evaluate.keypoints_suite import EVAL_ENV, SCENE_IMAGE_SIZE
from vismpc.evaluate.report import write_report
from vismpc.methods.keypoints.dynamics import make_latent, split_latent, window_starts
from vismpc.methods.keypoints.keypoint_sets import ReferenceDescriptors, camera_dict, localize_frames

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "assets" / "demo" / "top-down-sds"
TEST_SEED = 910_000  # episodes no training or benchmark run used


def object_frame(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points `[N,K,2]` (x-y) in the object's planar frame, for poses `[N,7]`."""
    yaw = quat_yaw(pose[:, 3:7])
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    d = points - pose[:, None, :2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def rigid_fit(reference: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Yaw `[N]` and translation `[N,2]` of the 2-D rigid transform taking each frame's
    `reference [N,K,2]` onto its `points [N,K,2]` in the least-squares sense (Kabsch)."""
    p = reference - reference.mean(1, keepdims=True)
    q = points - points.mean(1, keepdims=True)
    h = np.einsum("nki,nkj->nij", p, q)
    yaw = np.arctan2(h[:, 0, 1] - h[:, 1, 0], h[:, 0, 0] + h[:, 1, 1])
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x, y = reference[..., 0], reference[..., 1]
    rotated = np.stack([c * x - s * y, s * x + c * y], -1)
    return yaw, points.mean(1) - rotated.mean(1)


def wrap_deg(rad: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs((rad + np.pi) % (2 * np.pi) - np.pi))


def summary(values: np.ndarray) -> dict:
    v = np.asarray(values, float)
    return {"median": round(float(np.median(v)), 3), "mean": round(float(v.mean()), 3),
            "p90": round(float(np.percentile(v, 90)), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=Path, default=MODELS, help="an SDS model folder (descriptors, keypoints, "
                    "dynamics), or with --method a keypoints_push models folder")
    ap.add_argument("--method", help="the method's models under --models (DS, SDS, WDS, WSDS)")
    ap.add_argument("--task", default="top-down", help="top-down (default), angled, occlusions, mugs")
    ap.add_argument("--image-size", type=int, default=SCENE_IMAGE_SIZE, help="camera images (height = width): the "
                    "size the models were trained at (keypoints_push.py --image-size; default %(default)s)")
    ap.add_argument("--training-objects", action="store_true", help="the training scene's objects (mugs 0-6) "
                    "instead of the evaluation protocol's held-out ones")
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--length", type=int, default=40)
    ap.add_argument("--horizon", type=int, default=10, help="dynamics steps predicted (the planner's H)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "sds_angle_gap")
    args = ap.parse_args()
    start = time.time()
    from vismpc.envs import make_env
    from vismpc.evaluate.keypoints_push import KeypointModelFactory
    from vismpc.methods.keypoints.descriptors import load_descriptor_net

    method_dir = args.models / args.method if args.method else args.models
    if not (method_dir / "dynamics").is_dir() or not (args.models / "descriptors").is_dir():
        raise SystemExit(f"error: {method_dir} holds no dynamics/ (or {args.models} no descriptors/)")
    eval_env = {} if args.training_objects else dict(EVAL_ENV.get(args.task, {}))
    if args.image_size != SCENE_IMAGE_SIZE:
        eval_env.update(height=args.image_size, width=args.image_size)
    per_episode = variant_config(args.task).objects == "mug"  # several shapes: a keypoint's place differs per mug
    with tempfile.TemporaryDirectory() as tmp:
        store = collect(args.task, Path(tmp) / "d.zarr", args.episodes, args.length, seed=TEST_SEED,
                        env_overrides=eval_env, progress=True)
        camera = store.camera_names[0]
        rgb, depth = store.array(f"rgb/{camera}"), store.array(f"depth/{camera}")
        pose = store.array("object_pose")[:, 0].astype(np.float64)  # [N,7]
        truth_points = store.array("object_points")[:, 0].astype(np.float64)  # [N,4,3] GT-3D's points
        pusher, actions = store.array("robot")[:, :2].astype(np.float32), store.array("action").astype(np.float32)
        ends = np.asarray(store.episode_ends)
        net, _ = load_descriptor_net(args.models / "descriptors", "cpu")
        ref = ReferenceDescriptors.load(method_dir / "keypoints")
        keypoints, _ = localize_frames(net, ref, rgb, depth, camera_dict(store, camera), progress=True)  # [N,K,3]
    env = make_env(args.task, **eval_env)
    world = KeypointModelFactory(method_dir / "dynamics", method_dir / "keypoints", args.models / "descriptors",
                                 "fp32")(env)
    env.close()
    yaw = quat_yaw(pose[:, 3:7])

    # 1. perception
    kp = keypoints[..., :2].astype(np.float64)
    episode = np.searchsorted(ends, np.arange(len(pose)), side="right")  # [N] each frame's episode
    local = object_frame(kp, pose)
    reference = np.median(local, 0)  # [K,2] each keypoint's place on the object, all episodes
    if per_episode:  # [N,K,2] each keypoint's place on this episode's object
        reference_of = np.stack([np.median(local[episode == e], 0) for e in range(len(ends))])[episode]
    else:
        reference_of = np.broadcast_to(reference, local.shape)
    fit_yaw, fit_t = rigid_fit(reference_of, kp)
    perception_deg = wrap_deg(fit_yaw - yaw)
    perception_cm = 100 * np.linalg.norm(fit_t - pose[:, :2], axis=1)  # the fit maps the object's origin to t
    # what the cost sees at the goal: the error of the yaw between two frames (a current and a goal image)
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, len(pose), (2, 4000))
    if per_episode:  # a current and a goal image show the same object
        starts_of, lengths = np.r_[0, ends[:-1]], np.diff(np.r_[0, ends])
        b = starts_of[episode[a]] + rng.integers(0, lengths[episode[a]])
    pair_deg = wrap_deg((fit_yaw[a] - fit_yaw[b]) - (yaw[a] - yaw[b]))

    # 2. dynamics: windows of context + H frames, the executed actions
    ctx, h = world.context, args.horizon
    starts = window_starts(ends, ctx + h)
    with torch.no_grad():
        lat = make_latent(world.latent_map(torch.as_tensor(keypoints, dtype=torch.float32)), torch.as_tensor(pusher))
        idx = torch.as_tensor(starts)[:, None] + torch.arange(ctx + h)
        pred = world.dynamics.rollout(lat[idx[:, :ctx]], torch.as_tensor(actions)[idx[:, ctx - 1:ctx - 1 + h]])
    pred_kp, _ = split_latent(pred, world.dynamics.dims)  # [W,H,K,3]
    target = idx[:, ctx:].numpy()  # [W,H] the frame each prediction is of
    dyn = {}
    for k in range(h):
        pyaw, _ = rigid_fit(reference_of[target[:, k]], pred_kp[:, k, :, :2].numpy().astype(np.float64))
        dyn[k + 1] = {"predicted_deg": summary(wrap_deg(pyaw - yaw[target[:, k]])),
                      "encoded_deg": summary(perception_deg[target[:, k]])}
    moving = np.flatnonzero(np.r_[False, np.linalg.norm(np.diff(pose[:, :2], axis=0), axis=1) > 1e-4])

    # 3. geometry: rms radius of each latent's points about the object's centre (cm)
    def lever(points_object_frame: np.ndarray) -> float:
        return float(100 * np.sqrt((points_object_frame ** 2).sum(-1).mean()))

    gt_ref = np.median(object_frame(truth_points[..., :2], pose), 0)
    report = {
        "models": str(args.models.relative_to(ROOT) if args.models.is_relative_to(ROOT) else args.models),
        "episodes": args.episodes, "length": args.length, "frames": int(len(pose)), "seed": TEST_SEED,
        "keypoints": int(kp.shape[1]), "task": args.task, "method": args.method or "SDS", "eval_env": eval_env,
        "reference": "per episode" if per_episode else "all episodes",
        "perception": {"yaw_deg": summary(perception_deg), "centre_cm": summary(perception_cm),
                       "yaw_deg_moving_frames": summary(perception_deg[moving]),
                       "relative_yaw_deg_two_frames": summary(pair_deg)},
        "dynamics": {"windows": int(len(starts)), "by_step": dyn},
        "geometry": {"keypoints_lever_cm": round(lever(reference), 3), "gt3d_lever_cm": round(lever(gt_ref), 3),
                     "keypoints_reference_cm": (100 * reference).round(2).tolist(),
                     "gt3d_reference_cm": (100 * gt_ref).round(2).tolist()},
        "wall_s": round(time.time() - start, 1),
        "command": "python benchmarks/diagnose/sds_angle_gap.py"
                   + (f" --task {args.task}" if args.task != "top-down" else "")
                   + (f" --models {args.models} --method {args.method}" if args.method else "")
                   + (" --training-objects" if args.training_objects else ""),
    }
    write_report(args.out, stamp(report), markdown(report))


def markdown(r: dict) -> str:
    p, g = r["perception"], r["geometry"]
    steps = r["dynamics"]["by_step"]
    m = r["method"]
    ratio = g["gt3d_lever_cm"] / g["keypoints_lever_cm"]
    lines = [f"# Where {m}'s angle error comes from ({r['task']}, `{r['models']}`)", "",
             f"{r['frames']} frames of {r['episodes']} fresh random-policy episodes (seed {r['seed']}"
             + (f", env {r['eval_env']}" if r["eval_env"] else ", the training scene's objects")
             + f"), {r['keypoints']} {m} keypoints, "
             f"each keypoint's place on the object fitted over {r['reference']}; {r['wall_s']:.0f} s.", "",
             "| measure | median | mean | p90 |", "| --- | --- | --- | --- |",
             "| perception: yaw of the keypoints' rigid fit vs the simulator (deg) | "
             + " | ".join(f"{p['yaw_deg'][k]:.2f}" for k in ("median", "mean", "p90")) + " |",
             "| perception, frames where the object moves (deg) | "
             + " | ".join(f"{p['yaw_deg_moving_frames'][k]:.2f}" for k in ("median", "mean", "p90")) + " |",
             "| perception: yaw between two random frames vs the simulator's (deg: the final angle error "
             "if a planner matched the goal latent exactly) | "
             + " | ".join(f"{p['relative_yaw_deg_two_frames'][k]:.2f}" for k in ("median", "mean", "p90")) + " |",
             "| perception: fitted centre vs the simulator (cm) | "
             + " | ".join(f"{p['centre_cm'][k]:.2f}" for k in ("median", "mean", "p90")) + " |"]
    for k in sorted(steps, key=int):
        if int(k) in (1, 3, 5, 10) or int(k) == len(steps):
            d = steps[k]
            lines.append(f"| dynamics, {k} step{'s' if int(k) > 1 else ''} ahead: predicted yaw (deg) "
                         f"[encoded frame] | " + " | ".join(f"{d['predicted_deg'][m]:.2f} [{d['encoded_deg'][m]:.2f}]"
                                                            for m in ("median", "mean", "p90")) + " |")
    lines += ["", f"Rotation lever (rms radius of the latent's points about the object's centre): {m} "
              f"{g['keypoints_lever_cm']:.2f} cm, GT-3D {g['gt3d_lever_cm']:.2f} cm, so the same rotation moves "
              f"GT-3D's latent {ratio:.2f}x as far as {m}'s: the final-latent L2 cost charges a residual "
              f"rotation {ratio ** 2:.2f}x less (squared) for {m}, against the same position term.", ""]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
