"""Camera placement, intrinsics, extrinsics and projection.

Pixel convention (used everywhere in vismpc): continuous (row, col) coordinates with the centre of
pixel index [r, c] at exactly (r, c); row grows downwards, col to the right. Intrinsics follow the
OpenCV pinhole model with u = col, v = row, and extrinsics are `world_from_camera` 4x4 matrices in
the OpenCV camera frame (x right, y down, z forward along the optical axis).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from vismpc.config import FieldError, check_finite

NAME = re.compile(r"[A-Za-z0-9_.-]+")  # a camera's name is an array name in the dataset and an MJCF name
MIN_FOVY = 1e-3  # degrees: below it the focal length is not a finite number at every image size
MAX_COORD = 1e4  # metres: pos and look-at coordinates (far beyond any scene, well inside float64 arithmetic)


@dataclass(frozen=True)
class CameraSpec:
    """A fixed camera: position and look-at point in world metres, vertical field of view."""

    name: str
    pos: tuple[float, float, float]
    lookat: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fovy_deg: float = 45.0

    def __post_init__(self) -> None:
        """Checked where a camera is made: finite numbers, a field of view in (0, 180) degrees, a
        look-at point away from the camera and a non-zero up vector (one line naming the field)."""
        owner = f"camera {self.name!r}"
        if not isinstance(self.name, str) or not NAME.fullmatch(self.name):
            raise FieldError(owner, "name", f"must be letters, digits, '_', '.' or '-', got {self.name!r}")
        check_finite(self, owner)
        if not MIN_FOVY <= self.fovy_deg < 180:
            raise FieldError(owner, "fovy_deg", f"must be in (0, 180) degrees (at least {MIN_FOVY}), "
                                                f"got {self.fovy_deg!r}")
        for field in ("pos", "lookat"):
            if max(abs(v) for v in getattr(self, field)) > MAX_COORD:
                raise FieldError(owner, field, f"must be within {MAX_COORD:g} m of the origin on each axis, "
                                               f"got {tuple(getattr(self, field))}")
        if np.linalg.norm(np.subtract(self.lookat, self.pos)) < 1e-6:
            raise FieldError(owner, "lookat", f"must differ from the camera's pos {tuple(self.pos)} (the "
                                              f"direction it looks in), got {tuple(self.lookat)}")
        if not any(self.up):
            raise FieldError(owner, "up", f"must be a non-zero direction, got {tuple(self.up)}")

    def axes(self) -> np.ndarray:
        """[3,3] world directions of the OpenCV camera axes as columns (x right, y down, z forward)."""
        pos, lookat, up = (np.asarray(v, dtype=np.float64) for v in (self.pos, self.lookat, self.up))
        up = up / np.abs(up).max()  # only its direction counts: scaled so that its cross product is finite
        forward = lookat - pos
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, up)
        for fallback in ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0)):  # looking straight along `up`: world y (or x) as up
            if np.linalg.norm(right) >= 1e-9:
                break
            right = np.cross(forward, np.array(fallback))
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        return np.stack([right, down, forward], axis=1)

    def mjcf_xyaxes(self) -> str:
        """MuJoCo `xyaxes` attribute: the camera's x (right) and y (up) axes in world coordinates."""
        axes = self.axes()
        right, up = axes[:, 0], -axes[:, 1]
        return " ".join(f"{v:.9f}" for v in (*right, *up))


def intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """[3,3] pinhole matrix K for square pixels and MuJoCo's vertical field of view."""
    focal = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def extrinsics(spec: CameraSpec) -> np.ndarray:
    """[4,4] world_from_camera transform (OpenCV camera frame)."""
    transform = np.eye(4)
    transform[:3, :3] = spec.axes()
    transform[:3, 3] = spec.pos
    return transform


def project(points_world: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """Projects [...,3] world points to [...,3] (row, col, depth); depth is along the optical axis
    (numpy front of `vismpc.ops.project_points`, in float64)."""
    import torch

    from vismpc.ops import project_points

    pts = np.asarray(points_world, dtype=np.float64)
    pix, depth = project_points(torch.from_numpy(pts.reshape(1, -1, 3)), torch.as_tensor(K, dtype=torch.float64)[None],
                                torch.as_tensor(world_from_camera, dtype=torch.float64)[None])
    return np.concatenate([pix[0].numpy(), depth[0, :, None].numpy()], -1).reshape(*pts.shape[:-1], 3)


def unproject(rows: np.ndarray, cols: np.ndarray, depth: np.ndarray, K: np.ndarray,
              world_from_camera: np.ndarray) -> np.ndarray:
    """Lifts pixels (row, col) with optical-axis depth (same shapes) to [...,3] world points
    (numpy front of `vismpc.ops.unproject_points`, in float64)."""
    import torch

    from vismpc.ops import unproject_points

    rows, cols, depth = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in (rows, cols, depth)))
    pix = torch.from_numpy(np.stack([rows, cols], -1).reshape(1, -1, 2))
    out = unproject_points(pix, torch.from_numpy(depth.reshape(1, -1)), torch.as_tensor(K, dtype=torch.float64)[None],
                           torch.as_tensor(world_from_camera, dtype=torch.float64)[None])
    return out[0].numpy().reshape(*rows.shape, 3)


def camera_params(spec: CameraSpec, height: int, width: int) -> dict:
    """JSON-able description of one camera: name, size, K and world_from_camera."""
    return {
        "name": spec.name,
        "height": height,
        "width": width,
        "fovy_deg": spec.fovy_deg,
        "K": intrinsics(spec.fovy_deg, height, width).tolist(),
        "world_from_camera": extrinsics(spec).tolist(),
    }
