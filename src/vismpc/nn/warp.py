"""Pixel transformations of the video models (Visual Foresight §4): bilinear flow warping (eq. 1),
designated-pixel distribution propagation (eq. 2) and mask compositing (eqs. 3-4).

Pure tensor functions. Pixel convention as everywhere in vismpc (`vismpc.ops`, whose `pixel_grid`
`[h,w,2]` this module uses): continuous (row, col) with the centre of pixel [r, c] at (r, c). A
flow `[B,2,h,w]` holds, per output pixel, the (row, col) displacement by which content moves:
`warp(x, F)(p) = x(p - F(p))`, sampled bilinearly. A constant flow (dr, dc) therefore moves a
pattern by exactly (dr, dc) pixels.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from vismpc.errors import ConfigError
from vismpc.ops import pixel_grid, to_grid_sample


def warp(x: Tensor, flow: Tensor, padding: str = "border") -> Tensor:
    """Eq. 1: `x [B,C,h,w]` moved by `flow [B,2,h,w]` (row, col displacement), bilinear.

    Samples `x` at `p - flow(p)`; outside the image `padding` is 'border' (images) or 'zeros'
    (distributions).
    """
    if flow.shape[0] != x.shape[0] or flow.shape[1] != 2 or flow.shape[-2:] != x.shape[-2:]:
        raise ConfigError(f"flow must be [B,2,h,w] matching x {list(x.shape)}, got {list(flow.shape)}")
    if padding not in ("border", "zeros"):
        raise ConfigError(f"unknown warp padding {padding!r}: border or zeros")
    h, w = x.shape[-2:]
    src = pixel_grid(h, w, x.device, flow.dtype).permute(2, 0, 1) - flow  # [B,2,h,w] (row, col) to sample
    grid = to_grid_sample(src.permute(0, 2, 3, 1), h, w).to(x.dtype)  # [B,h,w,2]
    return F.grid_sample(x, grid, mode="bilinear", padding_mode=padding, align_corners=True)


def normalise(dists: Tensor, eps: float = 1e-8) -> Tensor:
    """Distributions `[...,h,w]` rescaled to sum to 1 over (h, w); an all-zero map becomes uniform,
    a map holding NaN or inf stays non-finite (so a broken model's costs are NaN, never plausible)."""
    total = dists.sum((-2, -1), keepdim=True)
    uniform = torch.full_like(dists, 1.0 / (dists.shape[-1] * dists.shape[-2]))
    return torch.where((total > eps) | ~torch.isfinite(total), dists / total.clamp_min(eps), uniform)


def propagate(dists: Tensor, flow: Tensor) -> Tensor:
    """Eq. 2: designated-pixel distributions `[B,P,h,w]` moved by `flow [B,2,h,w]`, renormalised."""
    return normalise(warp(dists, flow, padding="zeros"))


def composite(sources: Tensor, masks: Tensor) -> Tensor:
    """Eqs. 3-4: Σ_j M_j ⊙ S_j for sources `[B,S,C,h,w]` and masks `[B,S,h,w]` (sum to 1 over S)."""
    return (sources * masks.unsqueeze(2)).sum(1)


def point_distribution(points: Tensor, h: int, w: int) -> Tensor:
    """Distributions `[...,h,w]` concentrated at float (row, col) `points [...,2]`: the bilinear
    weights of the four pixels around each point (clamped into the image), summing to 1."""
    r = points[..., 0].clamp(0, h - 1)
    c = points[..., 1].clamp(0, w - 1)
    grid = pixel_grid(h, w, points.device, points.dtype).permute(2, 0, 1)  # [2,h,w]
    wr = (1 - (grid[0] - r[..., None, None]).abs()).clamp_min(0)
    wc = (1 - (grid[1] - c[..., None, None]).abs()).clamp_min(0)
    return normalise(wr * wc)


def expected_position(dists: Tensor) -> Tensor:
    """Mean (row, col) `[...,2]` of distributions `[...,h,w]` (each summing to 1)."""
    grid = pixel_grid(*dists.shape[-2:], dists.device, dists.dtype).permute(2, 0, 1)  # [2,h,w]
    return torch.einsum("...yx,kyx->...k", dists, grid)
