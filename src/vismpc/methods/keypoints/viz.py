"""How keypoint predictions are drawn: GIFs of keypoint MPC episodes, by a runner hook while the
episode runs (`KeypointOverlay`): current keypoints, goal keypoints and the planned pusher path,
all projected from world-frame latents into the first camera image."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import torch

from vismpc.control import Hook, PlanEvent, StepEvent
from vismpc.envs.cameras import project
from vismpc.methods.keypoints.dynamics import split_latent
from vismpc.viz import upscale

GOAL, CURRENT, PLAN = (255, 60, 60), (40, 120, 255), (255, 230, 0)
PUSHER_Z = 0.034  # the pusher tip's height above the table (m), where its planned path is drawn


def draw_marks(img: np.ndarray, pixels: np.ndarray, color: tuple[int, int, int], scale: int,
               radius: int = 1, ring: bool = False) -> None:
    """Draws small squares (or rings) in-place on an upscaled image [H,W,3] at (row, col) pixels of
    the original image (pixel centres at integers)."""
    h, w = img.shape[:2]
    for r, c in np.asarray(pixels, dtype=np.float64).reshape(-1, 2):
        if not (np.isfinite(r) and np.isfinite(c)):
            continue
        rr, cc = int(round((r + 0.5) * scale - 0.5)), int(round((c + 0.5) * scale - 0.5))
        r0, r1, c0, c1 = max(rr - radius, 0), min(rr + radius + 1, h), max(cc - radius, 0), min(cc + radius + 1, w)
        if r0 >= r1 or c0 >= c1:
            continue
        patch = img[r0:r1, c0:c1]
        if ring and patch.shape[0] > 2 and patch.shape[1] > 2:
            inner = patch[1:-1, 1:-1].copy()
            patch[:] = color
            patch[1:-1, 1:-1] = inner
        else:
            patch[:] = color


def latent_pixels(latents: torch.Tensor, cam: dict, pusher_z: float = PUSHER_Z, dims: int = 3
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Image pixels of latents [...,dz]: keypoints [...,K',2] and pusher [...,2] (row, col). World
    keypoints (dims 3) are projected; image keypoints (dims 2, normalised) are scaled to pixels."""
    kp, pusher = split_latent(latents.float().cpu(), dims)
    K, T = np.array(cam["K"]), np.array(cam["world_from_camera"])
    if dims == 2:
        kp_px = kp.numpy() * np.array([cam["height"] - 1, cam["width"] - 1], dtype=np.float64)
    else:
        kp_px = project(kp.numpy(), K, T)[..., :2]
    p3 = np.concatenate([pusher.numpy(), np.full((*pusher.shape[:-1], 1), pusher_z)], -1)
    return kp_px, project(p3, K, T)[..., :2]


class LatentOverlay(Hook, ABC):
    """Runner hook collecting one GIF frame per plan of a latent world model's episode, plus the
    final frame after the last step; `frames [P+1,H,W',3]` once the episode ended. Subclasses draw a
    frame in `frame(obs, latent, planned)`: the camera observation, the current latent `[D]` and the
    latents `[H,D]` the model predicts for the chosen plan (None for the final frame).

    world: the KeypointWorldModel being run (its state gives the current latent, its rollout the plan's).
    """

    def __init__(self, world, scale: int = 4) -> None:
        self.world, self.scale = world, scale
        self._frames: list[np.ndarray] = []

    @property
    def frames(self) -> np.ndarray:
        return np.stack(self._frames)

    def on_reset(self, obs, info, goal) -> None:
        self._frames, self._last, self.goal = [], obs, goal

    def on_plan(self, event: PlanEvent) -> None:
        pred = self.world.rollout(event.state, event.record.plan[None])
        self._frames.append(self.frame(event.obs, event.state.history[-1], pred.latents[0]))

    def on_step(self, event: StepEvent) -> None:
        self._last = event.obs

    def on_end(self, record) -> None:
        self._frames.append(self.frame(self._last, self.world.encode(self._last), None))

    @abstractmethod
    def frame(self, obs: dict, latent: torch.Tensor, planned: torch.Tensor | None) -> np.ndarray:
        """uint8 `[H,W',3]`: the picture of one plan (or of the end, `planned` None)."""


class KeypointOverlay(LatentOverlay):
    """Each plan's frame: the first camera's image (upscaled by `scale`) with the goal keypoints (red
    rings), the current ones (blue) and the planned pusher path (yellow).

    camera: that camera's parameters (`env.camera_params()[0]`).
    """

    def __init__(self, world, camera: dict, scale: int = 4) -> None:
        super().__init__(world, scale)
        self.cam = camera
        self.dims = getattr(getattr(world, "dynamics", None), "dims", 3)

    def frame(self, obs: dict, latent: torch.Tensor, planned: torch.Tensor | None = None) -> np.ndarray:
        img = upscale(np.asarray(obs["rgb"][self.cam["name"]]), self.scale).copy()
        goal_px, _ = latent_pixels(self.goal, self.cam, dims=self.dims)
        cur_kp, _ = latent_pixels(latent, self.cam, dims=self.dims)
        draw_marks(img, goal_px, GOAL, self.scale, radius=2, ring=True)
        draw_marks(img, cur_kp, CURRENT, self.scale, radius=1)
        if planned is not None:
            _, plan_px = latent_pixels(planned, self.cam, dims=self.dims)
            draw_marks(img, plan_px, PLAN, self.scale, radius=0)
        return img


def episode_overlay(model, camera: dict) -> Hook:
    """The GIF hook of a keypoint world model's episode: `KeypointOverlay`, or the encoder's own
    (`encoder.overlay(model)`) where its latent has no points to draw (the autoencoder baseline)."""
    own = getattr(model.encoder, "overlay", None)
    return own(model) if own is not None else KeypointOverlay(model, camera)


def record_views(model, camera: dict):
    """`PlanEvent -> {entity: (kind, array)}` for `vismpc.recording.RerunRecorder`: the current and
    goal keypoints and the planned pusher path, in the camera image (row, col) and, for world-frame
    keypoints, in 3-D (metres)."""
    dims = getattr(getattr(model, "dynamics", None), "dims", 3)
    cam = camera["name"]

    def views(event: PlanEvent) -> dict:
        goal = event.goal
        goal_px, _ = latent_pixels(goal, camera, dims=dims)
        pred = model.rollout(event.state, event.record.plan[None])
        current = event.state.history[-1]
        cur_px, _ = latent_pixels(current, camera, dims=dims)
        _, plan_px = latent_pixels(pred.latents[0], camera, dims=dims)
        out = {f"camera/{cam}/keypoints": ("points2d", cur_px), f"camera/{cam}/goal_keypoints": ("points2d", goal_px),
               f"camera/{cam}/plan": ("strip2d", plan_px)}
        if dims == 3:
            kp, _ = split_latent(current.float().cpu(), dims)
            goal_kp, _ = split_latent(goal.float().cpu(), dims)
            _, path = split_latent(pred.latents[0].float().cpu(), dims)
            out |= {"world/keypoints": ("points3d", kp.numpy()), "world/goal_keypoints": ("points3d", goal_kp.numpy()),
                    "world/plan": ("strip3d", np.concatenate([path.numpy(), np.full((len(path), 1), PUSHER_Z)], 1))}
        return out

    return views
