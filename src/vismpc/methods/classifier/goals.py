"""Goal examples made in simulation for the few-shot goal classifier (Visual Foresight §8.3.1).

A *task* is one relation between one ordered pair of objects ("the first left of the second"); its
positives and negatives are images of that pair in many relative placements, labelled from the
simulator's poses. As in the paper the pusher stands at a random spot in each image (it must not
decide success) and about a third of the images hold distractor objects. Training and evaluation
objects are disjoint in shape and colour (`object_catalogue`): L-shapes whose long arm is 5-6.5 cm
and hue in [0, 0.5) for training; long arm 6.5-8 cm and hue in [0.5, 1) for evaluation; 16 and 10
objects, their hues evenly spaced in the band, and the two objects of a pair at least `MIN_HUE_GAP` apart in hue.

Relations of object a to object b, by their centres `d = p_a - p_b` on the table (world x right and
y away from the `angled_south` camera, so "left"/"behind" are as that camera sees them):

    left_of / right_of / behind / in_front_of   angle of d within 35° of -x / +x / +y / -y and |d| > 7 cm
                                                 (negative: more than 70° off, or |d| < 5 cm)
    near / far                                   |d| < 13 cm / > 22 cm (negative: > 17 cm / < 18 cm)

Placements between a positive's and a negative's margins are labelled ambiguous (-1) and left out
of every task. `GoalExamples` holds one split: images `[N,h,w,3]` uint8, the pair of each image,
object poses `[N,2,3]` (x, y, yaw), whether it has distractors and labels `[N,R]` in {1, 0, -1};
it is written atomically to an `.npz` file read without unpickling.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from vismpc.envs.tasks import quat_yaw
from vismpc.errors import DatasetError

RELATIONS = ("left_of", "right_of", "behind", "in_front_of", "near", "far")
DIRECTIONS = {"left_of": np.pi, "right_of": 0.0, "behind": np.pi / 2, "in_front_of": -np.pi / 2}
SPLITS = {"train": {"arm": (0.05, 0.065), "hue": (0.0, 0.5), "seed": 0, "objects": 16},
          "eval": {"arm": (0.065, 0.08), "hue": (0.5, 1.0), "seed": 1, "objects": 10}}
SCENE = {"variant": "angled", "objects": "l-shape", "n_objects": 2, "depth": False}
CAMERA = "angled_south"
MIN_HUE_GAP = 0.075  # the two objects of a pair differ in hue by at least this (27 degrees)


def bearing_offset_deg(poses: np.ndarray, direction: str) -> np.ndarray:
    """How far `[...]` (degrees) object a's bearing from object b is from `DIRECTIONS[direction]`,
    for poses `[...,2,3]`: 0 on the direction's axis, 180 on the opposite side."""
    d = poses[..., 0, :2] - poses[..., 1, :2]
    angle = np.arctan2(d[..., 1], d[..., 0])
    return np.degrees(np.abs((angle - DIRECTIONS[direction] + np.pi) % (2 * np.pi) - np.pi))


