"""Where the robot is in an image, learned from a dataset without labels (`RobotRegion`), and the
scene without the robot (`RobotRegion.background`).

In an episode of random-policy data the robot moves and objects mostly stand still (that is the
trouble interaction-seeking collection is for), so the per-pixel median of an episode's frames is the
scene without the robot, and the pixels of a frame that differ from it are where the robot is (and an
object the robot moved, rarely). `RobotRegion` keeps each frame's robot vector (its proprio) with that
mask and answers "where is the robot when its vector is r" with the mean mask of the `k` frames whose
standardised robot vectors are nearest r: objects stand at other places in other episodes, so their
pixels average away and the robot's do not. The median of the episode medians is the scene's
background (the table: objects that stand at other places in other episodes are gone from it).

It needs a robot vector that says where the robot is (a proprio of positions or joint angles, or
position-target actions); without one (the robot vector of an external env without `--proprio` is the
last action) the masks blur, and `quality`, the held-out masks' IoU, says so.

Images here are at the size the region is fitted for, float in [0,1] `[3,h,w]`; masks `[...,h,w]` in [0,1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from vismpc.data.windows import resize_images
from vismpc.errors import DatasetError
from vismpc.ops import to_float_images

LEVEL = 0.1  # a pixel differs from the scene without the robot when a channel differs by more (of 1)
QUERY_CHUNK = 1024  # robot vectors per nearest-neighbour query


def dilate(mask: Tensor, radius: int) -> Tensor:
    """`mask [...,h,w]` in [0,1] grown by `radius` pixels (a max over a (2r+1)^2 square)."""
    if radius <= 0:
        return mask
    lead = mask.shape[:-2]
    flat = mask.reshape(-1, 1, *mask.shape[-2:]).float()
    return F.max_pool2d(flat, 2 * radius + 1, stride=1, padding=radius).reshape(*lead, *mask.shape[-2:])


def differs(images: Tensor, reference: Tensor, level: float = LEVEL) -> Tensor:
    """Where `images [...,3,h,w]` differ from `reference [3,h,w]` by more than `level` in some
    channel: `[...,h,w]` float in {0,1}."""
    return ((images - reference).abs().amax(-3) > level).float()


@dataclass
class RobotRegion:
    """`region(robot [...,R]) -> masks [...,h,w]`, how likely each pixel is the robot's (see the module
    docstring). robot: the reference frames' standardised robot vectors `[N,R]`; masks: their masks
    `[N,h,w]` (uint8); mean, std `[R]`: the standardisation; background `[3,h,w]`; k: neighbours per
    query; quality: the held-out masks' mean IoU (NaN when no episode was held out)."""

    robot: Tensor
    masks: Tensor
    mean: Tensor
    std: Tensor
    background: Tensor
    k: int = 8
    quality: float = float("nan")
    spread: float = 1.0  # the references' median distance to their k-th nearest other reference (`novelty`'s unit)

    @property
    def size(self) -> tuple[int, int]:
        return tuple(self.masks.shape[-2:])

    def __call__(self, robot: Tensor) -> Tensor:
        robot = torch.as_tensor(robot, dtype=torch.float32)
        lead, r = robot.shape[:-1], robot.shape[-1]
        if r != self.robot.shape[1]:
            raise DatasetError(f"the robot region was learned from robot vectors of {self.robot.shape[1]} values, "
                               f"got {r}: use the dataset of this env")
        q = ((robot.reshape(-1, r).cpu() - self.mean) / self.std)
        k = min(self.k, len(self.robot))
        out = []
        for part in q.split(QUERY_CHUNK):
            idx = torch.cdist(part, self.robot).topk(k, largest=False).indices  # [Q,k]
            out.append(self.masks[idx].float().mean(1))
        return torch.cat(out).reshape(*lead, *self.size).to(robot.device)

    def novelty(self, robot: Tensor) -> Tensor:
        """`robot [...,R]` -> `[...]`: how far each robot vector is from the states the data visited, its
        standardised distance to the k-th nearest reference in units of `spread` (about 1 for a state
        like the data's, larger for one the data never reached: e.g. a fingertip lowered further than
        any random episode took it)."""
        robot = torch.as_tensor(robot, dtype=torch.float32)
        lead, r = robot.shape[:-1], robot.shape[-1]
        q = (robot.reshape(-1, r).cpu() - self.mean) / self.std
        k = min(self.k, len(self.robot))
        far = torch.cat([torch.cdist(part, self.robot).topk(k, largest=False).values[:, -1]
                         for part in q.split(QUERY_CHUNK)])
        return (far / self.spread).reshape(lead).to(robot.device)

    @classmethod
    def fit(cls, store, size: tuple[int, int], camera: str | None = None, k: int = 8, level: float = LEVEL,
            max_episodes: int = 200, max_frames: int = 6000, radius: int = 1, seed: int = 0) -> RobotRegion:
        """Learns the region from `store`'s frames of `camera` (default the first) at `size` (h, w):
        up to `max_episodes` episodes (evenly spaced), up to `max_frames` reference frames, masks grown
        by `radius` px. The last tenth of those episodes (at least one, when there are two or more)
        is held out once to measure `quality`; all of them are references after."""
        camera = camera or store.camera_names[0]
        if camera not in store.camera_names:
            raise DatasetError(f"{store.path}: no camera {camera!r}; it has {', '.join(store.camera_names)}")
        if store.n_episodes < 1:
            raise DatasetError(f"{store.path}: no episodes to learn where the robot is from")
        n = store.n_episodes
        chosen = np.unique(np.linspace(0, n - 1, min(max_episodes, n)).round()).astype(int)
        robots, masks, medians = [], [], []
        for e in chosen:
            ep = store.episode(int(e), [f"rgb/{camera}", "robot"])
            frames = to_float_images(resize_images(torch.from_numpy(ep[f"rgb/{camera}"]), *size), channels_last=False)
            median = frames.median(0).values  # [3,h,w]: the scene without the robot
            medians.append(median)
            masks.append(dilate(differs(frames, median, level), radius).to(torch.uint8))
            robots.append(torch.from_numpy(np.asarray(ep["robot"], np.float32)))
        background = torch.stack(medians).median(0).values
        held = max(1, round(0.1 * len(chosen))) if len(chosen) > 1 else 0
        quality = float("nan")
        if held:
            train = cls._build(robots[:-held], masks[:-held], background, k, max_frames, seed)
            truth = torch.cat(masks[-held:]).float()
            quality = mask_iou(train(torch.cat(robots[-held:])) > 0.5, truth > 0.5)
        return cls._build(robots, masks, background, k, max_frames, seed, quality)

    @classmethod
    def _build(cls, robots: list[Tensor], masks: list[Tensor], background: Tensor, k: int, max_frames: int,
               seed: int, quality: float = float("nan")) -> RobotRegion:
        robot, mask = torch.cat(robots), torch.cat(masks)
        if len(robot) > max_frames:
            keep = torch.from_numpy(np.sort(np.random.default_rng(seed).choice(len(robot), max_frames, replace=False)))
            robot, mask = robot[keep], mask[keep]
        mean, std = robot.mean(0), robot.std(0, unbiased=False)
        std = torch.where(std > 1e-6, std, torch.ones_like(std))
        ref = (robot - mean) / std
        k_other = min(k + 1, len(ref))  # each reference is its own nearest: the k-th other is the (k+1)-th
        far = torch.cat([torch.cdist(part, ref).topk(k_other, largest=False).values[:, -1]
                         for part in ref.split(QUERY_CHUNK)])
        spread = float(far.median()) if len(ref) > 1 else 1.0
        return cls(ref, mask, mean, std, background, k, quality, spread if spread > 1e-6 else 1.0)


def mask_iou(pred: Tensor, truth: Tensor) -> float:
    """Mean IoU of boolean masks `[N,h,w]` over the frames whose truth is not empty (NaN if none is)."""
    inter, union = (pred & truth).sum((-1, -2)).float(), (pred | truth).sum((-1, -2)).float()
    keep = truth.any(-1).any(-1)
    return float((inter[keep] / union[keep]).mean()) if keep.any() else float("nan")
