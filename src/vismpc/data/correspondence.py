"""Self-supervised correspondence labels from depth and known cameras (no object ground truth).

Matches: pixels of camera a are lifted to the world with a's depth and projected into camera b;
a match is kept where b sees that same surface (b's depth agrees with the projected depth). The
object region is what rises above the table plane inside the workspace, minus the pusher, which is
removed using the robot's own recorded position (proprioception, not object ground truth).

Cameras are the dataset's dicts {"name", "height", "width", "K" [3][3], "world_from_camera" [4][4]};
pixels are continuous (row, col), the convention of vismpc.ops.

One camera, no depth (`sample_warp_pairs`): matches between an image and a synthetic warp of it
with a known homography (vismpc.nn.homography), drawn on a colour foreground region.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vismpc.envs.cameras import project, unproject
from vismpc.envs.tabletop import PUSHER_RADIUS


def _matrices(cam: dict) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(cam["K"], dtype=np.float64), np.asarray(cam["world_from_camera"], dtype=np.float64)


def depth_to_world(depth: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """World point of every pixel. depth [h,w] metres along the optical axis -> [h,w,3]."""
    rows, cols = np.meshgrid(np.arange(depth.shape[0]), np.arange(depth.shape[1]), indexing="ij")
    return unproject(rows.astype(np.float64), cols.astype(np.float64), depth.astype(np.float64), K,
                     world_from_camera)


def object_mask_from_depth(depth: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray, table_z: float = 0.0,
                           min_height: float = 0.004, max_height: float = 0.3, workspace: float = 0.35,
                           pusher_xy: np.ndarray | None = None, pusher_margin: float = 0.006) -> np.ndarray:
    """Pixels showing something above the table inside the workspace box, minus the pusher.

    depth [h,w] -> bool [h,w]. Keeps points with table_z + min_height < z < table_z + max_height and
    |x|, |y| < workspace; drops those within PUSHER_RADIUS + pusher_margin of pusher_xy [2] (x, y)."""
    depth = np.asarray(depth, dtype=np.float64)
    pts = depth_to_world(depth, np.asarray(K, dtype=np.float64), np.asarray(world_from_camera, dtype=np.float64))
    height = pts[..., 2] - table_z
    mask = np.isfinite(depth) & (depth > 0) & (height > min_height) & (height < max_height)
    mask &= (np.abs(pts[..., 0]) < workspace) & (np.abs(pts[..., 1]) < workspace)
    if pusher_xy is not None:
        mask &= np.hypot(pts[..., 0] - pusher_xy[0], pts[..., 1] - pusher_xy[1]) > PUSHER_RADIUS + pusher_margin
    return mask


def _nearest(img: np.ndarray, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Values of img [h,w] at the nearest pixel of each (row, col) [n,2], and whether it is inside."""
    h, w = img.shape
    idx = np.rint(pixels).astype(np.int64)
    inside = (idx[:, 0] >= 0) & (idx[:, 0] < h) & (idx[:, 1] >= 0) & (idx[:, 1] < w)
    r, c = np.clip(idx[:, 0], 0, h - 1), np.clip(idx[:, 1], 0, w - 1)
    return img[r, c], inside


