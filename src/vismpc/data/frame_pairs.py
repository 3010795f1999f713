"""Frame pairs of one camera from an episode store, for models trained on (frame t, frame t+h) pairs
without labels: Visual Foresight's registration network, the Transporter keypoint autoencoder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from vismpc.data.store import EpisodeStore
from vismpc.data.windows import episode_bounds, resize_images, split_store
from vismpc.errors import DatasetError
from vismpc.ops import to_float_images


class FramePairs:
    """Frames of one camera from an episode store (uint8 `[N,3,h,w]`, resized once to `size` (h, w)
    unless it is (0, 0)), split by episode into train and held-out by the one rule of
    `vismpc.data.windows.split_store` (the last `val_fraction` of the original episodes);
    `train`, `val`: (starts, ends) of those episodes; `pairs(rng, n, gap, held_out)` draws (t, t+h) index pairs;
    `points [N,O,2]` are the objects' true projected points where the dataset has them."""

    def __init__(self, dataset_path: str | Path, camera: str, size: tuple[int, int] = (0, 0),
                 val_fraction: float = 0.1):
        store = EpisodeStore.open(dataset_path)
        if camera not in store.camera_names:
            raise DatasetError(f"{dataset_path}: no camera {camera!r} (has {', '.join(store.camera_names)}; choose "
                               f"one with --camera)")
        self.fingerprint = store.fingerprint()
        self.camera = next(c for c in store.attrs["cameras"] if c["name"] == camera)
        rgb = torch.from_numpy(np.asarray(store.array(f"rgb/{camera}")))
        h, w = size if size[0] else rgb.shape[1:3]
        self.size = (int(h), int(w))
        self.images = resize_images(rgb, *self.size)
        train, val = split_store(store, val_fraction)
        self.train = episode_bounds(store.episode_ends, train)
        self.val = episode_bounds(store.episode_ends, val) if len(val) else self.train  # (one episode: its own)
        if not len(self.train[0]) or int((self.train[1] - self.train[0]).max()) < 2:
            raise DatasetError(f"{dataset_path}: frame pairs need episodes of at least two frames")
        self.points = None  # [N,O,2] true projected object points, where the dataset has them
        if "object_points" in store.specs:
            from vismpc.envs.cameras import project

            pts = np.asarray(store.array("object_points"), dtype=np.float64).mean(2)
            pix = project(pts, np.array(self.camera["K"]), np.array(self.camera["world_from_camera"]))[..., :2]
            scale = np.array([self.size[0] / self.camera["height"], self.size[1] / self.camera["width"]])
            self.points = (pix + 0.5) * scale - 0.5

    def pairs(self, rng: np.random.Generator, n: int, gap: int, held_out: bool = False) -> np.ndarray:
        """`[n,2]` frame indices (t, t+h), h uniform in 1..gap (shorter in short episodes)."""
        starts, ends = self.val if held_out else self.train
        ep = rng.integers(len(starts), size=n)
        length = ends[ep] - starts[ep]
        h = np.minimum(rng.integers(1, gap + 1, size=n), length - 1)
        t = starts[ep] + (rng.random(n) * (length - h)).astype(np.int64)
        return np.stack([t, t + h], 1)

    def batch(self, idx: np.ndarray, device) -> tuple[Tensor, Tensor]:
        """Float images `[B,3,h,w]` of the pairs' first and second frames."""
        ims = to_float_images(self.images[torch.from_numpy(idx)], device, channels_last=False)
        return ims[:, 0], ims[:, 1]
