"""Foresight: does the model predict where objects go? (prediction, apart from planning)

On held-out episodes of the training dataset, a designated pixel is put on each object's projected
ground-truth point in the last context frame (I_0) and pushed through the model's predictions of the
episode's real actions (eq. 2, no real frames after I_0). The error is the distance (pixels of the
dataset's camera image) between the distribution's mean and the object's true projected point after
`STEPS` = 5, 10 and 15 predicted steps, per window class:

  pusher:  the object moved (> `MOVED_M`) and touched the pusher during the window
  object:  it moved, touched another object and never the pusher: a push passed on by an object
  still:   it did not move (the model should keep it in place)

Beside the error: how far the model moves the pixel against how far the object really went, the
ratio of predicted to true motion (`motion_ratio_step{t}`, 1: as far, below 1: the model holds the
object back; read it on the moved classes, a still object's true motion is about 0).

Contacts come from the dataset's `object_contacts` (MuJoCo's contacts at each frame); datasets
collected before it existed only separate `moved` from `still`.

The metric needs no video-model code (the model and its `VideoSequences` come in as arguments), so
`vismpc.methods.video.model` imports it for training; `vismpc.methods.video.foresight` adds a
checkpoint's foresight on its own dataset on top of both.
"""

from __future__ import annotations

import numpy as np
import torch

from vismpc.data.store import EpisodeStore
from vismpc.envs.cameras import project
from vismpc.metrics import mean_std
from vismpc.nn.warp import expected_position, point_distribution

STEPS = (5, 10, 15)
MOVED_M = 0.01  # an object "moved" when its mean point travels more than 1 cm in the window
CLASSES = ("pusher", "object", "still", "moved")


