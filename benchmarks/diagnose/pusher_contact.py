"""Why no Pusher-v5 data moves the object: where the fingertip goes in the random and the seeking data of
`benchmarks/paper/byo_env.py` (issue 43), from what the datasets store (no simulation).

    python benchmarks/diagnose/pusher_contact.py [--work runs/byo/pusher] \
        [--out experiments/2026-12-21-pusher-contact/pusher_contact]

Per dataset (`random.zarr`, `seeking.zarr`): the fingertip's x-y (the proprio's entries 14-15, `tips_arm`)
projected at the object's centre height through the benchmark's camera (top-down, elevation -89 deg) against
the object's pixel (the ground-truth hook's, stored beside every frame): the distance at the start, its
minimum over the episode and at the end (px of the 64x64 image); the fraction of episodes whose fingertip
comes over the object (within its 5 cm radius in x-y); and, at those closest frames, the fingertip's height
above the object's top (z of entry 16 minus the cylinder's top, -0.225 m). A top-down camera cannot tell a
fingertip over the object from one beside it at its height, so an image cost that brings the robot "onto"
the object can bring it over it instead. Writes OUT.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "paper"))  # byo_env, byo_hooks
from byo_env import PUSHER  # noqa: E402
from byo_hooks import PUSHER_OBJECT_HEIGHT  # noqa: E402

from provenance import stamp  # noqa: E402
from vismpc.data.store import EpisodeStore  # noqa: E402
from vismpc.envs.cameras import project  # noqa: E402
from vismpc.evaluate.report import write_report  # noqa: E402
from vismpc.metrics import mean_std  # noqa: E402

OBJECT_RADIUS_M = 0.05                        # the cylinder's radius and half-height (pusher.xml)
OBJECT_TOP_M = PUSHER_OBJECT_HEIGHT + 0.05
TIP = slice(14, 17)                           # `tips_arm` x, y, z in the proprio 0:17


def tip_pixels(robot: np.ndarray, K: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """[T,17] proprio -> [T,2] (row, col) of the fingertip's x-y at the object's centre height."""
    xy = robot[:, TIP][:, :2]
    pts = np.concatenate([xy, np.full((len(xy), 1), PUSHER_OBJECT_HEIGHT)], 1)
    return project(pts, K, pose)[:, :2]


def camera() -> tuple[np.ndarray, np.ndarray, float]:
    """(K [3,3], world_from_camera [4,4], the object's radius in px at its default place) of the benchmark's
    Pusher-v5 camera."""
    env = PUSHER.make()
    env.reset(seed=0)
    cam = env.camera_params()[0]
    env.close()
    K, pose = np.asarray(cam["K"], np.float64), np.asarray(cam["world_from_camera"], np.float64)
    centre = project(np.array([[0.45, -0.05, PUSHER_OBJECT_HEIGHT],  # the object's place in pusher.xml
                               [0.45 + OBJECT_RADIUS_M, -0.05, PUSHER_OBJECT_HEIGHT]]), K, pose)
    return K, pose, float(np.linalg.norm(centre[1, :2] - centre[0, :2]))


def measure(store: EpisodeStore, K: np.ndarray, pose: np.ndarray, radius_px: float) -> dict:
    start, closest, end, over, height, z, z_min = [], [], [], [], [], [], []
    for k in range(store.n_episodes):
        ep = store.episode(k)
        robot, obj = np.asarray(ep["robot"], np.float64), np.asarray(ep["object_pixels"], np.float64)[:, 0]
        d = np.linalg.norm(tip_pixels(robot, K, pose) - obj, axis=1)
        j = int(d.argmin())
        start.append(d[0]), closest.append(d[j]), end.append(d[-1])
        z.append(robot[:, TIP][:, 2].mean()), z_min.append(robot[:, TIP][:, 2].min())
        if d[j] <= radius_px:
            over.append(k)
            height.append(robot[j, TIP][2] - OBJECT_TOP_M)
    return {"episodes": store.n_episodes, "start_px": mean_std(start), "closest_px": mean_std(closest),
            "closest_px_p10": float(np.percentile(closest, 10)), "end_px": mean_std(end),
            "over_object_fraction": len(over) / store.n_episodes,
            "height_above_top_m_when_over": mean_std(height) if height else None,
            "below_top_when_over": int(sum(h <= 0 for h in height)),
            "tip_height_above_top_m": mean_std(np.array(z) - OBJECT_TOP_M),
            "lowest_tip_above_top_m": mean_std(np.array(z_min) - OBJECT_TOP_M)}


COLUMNS = ("closest (px) | over the object | height above its top there (m) | of those at or below its top | "
           "fingertip above the object's top (m) | each episode's lowest (m)")  # `cells`' header, 6 columns


def _ms(v, digits: int) -> str:
    return "–" if v is None else f"{v[0]:.{digits}f} ± {v[1]:.{digits}f}"


def cells(m: dict) -> str:
    """The `COLUMNS` cells of one `measure` result."""
    return (f"{_ms(m['closest_px'], 1)} | {100 * m['over_object_fraction']:.0f}% | "
            f"{_ms(m['height_above_top_m_when_over'], 3)} | {m['below_top_when_over']} | "
            f"{_ms(m['tip_height_above_top_m'], 3)} | {_ms(m['lowest_tip_above_top_m'], 3)}")


def markdown(r: dict) -> str:
    lines = ["# Where the fingertip goes in Pusher-v5's data (issue 43)\n",
             f"`{r['work']}`; the object's 5 cm radius is {r['radius_px']:.1f} px at its height; the camera looks "
             "straight down.\n",
             f"| data | episodes | start (px) | end (px) | closest p10 (px) | {COLUMNS} |",
             "|" + " --- |" * 11]
    for name, m in r["datasets"].items():
        lines.append(f"| {name} | {m['episodes']} | {_ms(m['start_px'], 1)} | {_ms(m['end_px'], 1)} | "
                     f"{m['closest_px_p10']:.1f} | {cells(m)} |")
    lines.append(f"\nRerun: `{r.get('command', '')}`\n")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("runs/byo/pusher"), help="byo_env.py's Pusher folder")
    ap.add_argument("--out", type=Path, default=Path("experiments/2026-12-21-pusher-contact/pusher_contact"))
    args = ap.parse_args()
    K, pose, radius_px = camera()
    datasets = {}
    for name in ("random", "seeking"):
        path = args.work / f"{name}.zarr"
        if path.exists():
            datasets[name] = measure(EpisodeStore.open(path), K, pose, radius_px)
    if not datasets:
        sys.exit(f"error: no random.zarr or seeking.zarr in {args.work} (run benchmarks/paper/byo_env.py first)")
    result = stamp({"work": str(args.work), "radius_px": radius_px, "object_top_m": OBJECT_TOP_M,
                    "datasets": datasets})
    write_report(args.out, result, markdown(result))
    print(markdown(result))


if __name__ == "__main__":
    main()
