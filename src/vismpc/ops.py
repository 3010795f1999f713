"""Shared tensor ops: pixel grids, descriptor heatmaps, spatial expectations, sampling, cameras.

Pixel convention of the whole library: continuous (row, col) coordinates, the centre of pixel
index [r, c] lies at exactly (r, c); row grows downwards, col to the right. Intrinsics are OpenCV
pinhole matrices with col = fx * X / Z + cx and row = fy * Y / Z + cy in the camera frame, and
extrinsics are `world_from_camera` [4,4] transforms (see vismpc.envs.cameras).

Every function is batch-first and vectorised; the equation numbers refer to the appendix of
"Keypoints into the Future" (dense correspondence, eqs. 7-15).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


def pixel_grid(h: int, w: int, device: torch.device | str | None = None,
               dtype: torch.dtype = torch.float32) -> Tensor:
    """[h,w,2] (row, col) coordinates of every pixel centre."""
    rows = torch.arange(h, device=device, dtype=dtype)
    cols = torch.arange(w, device=device, dtype=dtype)
    return torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1)


def descriptor_distance_sq(desc: Tensor, ref: Tensor) -> Tensor:
    """Squared L2 distance of every pixel's descriptor to each reference, as |x|^2 - 2 x.d + |d|^2
    (one batched matmul, no [B,K,D,h,w] intermediate), clamped at zero against rounding.

    desc [B,D,h,w], ref [B or 1,K,D] -> [B,K,h,w]."""
    b, d, h, w = desc.shape
    flat = desc.reshape(b, d, h * w)
    cross = torch.matmul(ref, flat)  # [B,K,h*w]
    dist = flat.square().sum(1, keepdim=True) - 2 * cross + ref.square().sum(-1, keepdim=True)
    return dist.clamp_min(0).reshape(b, -1, h, w)


def descriptor_heatmap(desc: Tensor, ref: Tensor, eta: float) -> Tensor:
    """Unnormalised heatmap exp(-||I_D(p) - d||^2 / eta^2) (eq. 7), values in [0, 1].

    desc [B,D,h,w], ref [B or 1,K,D] -> [B,K,h,w]."""
    return torch.exp(-descriptor_distance_sq(desc, ref) / eta ** 2)


def normalize_heatmap(heatmap: Tensor, eps: float = 1e-12) -> Tensor:
    """Heatmap normalised to sum to one over the image (eq. 8). [B,K,h,w] -> [B,K,h,w]."""
    return heatmap / heatmap.sum(dim=(-2, -1), keepdim=True).clamp_min(eps)


def descriptor_distribution(desc: Tensor, ref: Tensor, eta: float) -> Tensor:
    """Normalised heatmap (eq. 8 of eq. 7) as a softmax, exact even where eq. 7 underflows.

    desc [B,D,h,w], ref [B or 1,K,D] -> [B,K,h,w], each map sums to one."""
    logits = -descriptor_distance_sq(desc, ref) / eta ** 2
    b, k, h, w = logits.shape
    return torch.softmax(logits.reshape(b, k, h * w), dim=-1).reshape(b, k, h, w)


def spatial_expectation(prob: Tensor) -> Tensor:
    """Expected (row, col) under each distribution (eq. 10). prob [B,K,h,w] -> [B,K,2]."""
    grid = pixel_grid(prob.shape[-2], prob.shape[-1], prob.device, prob.dtype)
    return torch.einsum("bkhw,hwc->bkc", prob, grid)


def spatial_soft_argmax(features: Tensor) -> Tensor:
    """Feature points of feature maps (the goal classifier's, VF §5.4.3): a softmax over each
    channel's pixels, then the expected (row, col), scaled to [-1, 1] (-1: the first row/column).
    features [B,C,h,w] -> [B,C,2]."""
    b, c, h, w = features.shape
    prob = torch.softmax(features.float().reshape(b, c, h * w), -1).reshape(b, c, h, w)
    rc = spatial_expectation(prob)
    scale = torch.tensor([max(h - 1, 1), max(w - 1, 1)], dtype=rc.dtype, device=rc.device)
    return 2 * rc / scale - 1


def expected_depth(prob: Tensor, depth: Tensor, valid: Tensor | None = None, eps: float = 1e-12) -> Tensor:
    """Expected depth over the pixels with valid depth only (eq. 11), renormalising the mass there.

    prob [B,K,h,w], depth [B,h,w], valid [B,h,w] bool (default: finite and > 0) -> [B,K]."""
    if valid is None:
        valid = torch.isfinite(depth) & (depth > 0)
    weight = prob * valid.unsqueeze(1).to(prob.dtype)
    depth = torch.where(valid, depth, torch.zeros_like(depth)).to(prob.dtype)
    return torch.einsum("bkhw,bhw->bk", weight, depth) / weight.sum(dim=(-2, -1)).clamp_min(eps)


def to_grid_sample(pts: Tensor, h: int, w: int) -> Tensor:
    """(row, col) pixel coordinates `[...,2]` -> grid_sample's (x, y) in [-1, 1] (align_corners=True)."""
    x = pts[..., 1] * (2.0 / max(w - 1, 1)) - 1.0
    y = pts[..., 0] * (2.0 / max(h - 1, 1)) - 1.0
    return torch.stack([x, y], dim=-1)


def bilinear_sample(img: Tensor, pts: Tensor, padding: str = "border") -> Tensor:
    """Bilinear values of img at continuous (row, col) points; outside the image 'border' clamps
    and 'zeros' gives 0 (beyond one pixel of the edge).

    img [B,C,h,w], pts [B,K,2] -> [B,K,C]."""
    grid = to_grid_sample(pts, *img.shape[-2:]).unsqueeze(2).to(img.dtype)  # [B,K,1,2]
    out = F.grid_sample(img, grid, mode="bilinear", padding_mode=padding, align_corners=True)
    return out.squeeze(-1).transpose(1, 2)


def sample_per_channel(maps: Tensor, pts: Tensor, padding: str = "border") -> Tensor:
    """Bilinear value of map k at point k. maps [B,K,h,w], pts [B,K,2] -> [B,K]."""
    b, k, h, w = maps.shape
    return bilinear_sample(maps.reshape(b * k, 1, h, w), pts.reshape(b * k, 1, 2), padding).reshape(b, k)


def to_float_images(images, device: torch.device | str | None = None, channels_last: bool = True) -> Tensor:
    """uint8 images (array or tensor) -> float in [0,1], `[...,h,w,3]` -> `[...,3,h,w]` (or, with
    `channels_last=False`, `[...,3,h,w]` kept as it is). The one uint8 -> float conversion."""
    x = torch.as_tensor(images).to(device)
    if channels_last:
        x = x.movedim(-1, -3)
    return x.float().div_(255.0).contiguous()


def unproject_points(pix: Tensor, depth: Tensor, K: Tensor, world_from_camera: Tensor) -> Tensor:
    """World points of (row, col) pixels at optical-axis depth.

    pix [B,N,2], depth [B,N], K [B or 1,3,3], world_from_camera [B or 1,4,4] -> [B,N,3]."""
    fx, fy = K[:, 0, 0].unsqueeze(-1), K[:, 1, 1].unsqueeze(-1)
    cx, cy = K[:, 0, 2].unsqueeze(-1), K[:, 1, 2].unsqueeze(-1)
    x = (pix[..., 1] - cx) / fx * depth
    y = (pix[..., 0] - cy) / fy * depth
    cam = torch.stack([x, y, depth], dim=-1)
    return cam @ world_from_camera[:, :3, :3].transpose(1, 2) + world_from_camera[:, None, :3, 3]


def project_points(world: Tensor, K: Tensor, world_from_camera: Tensor) -> tuple[Tensor, Tensor]:
    """(row, col) pixels and optical-axis depth of world points.

    world [B,N,3], K [B or 1,3,3], world_from_camera [B or 1,4,4] -> ([B,N,2], [B,N])."""
    rot = world_from_camera[:, :3, :3]
    cam = (world - world_from_camera[:, None, :3, 3]) @ rot  # R^T (p - t), row-vector form
    z = cam[..., 2]
    col = K[:, 0, 0].unsqueeze(-1) * cam[..., 0] / z + K[:, 0, 2].unsqueeze(-1)
    row = K[:, 1, 1].unsqueeze(-1) * cam[..., 1] / z + K[:, 1, 2].unsqueeze(-1)
    return torch.stack([row, col], dim=-1), z


@dataclass
class Localization:
    """Where reference descriptors are found in a descriptor image (the correspondence function g_c).

    pixels [B,K,2] (row, col) spatial expectation (eq. 10); confidence [B,K] in [0,1] (eq. 15);
    depth [B,K] expected depth (eq. 11) and world [B,K,3] when depth and cameras were given."""

    pixels: Tensor
    confidence: Tensor
    depth: Tensor | None = None
    world: Tensor | None = None


def localize(desc: Tensor, ref: Tensor, eta: float, depth: Tensor | None = None, K: Tensor | None = None,
             world_from_camera: Tensor | None = None, depth_valid: Tensor | None = None) -> Localization:
    """Localises reference descriptors in a descriptor image (appendix 6.3).

    desc [B,D,h,w], ref [B or 1,K,D]; optional depth [B,h,w] (+ depth_valid [B,h,w] bool) gives the
    expected depth, and with K [B or 1,3,3] and world_from_camera [B or 1,4,4] the world point."""
    prob = descriptor_distribution(desc, ref, eta)
    pixels = spatial_expectation(prob)
    confidence = sample_per_channel(descriptor_heatmap(desc, ref, eta), pixels)
    loc = Localization(pixels=pixels, confidence=confidence)
    if depth is not None:
        loc.depth = expected_depth(prob, depth, depth_valid)
        if K is not None and world_from_camera is not None:
            loc.world = unproject_points(pixels, loc.depth, K, world_from_camera)
    return loc
