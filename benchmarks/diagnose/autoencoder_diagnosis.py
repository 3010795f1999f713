"""Why the Autoencoder baseline (Keypoints into the Future, Appendix 9.3, Table 2) barely moves the
box on top-down: does its 64-d latent carry the box at all? Measured on a trained autoencoder
(`runs/models/<task>/Autoencoder`, the one `benchmarks/paper/keypoints_push.py` trains) on fresh
random-policy episodes (seeds no training used).

1. Reconstruction: the frames' squared error (the training loss's unit: summed over a 64x64 frame's
   pixels in [0, 1]) against that of the held-out frames' mean image (a latent that knows nothing),
   on the whole frame and on the *changing* pixels only (those more than 0.1 away from the mean
   image: the box and the pusher), where a latent that encodes the scene must explain the change.
2. Linear probes: ridge regression from z_object `[64]` to the box's x, y and (cos, sin) of its yaw
   and to the pusher's x-y, fitted on half the episodes, R² on the other half (1: the latent holds
   it linearly; 0: no better than the mean).
3. The cost's view: over random frame pairs, Spearman's rank correlation of the latent distance
   ||z_a - z_b|| (what the planner's final-latent cost minimises) with the box's pose distance
   (Δpos/3 cm + Δangle/30°) and with the pusher's distance.

Also draws docs/autoencoder_diagnosis.png: frames, their reconstructions and their changing pixels.

    .venv/bin/python benchmarks/diagnose/autoencoder_diagnosis.py \\
        [--model runs/models/top-down/Autoencoder] [--episodes 24]

Writes results/autoencoder_diagnosis.{json,md} (the committed record of both models:
experiments/2026-12-18-autoencoder-diagnosis/).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from vismpc.data.collect import collect
from vismpc.envs.tasks import SUCCESS_ANGLE_DEG, SUCCESS_POS_CM, quat_yaw
from vismpc.errors import ConfigError
from vismpc.evaluate.report import write_report
from vismpc.metrics import ridge_r2

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
TEST_SEED = 910_000  # episodes no training or benchmark run used (as benchmarks/diagnose/sds_angle_gap.py)
CHANGE = 0.1         # a pixel "changes" where it is this far (any channel, [0, 1]) from the mean image


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation of two `[N]` samples (ties broken by order; fine for floats)."""
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=ROOT / "runs" / "models" / "top-down" / "Autoencoder",
                    help="an autoencoder checkpoint folder (`vismpc train autoencoder` or the keypoints suite's)")
    ap.add_argument("--task", default="top-down", help="the scene the episodes are collected in")
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--length", type=int, default=40)
    ap.add_argument("--pairs", type=int, default=4000, help="random frame pairs of the cost's view")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "autoencoder_diagnosis")
    ap.add_argument("--figure", type=Path, default=ROOT / "docs" / "autoencoder_diagnosis.png")
    args = ap.parse_args()
    if args.episodes < 2 or args.length < 2 or args.pairs < 10:
        ap.error("need --episodes >= 2 (half fit the probes, half test them), --length >= 2 and --pairs >= 10")
    from vismpc.data.windows import resize_images
    from vismpc.methods.autoencoder.model import load_autoencoder
    from vismpc.ops import to_float_images

    start = time.time()
    try:
        model = load_autoencoder(args.model)
    except (OSError, ConfigError) as exc:
        raise SystemExit(f"error: {args.model}: not an autoencoder checkpoint ({exc})") from None
    cfg = model.config
    with tempfile.TemporaryDirectory() as tmp:
        store = collect(args.task, Path(tmp) / "d.zarr", args.episodes, args.length, seed=TEST_SEED, progress=True)
        if cfg.camera not in store.camera_names:
            raise SystemExit(f"error: the {args.task} scene has no camera {cfg.camera!r} that {args.model} was "
                             f"trained on")
        rgb = torch.from_numpy(np.asarray(store.array(f"rgb/{cfg.camera}")))
        pose = np.asarray(store.array("object_pose"))[:, 0].astype(np.float64)  # [N,7]
        pusher = np.asarray(store.array("robot"))[:, :2].astype(np.float64)
        ends = np.asarray(store.episode_ends)
    frames = to_float_images(resize_images(rgb, cfg.height, cfg.width), "cpu", channels_last=False)  # [N,3,h,w]
    with torch.no_grad():
        codes = [model.encode(c) for c in frames.split(256)]
        recon = torch.cat([model.decoder(c).clamp(0, 1) for c in codes])  # [N,3,h,w]
    z = torch.cat(codes).numpy().astype(np.float64)  # [N,L]
    episode = np.searchsorted(ends, np.arange(len(z)), side="right")  # [N] episode of each frame
    test = episode % 2 == 1

    # 1. reconstruction against the held-out frames' mean image
    x = frames.numpy()
    mean_image = x[test].mean(0)
    changing = np.abs(x - mean_image).max(1, keepdims=True) > CHANGE  # [N,1,h,w]
    err_model, err_mean = (recon.numpy() - x) ** 2, (mean_image - x) ** 2
    sse = lambda e, m=None: (e if m is None else e * m).sum((1, 2, 3))  # noqa: E731
    recon_stats = {
        "sse_model": float(sse(err_model)[test].mean()), "sse_mean_image": float(sse(err_mean)[test].mean()),
        "sse_model_changing": float(sse(err_model, changing)[test].mean()),
        "sse_mean_image_changing": float(sse(err_mean, changing)[test].mean()),
        "changing_pixels_fraction": float(changing[test].mean()),
    }
    recon_stats["explained_changing"] = 1.0 - recon_stats["sse_model_changing"] / recon_stats["sse_mean_image_changing"]

    # 2. linear probes, fit on even episodes, tested on odd ones
    yaw = quat_yaw(pose[:, 3:7])
    targets = {"box x": pose[:, :1], "box y": pose[:, 1:2], "box yaw (cos, sin)": np.c_[np.cos(yaw), np.sin(yaw)],
               "pusher x-y": pusher}
    probes = {name: float(ridge_r2(z[~test], t[~test], z[test], t[test]).mean()) for name, t in targets.items()}

    # 3. what the latent distance ranks: the box's pose distance or the pusher's
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, len(z), (2, args.pairs))
    latent = np.linalg.norm(z[a] - z[b], axis=1)
    box_cm = 100 * np.linalg.norm(pose[a, :2] - pose[b, :2], axis=1)
    box_deg = np.degrees(np.abs((yaw[a] - yaw[b] + np.pi) % (2 * np.pi) - np.pi))
    pusher_cm = 100 * np.linalg.norm(pusher[a] - pusher[b], axis=1)
    cost_view = {"box_pose_distance": spearman(latent, box_cm / SUCCESS_POS_CM + box_deg / SUCCESS_ANGLE_DEG),
                 "box_position": spearman(latent, box_cm), "pusher_position": spearman(latent, pusher_cm)}

    training = {}
    try:
        meta = json.loads((args.model / "meta.json").read_text()).get("training", {})
        training = {k: meta.get(k) for k in ("steps", "epochs", "train_time_s")}
        training["val_reconstruction"] = (meta.get("history") or [{}])[-1].get("val_reconstruction")
    except (OSError, ValueError):
        pass
    report = {"model": str(args.model.relative_to(ROOT) if args.model.is_relative_to(ROOT) else args.model),
              "task": args.task, "episodes": args.episodes, "length": args.length, "frames": int(len(z)),
              "seed": TEST_SEED, "latent": int(z.shape[1]), "filters": list(cfg.filters), "training": training,
              "reconstruction": recon_stats, "probes_r2": probes, "cost_view_spearman": cost_view,
              "pairs": args.pairs, "wall_s": round(time.time() - start, 1), "init": cfg.init,
              "figure": args.figure.name,
              "command": f"python benchmarks/diagnose/autoencoder_diagnosis.py --model {args.model} --task {args.task}"}
    write_report(args.out, stamp(report), markdown(report))
    figure(x[test], recon.numpy()[test], mean_image, args.figure)


