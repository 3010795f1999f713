"""Visual Foresight tasks: what a task is (a simulator state with designated and goal pixels in one
or more camera views) and where objects project in the camera images. Shared by the pushing
suites (`vismpc.evaluate.video_push`) and the gripper suites (`vismpc.evaluate.grasp_tasks`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vismpc.envs import TabletopPushEnv
from vismpc.envs.cameras import project


def object_pixels(env: TabletopPushEnv, camera: int = 0, points: np.ndarray | None = None) -> np.ndarray:
    """Projected (row, col) `[O,2]` of each object's mean top point (or of world `points [O,3]`)."""
    cam = env.camera_params()[camera]
    pts = env.object_points().mean(1) if points is None else points
    return project(pts, np.array(cam["K"]), np.array(cam["world_from_camera"]))[..., :2]


@dataclass
class Task:
    """A configuration: exact simulator state, designated and goal pixels `[P,2]` (row, col) in the
    first camera image, weights `[P]`, and the object index of each designated pixel."""

    seed: int
    state: object
    designated: np.ndarray
    goals: np.ndarray
    objects: tuple[int, ...]
    weights: tuple[float, ...]
    offsets: np.ndarray | None = None  # [P,2] clicked pixel minus its object's projected point
    goal_state: object = None  # a simulator state showing the goal (the goal image's scene), or None
    views: tuple[int, ...] = (0,)  # cameras; with several, designated pixels and goals are view-major [V*P,2]
    goal_point: np.ndarray | None = None  # [3] world target of object objects[0]'s centre (scored in cm)

    def tracked_pixels(self, env: TabletopPushEnv, object_points: np.ndarray | None = None) -> np.ndarray:
        """Ground-truth positions `[P,2]` of the designated pixels: each object's projected point
        plus the click offset (which ignores the object's rotation), now or for the simulator's
        `object_points [O,4,3]` (e.g. from an env info)."""
        pts = None if object_points is None else np.asarray(object_points).mean(1)
        pix = np.concatenate([object_pixels(env, v, pts)[list(self.objects)] for v in self.views])
        return pix if self.offsets is None else pix + self.offsets
