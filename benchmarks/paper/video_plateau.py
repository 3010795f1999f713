"""A video model trained to a plateau (issue 42, part 3): the configuration the scaling study chose
(`results/video_scaling.json` -> `budget.chosen`: widths and training episodes), trained through the one
trainer for up to `--epochs` passes over its data (cosine schedule over that budget) and stopped earlier
when `--patience` evaluations in a row have not improved the held-out loss (`train.patience`); then
shipped to `--ship` when it is at most 10 MB, with its curve in results/video_plateau.{json,md} and
docs/video_plateau.png.

    nice -n 19 python benchmarks/paper/video_plateau.py --dry-run     # what it would train, and its budget
    nice -n 19 python benchmarks/paper/video_plateau.py               # hours; the same command resumes it
    nice -n 19 python benchmarks/paper/video_plateau.py --name sna-grasp-plateau --preset grasp \\
        --data runs/data/grasp-reflex.zarr --channels 24x48 --ship assets/benchmark/sna-grasp-plateau
    python benchmarks/paper/video_plateau.py --report-only            # the report of what has finished

Spread over several runs: stop it (Ctrl-C, SIGTERM, even SIGKILL) and run the same command again; the
trainer resumes from its last state (every `--eval-every` steps) and ends with the weights an
uninterrupted run gives. Each model is one `--name` under `--runs`; the report merges them by name.
Per model: the held-out PSNR (mean over the horizon) and, where the data has ground truth, the
foresight metric's predicted/true motion ratio at 15 steps for objects pushed by another object, at
every evaluation; steps, epochs, training time, the machines it ran on, and why it stopped.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from vismpc.config import parse_sets
from vismpc.errors import ConfigError, VismpcError
from vismpc.evaluate.report import write_report
from vismpc.methods.video.model import PRESETS, train_video
from vismpc.train import STATE_FILE, describe_training, finished_meta

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

SHIP_LIMIT_MB = 10.0
CHECKPOINT_FILES = ("model.safetensors", "config.json", "meta.json")
PUSHED = "object"  # the foresight class of objects pushed by another object (the ratio goal)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--name", default="sna-plateau", help="the model's folder under --runs and its key in the "
                    "report (default: %(default)s)")
    ap.add_argument("--model", default="sna", choices=["sna", "dna"])
    ap.add_argument("--preset", default="cpu", help="the video preset (cpu: pushing, grasp: the gripper's two "
                    "views; default: %(default)s)")
    ap.add_argument("--data", default="runs/data/angled-2l-contact-3k.zarr", help="the dataset (default: the "
                    "scaling study's, %(default)s)")
    ap.add_argument("--study", default="results/video_scaling.json", help="the scaling study whose chosen "
                    "configuration is trained when --channels is not given (default: %(default)s)")
    ap.add_argument("--channels", default=None, help="ConvLSTM widths AxB (default: the study's choice)")
    ap.add_argument("--episodes", default=None, help="training episodes, N or all (default: the study's choice, "
                    "else all)")
    ap.add_argument("--epochs", type=int, default=10, help="the most it trains, in passes over its training "
                    "windows (default: %(default)s)")
    ap.add_argument("--eval-every", type=int, default=1000, help="steps between evaluations and resume states "
                    "(default: %(default)s)")
    ap.add_argument("--patience", type=int, default=5, help="evaluations in a row without a better held-out loss "
                    "that end it (default: %(default)s; 0: the whole budget)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more overrides of the preset")
    ap.add_argument("--runs", default="runs/video_plateau", help="checkpoint folders (default: %(default)s)")
    ap.add_argument("--ship", default=None, help="copy the finished checkpoint here when it is at most 10 MB "
                    "(e.g. assets/benchmark/sna-plateau)")
    ap.add_argument("--out", default="results/video_plateau", help="the report, OUT.json and OUT.md")
    ap.add_argument("--plot", default="docs/video_plateau.png", help="the curves (default: %(default)s)")
    ap.add_argument("--dry-run", action="store_true", help="print the configuration and budget; train nothing")
    ap.add_argument("--report-only", action="store_true", help="write the report from the folders; train nothing")
    return ap


def chosen(study: Path) -> dict:
    """The scaling study's `budget.chosen` ({} when the study or its choice is missing)."""
    try:
        return json.loads(study.read_text()).get("budget", {}).get("chosen") or {}
    except (OSError, json.JSONDecodeError):
        return {}


