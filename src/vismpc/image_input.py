"""The one check of every image a user hands in (the CLI's --goal-image(s), the page's uploads,
`vismpc.api`'s goal-image arrays): PNG or JPEG, 8-bit RGB, and the camera's size.

The rule, the same at every entry point: a goal image is a picture *of the camera*, so it must have
the camera image's exact (h, w) and is refused otherwise, never resized. The registration tracker
finds the goal pixel, clicked in camera coordinates, in the goal image, and the goal scorers
compare it with the camera's frames: a resized image of another size or aspect ratio would move
the clicked pixel and stretch the scene.

The pixel dimensions are read from the file's header (PIL opens lazily) and checked, against
`MAX_PIXELS` and the expected size, before anything is decoded, so a small file of a huge image
costs nothing."""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np

from vismpc.errors import ConfigError

MAX_PIXELS = 4096 * 4096  # far above any camera image; a larger header is refused before decoding
FORMATS = {"PNG": "PNG", "JPEG": "JPEG", "MPO": "JPEG"}  # PIL's format names (MPO: a multi-picture JPEG)
MODES = ("RGB", "RGBA", "P")  # 8-bit colour (a palette image becomes RGB)


def size_message(name: str, size: tuple[int, int], got: tuple[int, int]) -> str:
    """The one line of a goal image whose size is not the camera's."""
    return (f"{name} must be a {size[0]}x{size[1]} RGB image of the camera's view, got {got[0]}x{got[1]} "
            "(h x w; goal images are not resized)")


def read_image(source: str | Path | bytes, name: str, size: tuple[int, int] | None = None) -> np.ndarray:
    """A PNG/JPEG file (a path, or its bytes) as uint8 `[h,w,3]`, or a one-line ConfigError naming
    `name`: not a PNG or JPEG, unreadable, over `MAX_PIXELS`, not 8-bit RGB, or (given `size`, the
    expected (h, w)) of another size. The header is checked before the pixels are decoded."""
    from PIL import Image

    if isinstance(source, str | Path):
        path = Path(source)
        if not path.is_file():
            raise ConfigError(f"{name}: {path}: no such file")
        name = f"{name} {path}"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            image = Image.open(io.BytesIO(source) if isinstance(source, bytes) else source)
    except Image.DecompressionBombError:
        raise ConfigError(f"{name} is over the {MAX_PIXELS:,}-pixel limit") from None
    except Exception as exc:  # PIL raises several types for files it cannot identify
        raise ConfigError(f"{name} is not a readable image ({type(exc).__name__})") from None
    with image:
        if image.format not in FORMATS:
            raise ConfigError(f"{name} must be a PNG or JPEG file, got {image.format or 'an unknown format'}")
        w, h = image.size
        if w * h > MAX_PIXELS:
            raise ConfigError(f"{name} is {h}x{w}: over the {MAX_PIXELS:,}-pixel limit")
        if image.mode not in MODES:
            raise ConfigError(f"{name} must be an 8-bit RGB image, got mode {image.mode}")
        if size is not None and (h, w) != tuple(size):
            raise ConfigError(size_message(name, size, (h, w)))
        try:
            image.load()
            pixels = np.asarray(image.convert("RGB"), np.uint8)
        except Exception as exc:  # truncated or corrupt data: the decoders raise several types
            raise ConfigError(f"{name} is not a readable image ({type(exc).__name__})") from None
    return np.ascontiguousarray(pixels)


def check_image(image, name: str, size: tuple[int, int] | None = None) -> np.ndarray:
    """An in-memory image (uint8 `[h,w,3]`, or `[K,h,w,3]` for a set) checked by the same rule as
    `read_image`: 8-bit RGB and, given `size` (h, w), the camera's size; else a one-line ConfigError."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (3, 4) or image.shape[-1] != 3:
        raise ConfigError(f"{name} must be an 8-bit RGB image [h,w,3], got {image.dtype} {list(image.shape)}")
    if size is not None and image.shape[-3:-1] != tuple(size):
        raise ConfigError(size_message(name, size, image.shape[-3:-1]))
    return image
