"""How video predictions are drawn: GIF panels of Visual Foresight episodes, by a runner hook while
the episode runs (`VideoPanels`): the real image with the designated and goal pixels, the predicted
images of the chosen plan and each designated pixel's predicted distribution as a heatmap."""

from __future__ import annotations

import numpy as np

from vismpc.control import Hook, PlanEvent
from vismpc.methods.video.world import VideoWorldModel
from vismpc.viz import upscale


def _heat(dist: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A distribution `[h,w]` as an RGB heatmap `[H,W,3]` at `size` (peak normalised)."""
    from matplotlib import colormaps

    d = dist / max(float(dist.max()), 1e-12)
    img = (colormaps["inferno"](d)[..., :3] * 255).astype(np.uint8)
    return upscale(img, size[0] // d.shape[0])


def mark_pixels(img: np.ndarray, pts: np.ndarray, colour) -> np.ndarray:
    """A copy of `img [h,w,3]` with a 3x3 square of `colour` at each (row, col) of `pts [P,2]`."""
    img = img.copy()
    for r, c in np.round(pts).astype(int):
        img[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = colour
    return img


class VideoPanels(Hook):
    """Runner hook keeping GIF frames of each plan: the real image with the designated (white, the
    model's belief) and goal (green) pixels, then per predicted step the predicted image and each
    designated pixel's heatmap, side by side, 3x upscaled: `frames`, one `[3Vh,3w(2+E+P),3]` uint8 image
    per predicted step of each plan, one row per camera view (V). goals: `[V*P,2]` (row, col) in the
    observation image `[h,w]`, view-major;
    extra: a callable returning E more `[h,w,3]` images shown after the real one (e.g.
    `RegistrationTracker.panels`: the current image warped onto the start and goal images, Fig. 8)."""

    def __init__(self, world: VideoWorldModel, goals: np.ndarray, extra=None) -> None:
        self.world, self.goals, self.frames, self.extra = world, np.asarray(goals), [], extra

    def on_reset(self, obs, info, goal) -> None:
        self.frames = []

    def on_plan(self, event: PlanEvent) -> None:
        world = self.world
        pred = world.rollout(event.state, event.record.plan[None])
        h, w = world.obs_size
        views = world.config.views
        beliefs = world.designated_mean().numpy().reshape(len(views), -1, 2)
        goals, p = self.goals.reshape(len(views), -1, 2), beliefs.shape[1]
        extras = [] if self.extra is None else list(self.extra())  # e.g. the real image registered to I_0, I_g
        reals = [mark_pixels(mark_pixels(np.asarray(event.obs["rgb"][cam]), beliefs[v], (255, 255, 255)), goals[v],
                             (0, 255, 0)) for v, cam in enumerate(views)]
        for t in range(pred.images.shape[1]):
            rows = []
            for v in range(len(views)):  # one row per camera view
                image = pred.images[0, t] if len(views) == 1 else pred.images[0, t, v]
                img = (image.permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8)
                row = [reals[v], *(extras if v == 0 else [np.zeros_like(reals[v])] * len(extras)),
                       upscale(img, h // img.shape[0])]
                row += [_heat(pred.pixel_dists[0, t, v * p + k].cpu().numpy(), (h, w)) for k in range(p)]
                rows.append(np.concatenate(row, axis=1))
            self.frames.append(upscale(np.concatenate(rows, axis=0), 3))


def record_views(world: VideoWorldModel, goals: np.ndarray):
    """`PlanEvent -> {entity: (kind, array)}` for `vismpc.recording.RerunRecorder`: per camera view
    the believed designated and the goal pixels `[P,2]` on the real image, and per predicted step k
    of the chosen plan the predicted image (`prediction/<cam>/h<k>`) and each designated pixel's
    distribution as a heatmap (`heatmap/<cam>/p<i>/h<k>`), at the observation image's size."""
    goals = np.asarray(goals, float)

    def views(event: PlanEvent) -> dict:
        pred = world.rollout(event.state, event.record.plan[None])
        names = world.config.views
        beliefs = world.designated_mean().numpy().reshape(len(names), -1, 2)
        goal_px, p = goals.reshape(len(names), -1, 2), beliefs.shape[1]
        h, w = world.obs_size
        out = {}
        for v, cam in enumerate(names):
            out[f"camera/{cam}/designated"] = ("points2d", beliefs[v])
            out[f"camera/{cam}/goal"] = ("points2d", goal_px[v])
            for t in range(pred.images.shape[1]):
                image = pred.images[0, t] if len(names) == 1 else pred.images[0, t, v]
                img = (image.permute(1, 2, 0).float().cpu().numpy() * 255).round().astype(np.uint8)
                out[f"prediction/{cam}/h{t}"] = ("image", upscale(img, h // img.shape[0]))
                for k in range(p):
                    out[f"heatmap/{cam}/p{k}/h{t}"] = ("image", _heat(pred.pixel_dists[0, t, v * p + k].float()
                                                                      .cpu().numpy(), (h, w)))
        return out

    return views
