"""Synthetic image warps with known correspondence: random homographies (perspective, rotation,
scale, translation, crop/rescale) and colour jitter, for training descriptors from one image.

Pure functions. Pixel convention as everywhere in vismpc: continuous (row, col), the centre of
pixel [r, c] at (r, c). A homography `H [3,3]` acts on homogeneous (row, col, 1) column vectors and
maps a pixel p of the source image a to q ~ H p in the warped image b; `warp_image` makes b with
b(q) = a(H^-1 q), so a point drawn at p in a shows at `warp_points(H, p)` in b.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from vismpc.errors import ConfigError
from vismpc.ops import pixel_grid, to_grid_sample


@dataclass(frozen=True)
class WarpConfig:
    """Ranges of the random warp (moderate by default). Geometry in units of the image: rotation in
    radians uniform in [-rotation, rotation] about the centre, scale log-uniform in `scale`, shifts
    uniform in [-translation, translation] of the image size, perspective terms uniform in
    [-perspective, perspective] (on centred coordinates in [-1, 1]), then a crop of side fraction
    uniform in [crop, 1] at a random place, rescaled to the full size (crop = 1: none). Colours in
    [0, 1]: brightness offset uniform in [-brightness, brightness], contrast factor in 1 ± contrast
    about the image mean, per-channel gain in 1 ± gain (a hue-like shift)."""

    rotation: float = math.pi / 4
    scale: tuple[float, float] = (0.8, 1.25)
    translation: float = 0.1
    perspective: float = 0.1
    crop: float = 0.8
    brightness: float = 0.1
    contrast: float = 0.2
    gain: float = 0.1

    def __post_init__(self) -> None:
        object.__setattr__(self, "scale", tuple(float(s) for s in self.scale))
        lo, hi = self.scale
        bad = [name for name, ok in (("rotation", 0 <= self.rotation <= math.pi), ("scale", 0 < lo <= hi),
                                     ("translation", 0 <= self.translation < 1),
                                     ("perspective", 0 <= self.perspective < 0.5), ("crop", 0 < self.crop <= 1),
                                     ("brightness", 0 <= self.brightness < 1), ("contrast", 0 <= self.contrast < 1),
                                     ("gain", 0 <= self.gain < 1)) if not ok]
        if bad:
            raise ConfigError(f"warp: out-of-range {', '.join(bad)} (rotation in [0, pi], 0 < scale[0] <= scale[1], "
                              f"crop in (0, 1], perspective < 0.5, the rest in [0, 1))")


def homography(rotation: float = 0.0, scale: float = 1.0, translation=(0.0, 0.0), perspective=(0.0, 0.0),
               size: tuple[int, int] = (2, 2)) -> np.ndarray:
    """T(translation) R(rotation) S(scale) P(perspective) about the centre of an image of `size`
    (h, w), in pixels: `[3,3]` float64. Geometry is in centred units u = (p - centre) / s with
    s = max(h-1, w-1) / 2; translation (row, col) is in pixels; P = [[1,0,0],[0,1,0],[p_r,p_c,1]]."""
    h, w = size
    s = max(h - 1, w - 1, 1) / 2
    norm = np.array([[1 / s, 0, -(h - 1) / 2 / s], [0, 1 / s, -(w - 1) / 2 / s], [0, 0, 1]])
    c, sn = math.cos(rotation), math.sin(rotation)
    rot = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
    shift = np.array([[1, 0, translation[0] / s], [0, 1, translation[1] / s], [0, 0, 1]])
    persp = np.array([[1, 0, 0], [0, 1, 0], [perspective[0], perspective[1], 1]])
    H = np.linalg.inv(norm) @ shift @ rot @ np.diag([scale, scale, 1.0]) @ persp @ norm
    return H / H[2, 2]


def crop_homography(origin: tuple[float, float], fraction: float) -> np.ndarray:
    """The crop starting at pixel `origin` (row, col) with side `fraction` of the image, rescaled to
    the full size: p -> (p - origin) / fraction, `[3,3]`."""
    return np.array([[1 / fraction, 0, -origin[0] / fraction], [0, 1 / fraction, -origin[1] / fraction], [0, 0, 1]])


def sample_homography(rng: np.random.Generator, h: int, w: int, cfg: WarpConfig = WarpConfig()) -> np.ndarray:
    """A random warp of an h x w image (see WarpConfig), geometry then crop: `[3,3]` float64."""
    lo, hi = np.log(cfg.scale)
    H = homography(rotation=rng.uniform(-cfg.rotation, cfg.rotation), scale=float(np.exp(rng.uniform(lo, hi))),
                   translation=rng.uniform(-cfg.translation, cfg.translation, 2) * (h - 1, w - 1),
                   perspective=rng.uniform(-cfg.perspective, cfg.perspective, 2), size=(h, w))
    frac = rng.uniform(cfg.crop, 1.0)
    origin = rng.uniform(0, 1, 2) * (1 - frac) * (h - 1, w - 1)
    H = crop_homography(origin, frac) @ H
    return H / H[2, 2]


def warp_points(H: Tensor, pts: Tensor) -> Tensor:
    """q ~ H p for (row, col) points: H `[...,3,3]`, pts `[...,N,2]` -> `[...,N,2]` (no clipping)."""
    homog = torch.cat([pts, torch.ones_like(pts[..., :1])], dim=-1)
    out = homog @ H.to(pts.dtype).transpose(-1, -2)
    return out[..., :2] / out[..., 2:]


def warp_image(images: Tensor, H: Tensor, size: tuple[int, int] | None = None) -> tuple[Tensor, Tensor]:
    """b(q) = a(H^-1 q), bilinear; pixels whose source lies outside a are 0 and not valid.

    images `[B,C,h,w]`, H `[B,3,3]` (a -> b), size (h', w') of b (default a's) ->
    (warped `[B,C,h',w']`, valid `[B,h',w']` bool)."""
    b, _, h, w = images.shape
    ho, wo = size or (h, w)
    grid = pixel_grid(ho, wo, images.device, torch.float32).reshape(1, ho * wo, 2).expand(b, -1, -1)
    src = warp_points(torch.linalg.inv(H.to(images.device, torch.float64)).float(), grid)  # [B,h'w',2]
    valid = (src[..., 0] >= 0) & (src[..., 0] <= h - 1) & (src[..., 1] >= 0) & (src[..., 1] <= w - 1)
    g = to_grid_sample(src, h, w).reshape(b, ho, wo, 2).to(images.dtype)
    out = F.grid_sample(images, g, mode="bilinear", padding_mode="zeros", align_corners=True)
    valid = valid.reshape(b, ho, wo)
    return out * valid[:, None].to(out.dtype), valid


def sample_jitter(rng: np.random.Generator, n: int, cfg: WarpConfig = WarpConfig()) -> dict[str, Tensor]:
    """Random colour jitter parameters of n images: gain `[n,3]`, contrast `[n]`, brightness `[n]`."""
    return {"gain": torch.from_numpy(rng.uniform(1 - cfg.gain, 1 + cfg.gain, (n, 3))).float(),
            "contrast": torch.from_numpy(rng.uniform(1 - cfg.contrast, 1 + cfg.contrast, n)).float(),
            "brightness": torch.from_numpy(rng.uniform(-cfg.brightness, cfg.brightness, n)).float()}


def jitter_colours(images: Tensor, gain: Tensor, contrast: Tensor, brightness: Tensor) -> Tensor:
    """((x - mean) * contrast + mean) * gain + brightness, clamped to [0, 1]; the mean is per image.

    images `[B,3,h,w]` in [0,1], gain `[B,3]`, contrast `[B]`, brightness `[B]` -> `[B,3,h,w]`."""
    mean = images.mean(dim=(1, 2, 3), keepdim=True)
    out = ((images - mean) * contrast[:, None, None, None] + mean) * gain[:, :, None, None]
    return (out + brightness[:, None, None, None]).clamp(0, 1)