class ForesightWindows:
    """Held-out windows of `context + max(STEPS)` frames with ground truth, `per_class` of each class.

    Built from `data` (a `VideoSequences`, its held-out episodes and resized images) and the store at
    `dataset_path` (object points, contacts, camera). Attributes: `starts [W]` window starts,
    `objects [W]` object index, `labels [W]` class names, `truth [W,H,2]` true (row, col) after each
    predicted step and `first [W,2]` on I_0, in observation pixels of a `obs_size` image.
    """

    def __init__(self, data, dataset_path, camera: str, context: int, per_class: int = 32, seed: int = 0):
        store = EpisodeStore.open(dataset_path)
        cam = next(c for c in store.attrs["cameras"] if c["name"] == camera)
        self.obs_size = (int(cam["height"]), int(cam["width"]))
        self.context, self.horizon = context, max(STEPS)
        points = np.asarray(store.array("object_points"), dtype=np.float64).mean(2)  # [N,O,3]
        contacts = np.asarray(store.array("object_contacts")) if "object_contacts" in store.specs else None
        pix = project(points, np.array(cam["K"]), np.array(cam["world_from_camera"]))[..., :2]  # [N,O,2]
        length = context + self.horizon
        rows = []
        for a, e in zip(*data.val_bounds, strict=True):
            for s in range(a, e - length + 1, max(1, self.horizon // 3)):
                window = slice(s + context - 1, s + length)  # I_0 and the predicted frames
                moved = np.linalg.norm(np.diff(points[window, :, :2], axis=0), axis=-1).sum(0) > MOVED_M  # path [O]
                for k in range(points.shape[1]):
                    rows.append((s, k, _label(moved[k], None if contacts is None else contacts[window, k])))
        rng = np.random.default_rng(seed)
        picked = []
        for name in CLASSES:
            idx = [i for i, r in enumerate(rows) if r[2] == name]
            picked += list(rng.choice(idx, size=min(per_class, len(idx)), replace=False)) if idx else []
        picked.sort()
        self.starts = np.array([rows[i][0] for i in picked], dtype=np.int64)
        self.objects = np.array([rows[i][1] for i in picked], dtype=np.int64)
        self.labels = [rows[i][2] for i in picked]
        frames = self.starts[:, None] + context - 1 + np.arange(self.horizon + 1)  # [W,H+1]
        track = pix[frames, self.objects[:, None]] if len(picked) else np.zeros((0, self.horizon + 1, 2))
        self.first, self.truth = track[:, 0], track[:, 1:]

    def __len__(self) -> int:
        return len(self.starts)


def _label(moved: bool, contacts: np.ndarray | None) -> str | None:
    """Class of one object in one window from whether it moved and its contacts `[T,2]` (or None)."""
    if not moved:
        return "still"
    if contacts is None:
        return "moved"
    if contacts[:, 0].any():
        return "pusher"
    return "object" if contacts[:, 1].any() else None


@torch.no_grad()
def foresight_error(model, data, windows: ForesightWindows, device, chunk: int = 64) -> dict:
    """Per class: mean and std of the propagated designated-pixel mean's error (px) after each of
    `STEPS` predicted steps, the same for a model that predicts no motion (`no_motion_*`: the
    true displacement), the predicted displacement from I_0 (`pred_motion_*`), the ratio of
    predicted to true motion (`motion_ratio_step{t}`: means over the class's windows) and the
    number of windows. `model` a VideoPredictor, `data` the
    `VideoSequences` the windows came from (model-size images)."""
    cfg = model.config
    scale = torch.tensor([cfg.height / windows.obs_size[0], cfg.width / windows.obs_size[1]])
    means = []
    was_training = model.training
    model.eval()
    for part in np.array_split(np.arange(len(windows)), max(1, -(-len(windows) // chunk))):
        if len(part) == 0:
            continue
        batch = data.batch(windows.starts[part], cfg.context, device, length=cfg.context + windows.horizon)
        c = cfg.context
        pts = (torch.as_tensor(windows.first[part], dtype=torch.float32) + 0.5) * scale - 0.5  # [B,2] model px
        dists = point_distribution(pts[:, None], cfg.height, cfg.width).to(device)  # [B,1,h,w]
        out = model(batch["images"][:, :c], batch["robot"][:, :c], batch["actions"], dists=dists)
        means.append((expected_position(out.pixel_dists[:, :, 0]).float().cpu() + 0.5) / scale - 0.5)  # [B,H,2]
    model.train(was_training)
    mean = torch.cat(means).numpy() if means else np.zeros((0, windows.horizon, 2))
    err = np.linalg.norm(mean - windows.truth, axis=-1)  # [W,H]
    moved = np.linalg.norm(mean - windows.first[:, None], axis=-1)  # [W,H] predicted displacement from I_0
    still = np.linalg.norm(windows.truth - windows.first[:, None], axis=-1)  # [W,H] error of predicting no motion
    labels = np.array(windows.labels)
    out = {}
    for name in CLASSES:
        sel = labels == name if len(labels) else np.zeros(0, bool)
        if sel.any():
            out[name] = {"n": int(sel.sum()), **{f"step{t}_px": mean_std(err[sel, t - 1]) for t in STEPS},
                         **{f"no_motion_step{t}_px": mean_std(still[sel, t - 1]) for t in STEPS},
                         **{f"pred_motion_step{t}_px": mean_std(moved[sel, t - 1]) for t in STEPS},
                         **{f"motion_ratio_step{t}": motion_ratio(moved[sel, t - 1], still[sel, t - 1])
                            for t in STEPS}}
    return out


def motion_ratio(predicted, true) -> float | None:
    """Mean predicted over mean true displacement `[W]` (px) of a class after one step count: 1 when the
    model moves objects as far as they go, below 1 when it under-predicts motion (None: nothing moved)."""
    total = float(np.mean(true))
    return round(float(np.mean(predicted)) / total, 4) if total > 1e-6 else None


def describe_foresight(metrics: dict | None) -> str:
    """One line: 'pusher (n=32) 1.2 / 2.3 / 3.4 px (no motion 2.0 / 4.1 / 6.3); ...' after 5 / 10 / 15 steps."""
    if not metrics:
        return "foresight: not measured"
    parts = []
    for name, m in metrics.items():
        model = " / ".join(f"{m[f'step{t}_px'][0]:.2f}" for t in STEPS)
        still = " / ".join(f"{m[f'no_motion_step{t}_px'][0]:.2f}" for t in STEPS if f"no_motion_step{t}_px" in m)
        parts.append(f"{name} (n={m['n']}) {model} px" + (f" (no motion {still})" if still else ""))
    return (f"foresight error of the designated-pixel mean after {' / '.join(map(str, STEPS))} predicted steps: "
            + "; ".join(parts))
