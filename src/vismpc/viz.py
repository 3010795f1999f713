"""Pictures for people: camera tiles, depth colouring, GIF writing."""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import numpy as np
from matplotlib import colormaps

from vismpc.atomic import write_atomic
from vismpc.errors import ConfigError


def colorize_depth(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """[...,h,w] depth in metres -> [...,h,w,3] uint8 (viridis, near = bright)."""
    d = np.asarray(depth, dtype=np.float32)
    lo = float(np.nanmin(d)) if lo is None else lo
    hi = float(np.nanmax(d)) if hi is None else hi
    t = 1.0 - np.clip((d - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    return (colormaps["viridis"](t)[..., :3] * 255).astype(np.uint8)


def upscale(images: np.ndarray, factor: int) -> np.ndarray:
    """[...,h,w,C] -> [...,h*f,w*f,C] by pixel repetition (keeps pixels crisp)."""
    return images.repeat(factor, axis=-3).repeat(factor, axis=-2)


def tile_episode(episode: dict[str, np.ndarray], cameras: list[str], scale: int = 3) -> np.ndarray:
    """Frames [T,H,W,3]: one column per camera, RGB on top and coloured depth below when present."""
    columns = []
    for cam in cameras:
        rows = [episode[f"rgb/{cam}"]]
        if f"depth/{cam}" in episode:
            rows.append(colorize_depth(episode[f"depth/{cam}"]))
        columns.append(np.concatenate(rows, axis=1))
    pad = np.full((*columns[0].shape[:2], 2, 3), 255, np.uint8)
    tiled = np.concatenate([x for c in columns for x in (c, pad)][:-1], axis=2)
    return upscale(tiled, scale)


def check_gif_path(path: str | Path, option: str = "--out") -> Path:
    """`path` if it can take a GIF: ends in .gif and is not a folder (checked before long work)."""
    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise ConfigError(f"{option} {path}: a GIF path must end in .gif")
    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a folder; give a file name ending in .gif")
    return path


def write_gif(path: str | Path, frames: np.ndarray, fps: float = 10.0) -> Path:
    """Writes frames [T,H,W,3] uint8 as a looping GIF: encoded in memory, then written atomically
    (`vismpc.atomic`: a stop or a full disk never leaves a torn GIF); creates the parent folder."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ConfigError(f"GIF frames must be [T,H,W,3] uint8, got {list(frames.shape)} {frames.dtype}")
    path = check_gif_path(path, "GIF")
    return write_atomic(path, iio.imwrite("<bytes>", frames, extension=".gif", duration=1000.0 / fps, loop=0))


def write_grid_image(path: str | Path, image: np.ndarray | dict[str, np.ndarray], title: str = "",
                     step: int = 8) -> Path:
    """Writes `image [h,w,3]` uint8 (or `{view name: image}`, side by side) as a PNG with a (row,
    col) grid every `step` pixels and the pixel indices on the axes, so a person can read off the
    pixels to click (pixel [r, c]'s centre is at (r, c), the library's convention). Rendered in
    memory, then written atomically (`vismpc.atomic`)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    views = {"": image} if not isinstance(image, dict) else image
    views = {name: np.asarray(im) for name, im in views.items()}
    for im in views.values():
        if im.ndim != 3 or im.shape[-1] != 3 or im.dtype != np.uint8:
            raise ConfigError(f"an image must be [h,w,3] uint8, got {list(im.shape)} {im.dtype}")
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ConfigError(f"{path}: the grid image is a PNG; give a path ending in .png")
    h, w = next(iter(views.values())).shape[:2]
    size = (max(4.0, w / 12), max(4.0, h / 12))
    fig, axes = plt.subplots(1, len(views), figsize=(size[0] * len(views), size[1]), dpi=100, squeeze=False)
    for ax, (name, im) in zip(axes[0], views.items(), strict=True):
        h, w = im.shape[:2]
        ax.imshow(im, interpolation="nearest", extent=(-0.5, w - 0.5, h - 0.5, -0.5))
        ax.set_xticks(range(0, w, step))
        ax.set_yticks(range(0, h, step))
        ax.set_xticks(range(w), minor=True)
        ax.set_yticks(range(h), minor=True)
        ax.grid(which="major", color="white", alpha=0.5, linewidth=0.6)
        ax.set_xlabel("col")
        ax.set_ylabel("row")
        ax.set_title(f"{title} {name}".strip(), fontsize=9)
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", bbox_inches="tight")
    finally:
        plt.close(fig)
    return write_atomic(path, buf.getvalue())
