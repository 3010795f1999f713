"""GIFs of keypoint MPC episodes: current keypoints, goal keypoints and the planned pusher path,
all projected from world-frame latents into the first camera image."""

from __future__ import annotations

import numpy as np
import torch

from vismpc.control import MPCController
from vismpc.envs import TabletopPushEnv
from vismpc.envs.cameras import project
from vismpc.envs.tasks import PushTask, pose_error
from vismpc.evaluate.keypoints_push import observe_env
from vismpc.methods.keypoints.dynamics import split_latent
from vismpc.viz import upscale

GOAL, CURRENT, PLAN = (255, 60, 60), (40, 120, 255), (255, 230, 0)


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


def latent_pixels(latents: torch.Tensor, cam: dict, pusher_z: float = 0.034) -> tuple[np.ndarray, np.ndarray]:
    """Image pixels of latents [...,dz]: keypoints [...,K',2] and pusher [...,2] (row, col)."""
    kp, pusher = split_latent(latents.float().cpu())
    K, T = np.array(cam["K"]), np.array(cam["world_from_camera"])
    kp_px = project(kp.numpy(), K, T)[..., :2]
    p3 = np.concatenate([pusher.numpy(), np.full((*pusher.shape[:-1], 1), pusher_z)], -1)
    return kp_px, project(p3, K, T)[..., :2]


def record_episode(env: TabletopPushEnv, model, controller: MPCController, task: PushTask, steps: int,
                   scale: int = 4) -> tuple[np.ndarray, tuple[float, float]]:
    """Runs MPC on `task` and returns annotated frames [T+1,H,W,3] and the final error (cm, deg).

    Red rings: goal keypoints; blue: current keypoints; yellow: the planned pusher path."""
    cam = env.camera_params()[0]
    env.set_state(task.goal_state)
    goal = model.encode_goal(observe_env(env))
    goal_kp, _ = latent_pixels(goal, cam)
    env.set_state(task.init_state)
    obs = observe_env(env)
    controller.reset()
    frames = []

    def frame(o, plan_px=None):
        img = upscale(np.asarray(o["rgb"][cam["name"]]), scale).copy()
        cur_kp, _ = latent_pixels(model.encode(o), cam)
        draw_marks(img, goal_kp, GOAL, scale, radius=2, ring=True)
        draw_marks(img, cur_kp, CURRENT, scale, radius=1)
        if plan_px is not None:
            draw_marks(img, plan_px, PLAN, scale, radius=0)
        return img

    error = task.displacement()
    for _ in range(steps):
        action = controller.act(obs, goal)
        state = model.observe(list(controller.history))
        _, plan_pusher = latent_pixels(model.rollout(state, controller.steps[-1].plan[None]).latents[0], cam)
        frames.append(frame(obs, plan_pusher))
        step_obs, _, _, _, info = env.step(action)
        obs = {**step_obs, "info": info}
        error = pose_error(info["object_pose"][0], task.goal_pose[0])
    frames.append(frame(obs))
    return np.stack(frames), error