def training_for(args):
    """The preset with the model, widths, episodes and the plateau budget."""
    pick = chosen(Path(args.study)) if args.channels is None else {}
    sets = parse_sets(args.set)
    if args.channels is not None:
        try:
            sets["model.channels"] = [int(x) for x in args.channels.split("x")]
        except ValueError:
            raise ConfigError(f"--channels AxB, e.g. 24x48, got {args.channels!r}") from None
    elif pick:
        sets["model.channels"] = list(pick["channels"])
    episodes = args.episodes if args.episodes is not None else (pick.get("train_episodes") if pick else None)
    if episodes is not None and str(episodes) != "all":
        sets["model.train_episodes"] = int(episodes)
    if min(args.epochs, args.eval_every) < 1 or args.patience < 0:
        raise ConfigError("--epochs and --eval-every must be >= 1 and --patience >= 0")
    sets.update({"model.model": args.model, "train.steps": 0, "train.epochs": args.epochs,
                 "train.eval_every": args.eval_every, "train.checkpoint_every": args.eval_every,
                 "train.patience": args.patience})
    return PRESETS.make(args.preset, sets), pick


def curve(meta: dict) -> list[dict]:
    """Per evaluation: step, epoch, held-out loss, mean PSNR and the pushed-by-object motion ratio at 15 steps."""
    t = meta["training"]
    rows = []
    for h in t["history"]:
        psnr = h.get("psnr_per_step") or []
        pushed = (h.get("foresight") or {}).get(PUSHED, {})
        rows.append({"step": h["step"], "epoch": round(h["step"] / t["steps_per_epoch"], 3),
                     "val": h.get(t["select"]), "psnr_mean": round(float(np.mean(psnr)), 3) if psnr else None,
                     "pushed_motion_ratio_step15": pushed.get("motion_ratio_step15")})
    return rows


def model_report(args, folder: Path, training, pick: dict) -> dict:
    """The model's entry in the report (its state when unfinished)."""
    entry = {"checkpoint": str(folder), "preset": args.preset, "data": args.data, "model": args.model,
             "channels": list(training.model.channels), "train_episodes": training.model.train_episodes or "all",
             "budget_epochs": args.epochs, "patience": args.patience, "eval_every": args.eval_every,
             "from_study": pick or None}
    meta = finished_meta(folder)
    if meta is None:
        entry["status"] = "training" if (folder / STATE_FILE).is_file() else "pending"
        return entry
    t = meta["training"]
    entry.update(status="finished", steps=t["steps"], epochs=t["epochs"], train_time_s=t["train_time_s"],
                 best_step=t["best_step"], plateau=t.get("plateau"), cut_short=t.get("cut_short"),
                 machines=t.get("machines", []), training=describe_training(meta), curve=curve(meta),
                 metrics={k: v for k, v in meta["metrics"].items() if k != "foresight"},
                 foresight=meta["metrics"].get("foresight", {}))
    size = sum((folder / f).stat().st_size for f in CHECKPOINT_FILES) / 2**20
    entry["size_mb"] = round(size, 2)
    if args.ship:
        ship = Path(args.ship)
        if size <= SHIP_LIMIT_MB:
            ship.mkdir(parents=True, exist_ok=True)
            for f in CHECKPOINT_FILES:
                shutil.copy2(folder / f, ship / f)
            entry["shipped"] = str(ship)
        else:
            entry["shipped"] = None
            entry["rebuild"] = f"python {' '.join(sys.argv)}"
    return entry


def fmt(x, digits=3) -> str:
    return "-" if x is None else (f"{x:.{digits}f}" if isinstance(x, float) else str(x))


