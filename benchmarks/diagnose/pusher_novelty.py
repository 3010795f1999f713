"""A pilot of the seeking policy's novelty term on Pusher-v5 (issue 43): does preferring predicted robot states
unlike the data's (`SeekingConfig.novelty`, `RobotRegion.novelty`) bring the fingertip down to the object,
which the image-only contact term brings over it (experiments/2026-12-21-pusher-contact)?

    python benchmarks/diagnose/pusher_novelty.py [--weights 0,0.003,0.03,0.3] [--episodes 20]

Per weight: `--episodes` seeking episodes of byo_env's Pusher-v5 (its env spec, its collection seeds from
COLLECT_SEED, 30 frames) over the SNA byo_env trained on the random data (`runs/byo/pusher/sna_random`,
so run `benchmarks/paper/byo_env.py --envs Pusher-v5` first), the seeking policy's defaults otherwise, into
`runs/byo/pusher-novelty/w<weight>/`; then the fraction of steps that move the object (ground truth) and
`pusher_contact.measure` (the fingertip's closest approach, how often it comes over the object and at what
height). Collection seeds only: no held-out task is touched. Writes OUT.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # pusher_contact
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # provenance
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "paper"))  # byo_env
from byo_env import COLLECT_SEED, PUSHER  # noqa: E402
from pusher_contact import COLUMNS, camera, cells, measure  # noqa: E402

from provenance import stamp  # noqa: E402
from vismpc.data.collect import collect  # noqa: E402
from vismpc.data.store import EpisodeStore  # noqa: E402
from vismpc.evaluate.report import write_report  # noqa: E402
from vismpc.seeking import seeking_config  # noqa: E402


def markdown(r: dict) -> str:
    lines = ["# Pusher-v5: the seeking policy's novelty term, a pilot (issue 43)\n",
             f"{r['episodes']} seeking episodes of {r['length']} frames per weight over `{r['model']}` (collection "
             "seeds; the seeking policy's defaults otherwise).\n",
             f"| novelty weight | object moves (steps) | {COLUMNS} | CPU s / episode |",
             "|" + " --- |" * 9]
    for w, m in r["weights"].items():
        lines.append(f"| {w} | {100 * m['object_motion']:.1f}% | {cells(m)} | {m['cpu_s_per_episode']:.1f} |")
    lines.append(f"\nRerun: `{r.get('command', '')}`\n")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default="0,0.003,0.03,0.3", help="novelty weights (default %(default)s)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--length", type=int, default=30)
    ap.add_argument("--model", type=Path, default=Path("runs/byo/pusher/sna_random"))
    ap.add_argument("--work", type=Path, default=Path("runs/byo/pusher-novelty"))
    ap.add_argument("--out", type=Path, default=Path("experiments/2026-12-21-pusher-novelty/pusher_novelty"))
    args = ap.parse_args()
    if not args.model.is_dir():
        sys.exit(f"error: {args.model}: no such model (run benchmarks/paper/byo_env.py --envs Pusher-v5 first)")
    weights = [float(w) for w in args.weights.split(",")]
    K, pose, radius_px = camera()
    old = args.out.with_suffix(".json")
    earlier = json.loads(old.read_text())["weights"] if old.is_file() else {}  # CPU times of collections made before
    out = {}
    for w in weights:
        path = args.work / f"w{w:g}" / "seeking.zarr"
        c0 = time.process_time()
        done = EpisodeStore.open(path).n_episodes if path.exists() else 0
        store = collect(PUSHER, path, args.episodes, args.length, 1, COLLECT_SEED,
                        policy=seeking_config(args.model, {"novelty": w}, "cpu"), progress=True)
        cpu = (time.process_time() - c0) / max(1, args.episodes - done)
        out[f"{w:g}"] = {"object_motion": round(store.object_motion_fraction(), 4),
                         **measure(store, K, pose, radius_px),
                         "cpu_s_per_episode": cpu if done < args.episodes
                         else earlier.get(f"{w:g}", {}).get("cpu_s_per_episode", float("nan"))}
    result = stamp({"model": str(args.model), "episodes": args.episodes, "length": args.length, "weights": out,
                    "note": "CPU s / episode: the run that collected them (NaN if unknown)"})
    write_report(args.out, result, markdown(result))
    print(markdown(result))



if __name__ == "__main__":
    main()