def transfer_pixels(depth_a: np.ndarray, cam_a: dict, depth_b: np.ndarray, cam_b: dict, pixels_a: np.ndarray,
                    tolerance: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Like find_matches, also returning b's depth image value at each match ([n])."""
    pixels_a = np.asarray(pixels_a, dtype=np.float64).reshape(-1, 2)
    za, inside_a = _nearest(np.asarray(depth_a, dtype=np.float64), pixels_a)
    Ka, Ta = _matrices(cam_a)
    world = unproject(pixels_a[:, 0], pixels_a[:, 1], za, Ka, Ta)
    proj = project(world, *_matrices(cam_b))
    pixels_b, zb_proj = proj[:, :2], proj[:, 2]
    zb, inside_b = _nearest(np.asarray(depth_b, dtype=np.float64), pixels_b)
    with np.errstate(invalid="ignore"):
        valid = (inside_a & inside_b & np.isfinite(za) & (za > 0) & (zb_proj > 0)
                 & (np.abs(zb - zb_proj) < tolerance))
    return pixels_b, valid, zb


def find_matches(depth_a: np.ndarray, cam_a: dict, depth_b: np.ndarray, cam_b: dict, pixels_a: np.ndarray,
                 tolerance: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of camera b seeing the surface points at camera a's pixels, same time step.

    pixels_a [n,2] (row, col) -> (pixels_b [n,2], valid [n] bool). Valid: in both images, with
    depth, and visible in b: |b's depth at the projected pixel - projected depth| < tolerance (m)."""
    pixels_b, valid, _ = transfer_pixels(depth_a, cam_a, depth_b, cam_b, pixels_a, tolerance)
    return pixels_b, valid


@dataclass
class PairLabels:
    """Labels of one image pair (a, b), fixed sizes; invalid slots hold zeros and valid = False.

    match_a, match_b [M,2] (row, col); match_depth_b [M] metres; match_valid [M] bool;
    nonmatch_a, nonmatch_b [N,2]; nonmatch_valid [N] bool (first half on the object, rest off it)."""

    match_a: np.ndarray
    match_b: np.ndarray
    match_depth_b: np.ndarray
    match_valid: np.ndarray
    nonmatch_a: np.ndarray
    nonmatch_b: np.ndarray
    nonmatch_valid: np.ndarray


def _nonmatches(match_b: np.ndarray, region_b: np.ndarray, n: int, min_distance: float,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """For each of n true matches [n,2] in b, a pixel of region_b [m,2] at least min_distance away."""
    pixels, valid = np.zeros((n, 2)), np.zeros(n, dtype=bool)
    if len(region_b) == 0 or n == 0:
        return pixels, valid
    tries = region_b[rng.integers(0, len(region_b), size=(n, 8))].astype(np.float64)  # [n,8,2]
    far = np.linalg.norm(tries - match_b[:, None], axis=-1) >= min_distance
    first = np.argmax(far, axis=1)
    pixels = tries[np.arange(n), first]
    return pixels, far[np.arange(n), first]


def sample_training_pairs(depth_a: np.ndarray, cam_a: dict, depth_b: np.ndarray, cam_b: dict, rng: np.random.Generator,
                          n_matches: int = 64, n_nonmatches: int = 64, pusher_a: np.ndarray | None = None,
                          pusher_b: np.ndarray | None = None, tolerance: float = 0.01,
                          min_nonmatch_distance: float = 3.0, table_z: float = 0.0) -> PairLabels:
    """Matches on the object, and non-matches on and off it, for one pair of views of one time step.

    depth [h,w]; pusher_* [2] the robot's recorded x, y (to leave the pusher out of the object).
    Matches: object pixels of a seen by b. Non-matches pair a match's a-pixel with a b-pixel at least
    min_nonmatch_distance px from its true match: half on b's object region, half off it."""
    mask_a = object_mask_from_depth(depth_a, *_matrices(cam_a), table_z=table_z, pusher_xy=pusher_a)
    mask_b = object_mask_from_depth(depth_b, *_matrices(cam_b), table_z=table_z, pusher_xy=pusher_b)
    obj_a = np.argwhere(mask_a).astype(np.float64)
    pix_b, valid, zb = transfer_pixels(depth_a, cam_a, depth_b, cam_b, obj_a, tolerance)
    keep = np.flatnonzero(valid)
    idx = keep[rng.integers(0, len(keep), size=n_matches)] if len(keep) else np.zeros(n_matches, dtype=np.int64)
    match_valid = np.full(n_matches, len(keep) > 0)
    match_a = obj_a[idx] if len(keep) else np.zeros((n_matches, 2))
    match_b = pix_b[idx] if len(keep) else np.zeros((n_matches, 2))
    match_depth_b = zb[idx] if len(keep) else np.zeros(n_matches)
    na = rng.integers(0, n_matches, size=n_nonmatches)
    n_on = n_nonmatches // 2
    on_b, on_valid = _nonmatches(match_b[na[:n_on]], np.argwhere(mask_b), n_on, min_nonmatch_distance, rng)
    off_b, off_valid = _nonmatches(match_b[na[n_on:]], np.argwhere(~mask_b), n_nonmatches - n_on,
                                   min_nonmatch_distance, rng)
    return PairLabels(match_a=match_a, match_b=match_b, match_depth_b=match_depth_b, match_valid=match_valid,
                      nonmatch_a=match_a[na], nonmatch_b=np.concatenate([on_b, off_b]),
                      nonmatch_valid=match_valid[na] & np.concatenate([on_valid, off_valid]))


# ---- one camera, no depth: labels from known synthetic warps ---------------------------------------
def colour_foreground_mask(rgb: np.ndarray, threshold: float = 0.15) -> np.ndarray:
    """Pixels whose colour differs from their image's median colour (the table, in a tabletop
    image) by more than `threshold` in some channel (colours in [0, 1]); depth- and pose-free, so
    it keeps the pusher. rgb `[...,h,w,3]` uint8 -> bool `[...,h,w]`."""
    x = np.asarray(rgb, dtype=np.float32) / 255.0
    median = np.median(x.reshape(*x.shape[:-3], -1, 3), axis=-2)[..., None, None, :]
    return np.abs(x - median).max(axis=-1) > threshold


def sample_warp_pairs(homography: np.ndarray, shape: tuple[int, int], rng: np.random.Generator, n_matches: int = 64,
                      n_nonmatches: int = 64, region_a: np.ndarray | None = None,
                      min_nonmatch_distance: float = 3.0) -> PairLabels:
    """Labels of an image a and its warp b(q) = a(H^-1 q) (`vismpc.nn.homography.warp_image`).

    homography `[3,3]` maps (row, col) of a to b; shape (h, w) of both; region_a `[h,w]` bool: where
    matches are drawn (None, or no pixel of it landing in b: anywhere in a). Matches: pixels p of a
    with H p inside b (the others left the image and are dropped). Non-matches as for two views:
    a match's a-pixel with a b-pixel at least min_nonmatch_distance px from its true match, half on
    the warped region in b, half off it. match_depth_b is 0 (there is no depth)."""
    import torch

    from vismpc.nn.homography import warp_points

    h, w = shape
    H = np.asarray(homography, dtype=np.float64)

    def inside(p: np.ndarray) -> np.ndarray:
        return (p[:, 0] >= 0) & (p[:, 0] <= h - 1) & (p[:, 1] >= 0) & (p[:, 1] <= w - 1)

    def warp(M: np.ndarray, p: np.ndarray) -> np.ndarray:
        return warp_points(torch.from_numpy(M), torch.from_numpy(p)).numpy()

    grid = np.argwhere(np.ones((h, w), dtype=bool)).astype(np.float64)
    region = np.ones((h, w), dtype=bool) if region_a is None else np.asarray(region_a, dtype=bool)
    pix_a = np.argwhere(region).astype(np.float64)
    pix_b = warp(H, pix_a)
    keep = np.flatnonzero(inside(pix_b))
    if len(keep) == 0 and region_a is not None:  # the region left the image: anywhere instead
        region = np.ones((h, w), dtype=bool)
        pix_a, pix_b = grid, warp(H, grid)
        keep = np.flatnonzero(inside(pix_b))
    idx = keep[rng.integers(0, len(keep), size=n_matches)] if len(keep) else np.zeros(n_matches, dtype=np.int64)
    match_valid = np.full(n_matches, len(keep) > 0)
    match_a = pix_a[idx] if len(keep) else np.zeros((n_matches, 2))
    match_b = pix_b[idx] if len(keep) else np.zeros((n_matches, 2))
    src, inside_src = _nearest(region.astype(np.float64), warp(np.linalg.inv(H), grid))  # b's region: H(region_a)
    mask_b = ((src > 0) & inside_src).reshape(h, w)
    na = rng.integers(0, n_matches, size=n_nonmatches)
    n_on = n_nonmatches // 2
    on_b, on_valid = _nonmatches(match_b[na[:n_on]], np.argwhere(mask_b), n_on, min_nonmatch_distance, rng)
    off_b, off_valid = _nonmatches(match_b[na[n_on:]], np.argwhere(~mask_b), n_nonmatches - n_on,
                                   min_nonmatch_distance, rng)
    return PairLabels(match_a=match_a, match_b=match_b, match_depth_b=np.zeros(n_matches), match_valid=match_valid,
                      nonmatch_a=match_a[na], nonmatch_b=np.concatenate([on_b, off_b]),
                      nonmatch_valid=match_valid[na] & np.concatenate([on_valid, off_valid]))