def markdown(res: dict) -> str:
    lines = ["# Video models trained to a plateau (issue 42, part 3)", "",
             f"`{res['command']}` at {res['commit']} on {res['machine']['cpu']} ({res['machine']['cores']} cores).", ""]
    for name, m in res["models"].items():
        lines += [f"## {name}", "", f"{m['model'].upper()}, preset `{m['preset']}`, widths "
                  f"{'/'.join(map(str, m['channels']))}, {m['train_episodes']} training episodes of `{m['data']}`; "
                  f"budget {m['budget_epochs']} epochs, patience {m['patience']} evaluations of {m['eval_every']} steps"
                  + (f"; the scaling study's choice ({m['from_study']['from_cell']})" if m.get("from_study") else ""),
                  ""]
        if m["status"] != "finished":
            lines += [f"Status: {m['status']} (the same command resumes it).", ""]
            continue
        why = m["plateau"] or m["cut_short"] or "the whole budget"
        lines += [f"{m['training']}; best step {m['best_step']}; ended by: {why}.",
                  f"Checkpoint {m['size_mb']} MB" + (f", shipped in `{m['shipped']}`." if m.get("shipped") else "."),
                  "", "| step | epoch | held-out loss | PSNR (dB) | pushed-by-object motion ratio @15 |",
                  "| --- | --- | --- | --- | --- |"]
        lines += [f"| {c['step']} | {c['epoch']:g} | {fmt(c['val'], 5)} | {fmt(c['psnr_mean'], 2)} | "
                  f"{fmt(c['pushed_motion_ratio_step15'], 2)} |" for c in m["curve"]]
        lines.append("")
    lines += [f"![curves]({res['plot_link']})", ""]
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, m in res["models"].items():
        c = m.get("curve") or []
        axes[0].plot([r["epoch"] for r in c], [r["psnr_mean"] for r in c], marker=".", label=name)
        ratio = [(r["epoch"], r["pushed_motion_ratio_step15"]) for r in c
                 if r["pushed_motion_ratio_step15"] is not None]
        if ratio:
            axes[1].plot(*zip(*ratio, strict=True), marker=".", label=name)
    axes[0].set(xlabel="epoch", ylabel="held-out PSNR, mean over the horizon (dB)")
    axes[1].axhline(0.8, color="grey", ls="--", lw=1, label="issue's goal 0.8")
    axes[1].set(xlabel="epoch", ylabel="predicted / true motion @15 steps\n(objects pushed by another object)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict | None:
    args = parser().parse_args(argv)
    try:
        return run(args)
    except VismpcError as exc:
        raise SystemExit(f"video_plateau: {exc}") from None


def run(args) -> dict | None:
    import os

    training, pick = training_for(args)
    folder = Path(args.runs) / args.name
    data = Path(args.data)
    state = "finished" if finished_meta(folder) else "resumable" if (folder / STATE_FILE).is_file() else "new"
    print(f"{args.name}: {args.model} of preset {args.preset}, widths {training.model.channels}, "
          f"{training.model.train_episodes or 'all'} training episodes of {data}"
          + (f" (the study's choice: {pick.get('from_cell')})" if pick else
             " (given)" if args.channels else f" (the preset's: no choice in {args.study})"))
    print(f"up to {args.epochs} epochs, evaluated every {args.eval_every} steps, patience {args.patience}; "
          f"state: {state}", flush=True)
    if args.dry_run:
        return None
    if not args.report_only:
        if not data.exists():
            raise ConfigError(f"no dataset at {data}")
        train_video(data, folder, training)
    out = Path(args.out)
    previous = json.loads(out.with_suffix(".json").read_text()).get("models", {}) \
        if out.with_suffix(".json").is_file() else {}
    res = {"models": {**previous, args.name: model_report(args, folder, training, pick)}, "plot": str(args.plot),
           "plot_link": os.path.relpath(Path(args.plot).resolve(), out.resolve().parent)}
    res = stamp(res)
    write_report(out, res, markdown(res), echo=False)
    plot(res, Path(args.plot))
    return res


if __name__ == "__main__":
    main()