def relation_labels(poses: np.ndarray) -> np.ndarray:
    """Labels `[...,R]` (1 positive, 0 negative, -1 ambiguous) of `RELATIONS` for object poses
    `[...,2,3]` (x, y, yaw of objects a and b)."""
    dist = np.linalg.norm(poses[..., 0, :2] - poses[..., 1, :2], axis=-1)
    labels = []
    for name in RELATIONS:
        if name in DIRECTIONS:
            off = bearing_offset_deg(poses, name)
            pos = (off < 35) & (dist > 0.07)
            neg = (off > 70) | (dist < 0.05)
        elif name == "near":
            pos, neg = dist < 0.13, dist > 0.17
        else:
            pos, neg = dist > 0.22, dist < 0.18
        labels.append(np.where(pos, 1, np.where(neg, 0, -1)))
    return np.stack(labels, -1).astype(np.int8)


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float, float]:
    i, f = int(h * 6) % 6, h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return (*[(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i], 1.0)


def catalogue_hues(split: str, n: int | None = None) -> np.ndarray:
    """The hues `[n]` of a split's catalogue (default size: the split's): the split's hue band cut
    into `n` equal slots, one object at each slot's centre, in a fixed shuffled order (so no two
    objects share a colour)."""
    band = SPLITS[split]
    n = n or band["objects"]
    lo, hi = band["hue"]
    return np.random.default_rng([band["seed"], 9]).permutation(lo + (np.arange(n) + 0.5) / n * (hi - lo))


def object_catalogue(split: str, n: int | None = None):
    """`n` L-shaped objects (ObjectSpec) of a split (default: 16 for training, 10 for evaluation):
    shapes and colours disjoint between splits."""
    from vismpc.envs.objects import random_l_shape

    if split not in SPLITS:
        raise DatasetError(f"unknown split {split!r}: {', '.join(SPLITS)}")
    band = SPLITS[split]
    rng = np.random.default_rng([band["seed"], 7])
    objects = []
    for hue in catalogue_hues(split, n):
        obj = random_l_shape(rng, "obj")
        while not band["arm"][0] <= obj.parts[0].half[0] < band["arm"][1]:
            obj = random_l_shape(rng, "obj")
        objects.append(replace(obj, rgba=_hsv(hue, rng.uniform(0.65, 1.0), rng.uniform(0.7, 1.0))))
    return objects


def object_pairs(split: str, n_pairs: int, n_objects: int | None = None) -> list[tuple[int, int]]:
    """`n_pairs` pairs (a, b) of a split's catalogue, no two of the same objects (fixed per split),
    in a random order each, whose hues differ by at least `MIN_HUE_GAP`, so the two objects of a task look different."""
    if split not in SPLITS:
        raise DatasetError(f"unknown split {split!r}: {', '.join(SPLITS)}")
    n_objects = n_objects or SPLITS[split]["objects"]
    hues = catalogue_hues(split, n_objects)
    rng = np.random.default_rng([SPLITS[split]["seed"], 8])
    gap = lambda a, b: min(abs(hues[a] - hues[b]), 1 - abs(hues[a] - hues[b]))
    all_pairs = [(a, b) for a in range(n_objects) for b in range(a + 1, n_objects) if gap(a, b) >= MIN_HUE_GAP]
    if n_pairs > len(all_pairs):
        raise DatasetError(f"{split}: at most {len(all_pairs)} pairs of {n_objects} objects with distinct colours, "
                           f"asked for {n_pairs}")
    chosen = [all_pairs[i] for i in rng.permutation(len(all_pairs))[:n_pairs]]
    return [(a, b) if flip else (b, a) for (a, b), flip in zip(chosen, rng.uniform(size=n_pairs) < 0.5, strict=True)]


def scene_objects(pair_objects, distractors: int, rng: np.random.Generator):
    """The env's object tuple: the pair named obj0/obj1, then `distractors` random small boxes."""
    from vismpc.envs.objects import random_distractor

    a, b = pair_objects
    return (replace(a, name="obj0"), replace(b, name="obj1"),
            *[random_distractor(rng, f"obj{2 + i}") for i in range(distractors)])


def random_placement(env, objects, rng: np.random.Generator, spread: float = 0.10) -> np.ndarray | None:
    """Arranges `objects` in `env` (a TabletopPushEnv of `SCENE`): object b uniform in the square
    of half-width `spread`, object a at 5-28 cm from it in a uniform direction, distractors anywhere
    on the table, random yaws and a random clear pusher; returns the settled poses `[2,3]` of the
    pair, or None when no placement without contact was found."""
    for _ in range(50):
        pb = rng.uniform(-spread, spread, 2)
        r, th = rng.uniform(0.05, 0.28), rng.uniform(-np.pi, np.pi)
        pa = pb + r * np.array([np.cos(th), np.sin(th)])
        if np.abs(pa).max() > 0.19:
            continue
        others = [rng.uniform(-0.18, 0.18, 2) for _ in range(len(objects) - 2)]
        poses = np.array([[*p, rng.uniform(-np.pi, np.pi)] for p in (pa, pb, *others)])
        if env.arrange(objects, poses, rng):
            return pair_poses(env)
    return None


def planar_poses(object_pose: np.ndarray) -> np.ndarray:
    """x, y, yaw `[O,3]` of object poses `[O,7]` (position, quaternion w x y z)."""
    poses = np.asarray(object_pose)
    return np.stack([poses[:, 0], poses[:, 1], quat_yaw(poses[:, 3:7])], 1)


def pair_poses(env) -> np.ndarray:
    """x, y, yaw `[2,3]` of objects 0 and 1 now."""
    return planar_poses(env.object_poses()[:2])


@dataclass
class GoalExamples:
    """One split of goal examples (see the module docstring for the fields)."""

    images: np.ndarray      # [N,h,w,3] uint8, camera CAMERA
    pairs: np.ndarray       # [N] index into pair_list
    pair_list: np.ndarray   # [P,2] object indices (a, b) in the split's catalogue
    poses: np.ndarray       # [N,2,3]
    distractors: np.ndarray  # [N] bool
    labels: np.ndarray      # [N,R] int8
    split: str

    def task_indices(self, pair: int, relation: int) -> tuple[np.ndarray, np.ndarray]:
        """(positive, negative) image indices of task (pair, relation)."""
        mine = self.pairs == pair
        lab = self.labels[:, relation]
        return np.flatnonzero(mine & (lab == 1)), np.flatnonzero(mine & (lab == 0))

    def tasks(self, min_positives: int) -> list[tuple[int, int]]:
        """Every (pair, relation) with at least `min_positives` positives and as many negatives."""
        out = []
        for p in range(len(self.pair_list)):
            for r in range(len(RELATIONS)):
                pos, neg = self.task_indices(p, r)
                if len(pos) >= min_positives and len(neg) >= min_positives:
                    out.append((p, r))
        return out

    def save(self, path: str | Path) -> Path:
        """Writes the `.npz` atomically (`vismpc.atomic`: a crash or a full disk leaves the old file or none)."""
        from vismpc.atomic import atomic_path

        path = Path(path)
        with atomic_path(path) as tmp:
            np.savez_compressed(tmp, images=self.images, pairs=self.pairs, pair_list=self.pair_list, poses=self.poses,
                                distractors=self.distractors, labels=self.labels, split=np.array(self.split),
                                relations=np.array(RELATIONS))
        return path

    @staticmethod
    def load(path: str | Path) -> GoalExamples:
        """Reads a file written by `save`, checking its arrays (never unpickles)."""
        path = Path(path)
        if not path.is_file():
            raise DatasetError(f"{path}: no goal-example file (make one with `vismpc train classifier --data` "
                               f"pointing at a new path, or `make_goal_examples`)")
        try:
            with np.load(path, allow_pickle=False) as f:
                d = {k: f[k] for k in f.files}
        except (OSError, ValueError) as e:
            raise DatasetError(f"{path}: not a readable goal-example file ({e})") from e
        need = ("images", "pairs", "pair_list", "poses", "distractors", "labels", "split", "relations")
        missing = [k for k in need if k not in d]
        if missing:
            raise DatasetError(f"{path}: not a goal-example file (missing {', '.join(missing)})")
        if tuple(d["relations"].tolist()) != RELATIONS:
            raise DatasetError(f"{path}: made with other relations {d['relations'].tolist()}")
        n = len(d["images"])
        if d["images"].ndim != 4 or d["images"].dtype != np.uint8 or any(
                len(d[k]) != n for k in ("pairs", "poses", "distractors", "labels")):
            raise DatasetError(f"{path}: inconsistent arrays (images {d['images'].shape}, labels {d['labels'].shape})")
        return GoalExamples(d["images"], d["pairs"], d["pair_list"], d["poses"], d["distractors"].astype(bool),
                            d["labels"], str(d["split"]))


def make_goal_examples(split: str, n_pairs: int, scenes_per_pair: int, seed: int = 0, size: int = 64,
                       distractor_fraction: float = 1 / 3, progress: bool = True) -> GoalExamples:
    """Renders `scenes_per_pair` random placements of each of `n_pairs` object pairs of `split`
    (`distractor_fraction` of them with two distractors) and labels them (`relation_labels`)."""
    from tqdm import tqdm

    from vismpc.envs.tabletop import TabletopPushEnv

    objects, pair_list = object_catalogue(split), object_pairs(split, n_pairs)
    envs = {d: TabletopPushEnv("angled", **{**SCENE, "n_distractors": d, "height": size, "width": size})
            for d in (0, 2)}
    images, pairs, poses, distract = [], [], [], []
    try:
        with tqdm(total=n_pairs * scenes_per_pair, desc=f"goal examples ({split})", disable=not progress) as bar:
            for p, (a, b) in enumerate(pair_list):
                rng = np.random.default_rng([seed, SPLITS[split]["seed"], p])
                for _ in range(scenes_per_pair):
                    d = 2 if rng.uniform() < distractor_fraction else 0
                    env = envs[d]
                    placed = random_placement(env, scene_objects((objects[a], objects[b]), d, rng), rng)
                    bar.update()
                    if placed is None:
                        continue
                    images.append(env.render_camera(CAMERA))
                    pairs.append(p)
                    poses.append(placed)
                    distract.append(d > 0)
    finally:
        for env in envs.values():
            env.close()
    poses = np.stack(poses)
    return GoalExamples(np.stack(images), np.array(pairs, np.int32), np.array(pair_list, np.int32), poses,
                        np.array(distract), relation_labels(poses), split)