def markdown(r: dict) -> str:
    rc, pr, cv, tr = r["reconstruction"], r["probes_r2"], r["cost_view_spearman"], r["training"]
    lines = [f"# Does the Autoencoder baseline's latent carry the box? ({r['task']}, `{r['model']}`)", "",
             f"{r['frames']} frames of {r['episodes']} fresh random-policy episodes (seed {r['seed']}; the odd "
             f"episodes test, the even ones fit the probes); latent {r['latent']}, filters {r['filters']}, "
             f"{r.get('init', 'torch')} init, "
             f"trained {tr.get('steps')} steps ({tr.get('epochs')} epochs); {r['wall_s']:.0f} s.", "",
             "| reconstruction (squared error per 64x64 frame, held-out) | model | mean image |",
             "| --- | --- | --- |",
             f"| whole frame | {rc['sse_model']:.1f} | {rc['sse_mean_image']:.1f} |",
             f"| changing pixels only ({100 * rc['changing_pixels_fraction']:.1f}% of the frame: box and pusher) | "
             f"{rc['sse_model_changing']:.1f} | {rc['sse_mean_image_changing']:.1f} |", "",
             f"The reconstruction explains {100 * rc['explained_changing']:.0f}% of the changing pixels' error "
             "of the mean image.", "",
             "| linear probe from z_object | held-out R² |", "| --- | --- |"]
    lines += [f"| {k} | {v:.2f} |" for k, v in pr.items()]
    lines += ["", f"Latent distance ||z_a - z_b|| over {r['pairs']} random frame pairs, Spearman's rank correlation "
              f"with the box's pose distance (Δpos/3 + Δangle/30) {cv['box_pose_distance']:.2f}, with the box's "
              f"position {cv['box_position']:.2f}, with the pusher's position {cv['pusher_position']:.2f}.", "",
              f"![frames and reconstructions](../docs/{r.get('figure', 'autoencoder_diagnosis.png')})", ""]
    return "\n".join(lines) + "\n"


def figure(frames: np.ndarray, recon: np.ndarray, mean_image: np.ndarray, path: Path, n: int = 6) -> None:
    """Top: n held-out frames `[N,3,h,w]`; middle: their reconstructions; bottom: the pixels that
    change (white: more than CHANGE from the mean image `[3,h,w]`), which a useful latent must explain."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pick = np.linspace(0, len(frames) - 1, n).round().astype(int)
    fig, axes = plt.subplots(3, n, figsize=(1.6 * n, 5.2), constrained_layout=True)
    for j, k in enumerate(pick):
        change = np.repeat(np.abs(frames[k] - mean_image).max(0, keepdims=True) > CHANGE, 3, 0).astype(float)
        for i, (img, label) in enumerate(((frames[k], "frame"), (recon[k], "reconstruction"),
                                          (change, "changing pixels"))):
            axes[i, j].imshow(np.clip(img.transpose(1, 2, 0), 0, 1))
            axes[i, j].set_xticks([])
            axes[i, j].set_yticks([])
            if j == 0:
                axes[i, j].set_ylabel(label, fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
