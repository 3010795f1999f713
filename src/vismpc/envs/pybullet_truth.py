"""Cameras of PyBullet renders in vismpc's convention, for ground-truth hooks of PyBullet envs
(`vismpc.envs.ground_truth`: a hook may return world points with the camera that sees them).

A PyBullet env renders with `getCameraImage(width, height, viewMatrix, projectionMatrix)`, both
4x4 OpenGL matrices given as 16 floats in column-major order (what `computeViewMatrix*` and
`computeProjectionMatrix*` return). `opengl_camera` turns them into the pinhole `K [3,3]` and
`world_from_camera [4,4]` of `vismpc.envs.cameras` (OpenCV frame: x right, y down, z forward;
the centre of pixel [r, c] at (r, c)), so that `project(points, K, world_from_camera)` lands on
the pixels PyBullet drew; `pybullet_view_camera` does it for the yaw/pitch/distance view that
most PyBullet envs render from (panda-gym's `render_*` arguments among them).

This module needs no PyBullet to import: `opengl_camera` is pure numpy, and
`pybullet_view_camera` asks the env's own physics client for the matrices (so they are exactly
the ones its render used). Why here and not in a user's hook module: the matrix order, the y flip
and the half-pixel offset are easy to get wrong, and every PyBullet env needs the same answer.
"""

from __future__ import annotations

import numpy as np

from vismpc.errors import ConfigError

OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL's camera looks along -z with y up


def _matrix(flat, what: str) -> np.ndarray:
    m = np.asarray(flat, dtype=np.float64).reshape(-1)
    if m.size != 16 or not np.isfinite(m).all():
        raise ConfigError(f"{what}: need 16 finite numbers (a 4x4 OpenGL matrix, column-major), got {m.size}")
    return m.reshape(4, 4).T  # column-major -> the row-major matrix M with M @ [x, y, z, 1]


def opengl_camera(view_matrix, projection_matrix, height: int, width: int) -> dict:
    """`{"K": [3,3], "world_from_camera": [4,4]}` (lists, vismpc's convention) of an image of
    `height` x `width` pixels rendered with OpenGL `view_matrix` (world -> eye) and
    `projection_matrix` (eye -> clip), each 16 floats column-major as PyBullet gives them.

    With x_ndc = P00 x/z - P02 and y_ndc = -(P11 y/z + P12) in the OpenCV frame (x, y, z), and
    image row 0 at the top (y_ndc = +1), pixel centres at integer coordinates give
    fx = P00 w/2, cx = (1 - P02) w/2 - 1/2, fy = P11 h/2, cy = (1 + P12) h/2 - 1/2."""
    view, proj = _matrix(view_matrix, "view matrix"), _matrix(projection_matrix, "projection matrix")
    K = np.array([[proj[0, 0] * width / 2, 0.0, (1 - proj[0, 2]) * width / 2 - 0.5],
                  [0.0, proj[1, 1] * height / 2, (1 + proj[1, 2]) * height / 2 - 0.5],
                  [0.0, 0.0, 1.0]])
    world_from_camera = np.linalg.inv(view) @ OPENGL_FROM_OPENCV
    return {"K": K.tolist(), "world_from_camera": world_from_camera.tolist()}


def pybullet_view_camera(client, target, distance: float, yaw: float, pitch: float, roll: float, height: int,
                         width: int, fov: float = 60.0, near: float = 0.1, far: float = 100.0) -> dict:
    """`opengl_camera` of a render from `computeViewMatrixFromYawPitchRoll(target, distance, yaw,
    pitch, roll, upAxisIndex=2)` and `computeProjectionMatrixFOV(fov, width / height, near, far)`,
    the matrices computed by `client` (the `pybullet` module or a `BulletClient`)."""
    view = client.computeViewMatrixFromYawPitchRoll(cameraTargetPosition=list(np.asarray(target, float)),
                                                    distance=float(distance), yaw=float(yaw), pitch=float(pitch),
                                                    roll=float(roll), upAxisIndex=2)
    proj = client.computeProjectionMatrixFOV(fov=float(fov), aspect=float(width) / height, nearVal=float(near),
                                             farVal=float(far))
    return opengl_camera(view, proj, height, width)


def panda_gym_camera(env) -> dict:
    """The camera of a panda-gym env's `render()` (its `render_*` arguments; panda-gym 3 renders
    with a 60 degree field of view, near 0.1, far 100): `{"K", "world_from_camera"}`."""
    base = env.unwrapped
    missing = [a for a in ("sim", "render_width", "render_height", "render_distance", "render_yaw",
                           "render_pitch", "render_target_position") if not hasattr(base, a)]
    if missing:
        raise ConfigError(f"{type(base).__name__} is not a panda-gym env (no {', '.join(missing)})")
    return pybullet_view_camera(base.sim.physics_client, base.render_target_position, base.render_distance,
                                base.render_yaw, base.render_pitch, getattr(base, "render_roll", 0.0),
                                base.render_height, base.render_width)
