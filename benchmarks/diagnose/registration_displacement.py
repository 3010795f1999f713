"""Does the registration network R find an object that moved further than its training data's
motions? (The diagnosis of VF Table 3 with iCEM + reach: R's end-of-episode tracking error grows
from 2.4 to 9.4 px once pushes really move objects, and R was trained on random-policy data whose
objects move 3.2 px in 16 steps.)

A controlled test, no planning: in `--scenes` benchmark scenes (unseen seeds) object 0 is moved by
`d` cm in a random table-plane direction (and, in the `rotated` rows, also turned by a random yaw up
to 30 degrees), both frames rendered from R's camera with nothing else changed; R registers the
moved frame onto the reference (eqs. 7-9, `Registration.track`) and the error is the distance (px,
64x64) between where it finds the object's true reference point and where that point really is.
Scenes where the moved object would overlap the other object or leave the table are skipped.

    .venv/bin/python benchmarks/diagnose/registration_displacement.py \
        --out experiments/2026-12-21-registration-displacement/registration_displacement

Writes <out>.json and <out>.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vismpc.envs.visual_tasks import TEST_SEED_OFFSET, make_benchmark_env, object_pixels
from vismpc.evaluate.report import write_report
from vismpc.methods.video.registration import Registration

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

DISTANCES_CM = (0, 2, 4, 8, 12, 16, 20, 25, 30)
SEED_BASE = TEST_SEED_OFFSET + 77_000  # scenes no suite of ours uses


def yaw_quat(angle: float) -> np.ndarray:
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    import mujoco  # after vismpc.envs, which picks the offscreen renderer

    out = np.empty(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def moved_error(env, reg: Registration, camera: str, cam_index: int, rng: np.random.Generator, d_cm: float,
                rotate: bool) -> tuple[float, float] | None:
    """(R's error, the true displacement) in px for object 0 moved `d_cm`, or None if it would collide."""
    import mujoco
    reference = env.render_camera(camera)
    ref_px = object_pixels(env, cam_index)[0]
    addr = env._obj_qpos[0]
    saved = env.data.qpos.copy()
    direction = rng.uniform(0, 2 * np.pi)
    env.data.qpos[addr:addr + 2] += d_cm / 100 * np.array([np.cos(direction), np.sin(direction)])
    if rotate:
        env.data.qpos[addr + 3:addr + 7] = quat_mul(yaw_quat(rng.uniform(-np.pi / 6, np.pi / 6)),
                                                     env.data.qpos[addr + 3:addr + 7])
    mujoco.mj_forward(env.model, env.data)
    bodies = {env.model.body(o.name).id for o in env.objects[:2]}
    ok = all({env.model.geom_bodyid[c.geom1], env.model.geom_bodyid[c.geom2]} != bodies  # the objects apart
             for c in env.data.contact[:env.data.ncon])
    true_px = object_pixels(env, cam_index)[0]
    inside = bool(np.all((true_px > 2) & (true_px < np.array(reference.shape[:2]) - 2)))
    result = None
    if ok and inside:
        current = env.render_camera(camera)
        found, _, _ = reg.track(current, reference, ref_px[None])
        result = (float(np.linalg.norm(found[0].numpy() - true_px)), float(np.linalg.norm(true_px - ref_px)))
    env.data.qpos[:] = saved
    mujoco.mj_forward(env.model, env.data)
    return result


def markdown(res: dict) -> str:
    lines = [f"# R's localisation error against how far the object moved ({res['scenes']} scenes)", "",
             f"Registration network `{res['registration']}`; camera `{res['camera']}`; object 0 moved by d cm in a "
             "random table-plane direction (rotated: also a random yaw within ±30°), nothing else changed. Error: "
             "px (64x64) between where R finds the object's reference point and where it is; displacement: how far "
             "that point really moved (px). R's training data: objects moved 3.22 px in 16 steps on average.", "",
             "| d (cm) | displacement (px) | R's error, translated (px) | n "
             "| R's error, translated + rotated (px) | n |",
             "| --- | --- | --- | --- | --- | --- |"]
    for row in res["rows"]:
        t, r = row["translated"], row["rotated"]
        lines.append(f"| {row['d_cm']} | {t['displacement_px'][0]:.2f} "
                     f"| {t['error_px'][0]:.2f} ± {t['error_px'][1]:.2f} "
                     f"| {t['n']} | {r['error_px'][0]:.2f} ± {r['error_px'][1]:.2f} | {r['n']} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--registration", default="assets/demo/registration-angled")
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--out", default="experiments/2026-12-21-registration-displacement/registration_displacement")
    args = ap.parse_args()
    reg = Registration.load(args.registration)
    camera = reg.net.config.camera
    env = make_benchmark_env()
    cam_index = env.camera_names.index(camera)
    rng = np.random.default_rng(0)
    found: dict[tuple[float, bool], list[tuple[float, float]]] = {}
    for i in tqdm(range(args.scenes), desc="scenes"):
        env.reset(seed=SEED_BASE + i)
        for d in DISTANCES_CM:
            for rotate in (False, True):
                r = moved_error(env, reg, camera, cam_index, rng, d, rotate)
                if r is not None:
                    found.setdefault((d, rotate), []).append(r)
    env.close()

    def summary(values):
        arr = np.array(values or [(np.nan, np.nan)])
        return {"n": len(values), "error_px": [float(arr[:, 0].mean()), float(arr[:, 0].std())],
                "displacement_px": [float(arr[:, 1].mean()), float(arr[:, 1].std())]}

    rows = [{"d_cm": d, "translated": summary(found.get((d, False), [])), "rotated": summary(found.get((d, True), []))}
            for d in DISTANCES_CM]
    res = {"registration": args.registration, "camera": camera, "scenes": args.scenes, "rows": rows}
    write_report(args.out, stamp(res), markdown(res))


if __name__ == "__main__":
    main()
