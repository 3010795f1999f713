"""WorldModel adapter for the DNA/SNA video predictors: real observations in, batched predicted
images and designated-pixel distributions out (Visual Foresight §3-4).

Pixel coordinates given to and returned from this adapter are in the observation image (e.g.
64x64); the model may run at a smaller size, and `to_model`/`to_obs` convert (row, col) between
the two. Designated pixels are tracked between real steps by "predictor propagation": after an
executed action the distribution becomes the model's one-step-ahead prediction of it (§8.2); in
closed loop the `DesignatedPixelPropagation` hook does this after each plan's actions ran.

With a multi-view model (VF §7) designated pixels are given per view, `[V,P,2]`, and every view's
pixels become designated pixels of one flat list of `V*P` (view-major): predictions carry
`pixel_dists [B,H,V*P,h,w]`, so the pixel costs, their goals `[V*P,2]` and weights `[V*P]` (equal,
or the eq. 10 registration weights per view) combine the views unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from vismpc.control import Hook, PlanEvent
from vismpc.data.windows import resize_images
from vismpc.errors import ConfigError
from vismpc.methods.video.model import VideoPredictor
from vismpc.nn.warp import expected_position, point_distribution
from vismpc.ops import to_float_images
from vismpc.train import autocast


@dataclass
class VideoState:
    """Context for a rollout: images `[1,c,3,h,w]` (views: `[1,c,V,3,h,w]`), robot `[1,c,R]`, the
    `c-1` actions between the context frames `[1,c-1,A]` and the designated-pixel distributions on
    the last frame `[1,P,h,w]` (views: `[1,V*P,h,w]`)."""

    context: Tensor
    robot: Tensor
    past_actions: Tensor
    dists: Tensor


@dataclass
class VideoPrediction:
    """images `[B,H,3,h,w]`, pixel_dists `[B,H,P,h,w]`, robot `[B,H,R]`, masks `[B,H,S,h,w]` or None;
    with V views images `[B,H,V,3,h,w]`, pixel_dists `[B,H,V*P,h,w]`, masks `[B,H,V,S,h,w]`."""

    images: Tensor
    pixel_dists: Tensor
    robot: Tensor
    masks: Tensor | None = None


class VideoWorldModel:
    """`observe(obs_list) -> VideoState`, `rollout(state, actions [B,K,A]) -> VideoPrediction`.

    repeat: each planned action is held for `repeat` model steps (so the prediction has K*repeat
    steps); chunk: most sequences per forward pass (all CEM samples at once by default);
    obs_size: (h, w) of the observation images; precision: 'fp32', 'bf16' (autocast: the
    convolutions in bf16, flows, masks, warping and distributions in fp32) or 'auto' (bf16 where
    the hardware has it natively, see `vismpc.device.resolve_precision`); channels_last (default): run
    the convolutions in NHWC memory format, the layout oneDNN computes in (the paper's CEM step with the
    `cpu` preset's SNA: 4.6 s against 15.5 s for the fp32 1-thread NCHW path on a 2-core AMD EPYC,
    results/video_speed.json); compile: the model's per-step core through `torch.compile` (inductor),
    outputs within 1e-5 of eager, after a one-off compile of about a minute per process and batch size
    (4.4 s there).
    `action_map`: None, or `(robot [R], actions [B,T,A]) -> actions [B,T,A]`, what the robot does
    with planned actions on its own (e.g. `vismpc.envs.reflex.GraspReflex.plan`), applied to every
    rollout's model-step actions from the robot vector now.
    """

    def __init__(self, model: VideoPredictor, obs_size: tuple[int, int] = (64, 64), repeat: int = 1,
                 chunk: int = 256, device: str | torch.device = "cpu", precision: str = "fp32",
                 channels_last: bool = True, compile: bool = False):
        from vismpc.device import resolve_precision

        if repeat < 1:
            raise ConfigError(f"repeat must be >= 1, got {repeat}")
        self.precision = resolve_precision(precision, device)
        self.model = model.to(device).eval()
        if channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        if compile:  # only the convolutional core: compiling the warping and compositing too was slower
            # every model instance (DNA and SNA in one worker) and batch size is one more compiled
            # variant of the same code; past dynamo's default limit of 8 the rest silently ran eager
            dynamo = torch._dynamo.config
            dynamo.recompile_limit = max(dynamo.recompile_limit, 64)
            self.model.core = torch.compile(self.model.core, dynamic=False)
        self.config = model.config
        self.obs_size, self.repeat, self.chunk, self.device = tuple(obs_size), repeat, chunk, torch.device(device)
        self.size = (self.config.height, self.config.width)
        self.action_map = None  # (robot [R], actions [B,T,A]) -> actions: see the class docstring
        self.dists: Tensor | None = None  # [P,h,w] on the current real frame
        self.last_state: VideoState | None = None

    # ---- pixel coordinates ---------------------------------------------------------------------
    def _scale(self) -> Tensor:
        return torch.tensor([self.size[0] / self.obs_size[0], self.size[1] / self.obs_size[1]])

    def to_model(self, pixels) -> Tensor:
        """(row, col) `[P,2]` in the observation image -> model image coordinates."""
        return (torch.as_tensor(pixels, dtype=torch.float32) + 0.5) * self._scale() - 0.5

    def to_obs(self, pixels: Tensor) -> Tensor:
        """(row, col) `[...,2]` in model image coordinates -> observation image coordinates."""
        return (pixels.float().cpu() + 0.5) / self._scale() - 0.5

    def set_designated(self, pixels) -> None:
        """Designated pixels `[P,2]` (row, col) in the current observation image; with V views
        `[V,P,2]`, one set per view (or `[V*P,2]`, view-major)."""
        pts = self.to_model(pixels).reshape(-1, 2)
        v = len(self.config.views)
        if len(pts) % v:
            raise ConfigError(f"a {v}-view model needs the same number of designated pixels in every view, "
                              f"got {len(pts)} in all")
        self.dists = point_distribution(pts, *self.size).to(self.device)

    def designated_mean(self) -> Tensor:
        """Expected designated-pixel positions `[P,2]` in observation coordinates."""
        return self.to_obs(expected_position(self.dists))

    # ---- WorldModel --------------------------------------------------------------------------
    def observe(self, obs: Sequence[dict]) -> VideoState:
        """State from the latest real observations (oldest first; the first is repeated when fewer
        than `context`). The actions between context frames are read from the later frame's robot
        state, its `action_from_robot` entries (velocity control tracks its command within a step),
        or from the observations' "last_action" (`vismpc.envs.adapters.PixelEnv`). Images must have
        the size `obs_size` (resized to the model's size here; a different size is an error)."""
        if self.dists is None:
            raise ConfigError("set designated pixels (set_designated) before observing")
        c = self.config.context
        obs = list(obs)[-c:]
        obs = [obs[0]] * (c - len(obs)) + obs
        views = []
        for cam in self.config.views:
            if cam not in obs[-1]["rgb"]:
                raise ConfigError(f"the model sees camera {cam!r}, the observation has {', '.join(obs[-1]['rgb'])}")
            rgb = torch.from_numpy(np.stack([o["rgb"][cam] for o in obs]))
            if tuple(rgb.shape[1:3]) != self.obs_size:
                raise ConfigError(f"camera {cam!r} gives {rgb.shape[1]}x{rgb.shape[2]} images, but the designated "
                                  f"pixels are in a {self.obs_size[0]}x{self.obs_size[1]} image (obs_size): "
                                  f"make the env render that size or give obs_size")
            views.append(to_float_images(resize_images(rgb, *self.size), self.device, channels_last=False))
        images = (views[0] if len(views) == 1 else torch.stack(views, 1))[None]
        robot = torch.from_numpy(np.stack([o["robot"] for o in obs]).astype(np.float32))[None].to(self.device)
        if self.config.action_from_robot:
            past = robot[:, 1:, list(self.config.action_from_robot)]
        elif all("last_action" in o for o in obs):
            past = torch.from_numpy(np.stack([o["last_action"] for o in obs]).astype(np.float32)[1:]
                                    )[None].to(self.device)
        else:
            raise ConfigError("this model reads the previous action from observations' last_action "
                              "(vismpc.envs.adapters.PixelEnv adds it), which these observations lack")
        self.last_state = VideoState(images, robot, past, self.dists[None])
        return self.last_state

    def expand(self, actions: Tensor) -> Tensor:
        """Planned actions `[B,K,A]` -> model actions `[B,K*repeat,A]`."""
        return actions.repeat_interleave(self.repeat, dim=1)

    @torch.no_grad()
    def rollout(self, state: VideoState, actions: Tensor) -> VideoPrediction:
        """Predictions for planned actions `[B,K,A]` (each held `repeat` steps) from `state`."""
        future = self.expand(actions.to(self.device, torch.float32))
        if self.action_map is not None:
            future = self.action_map(state.robot[0, -1], future)
        outs = []
        for part in future.split(self.chunk):
            b = part.shape[0]
            acts = torch.cat([state.past_actions.expand(b, -1, -1), part], dim=1)
            v = len(self.config.views)
            dists = state.dists if v == 1 else state.dists.unflatten(1, (v, -1))  # [1,V,P,h,w]
            with autocast(self.precision, self.device):
                out = self.model(state.context, state.robot, acts, dists=dists)  # one context: run once
            out.images, out.robot = out.images.float(), out.robot.float()
            if v > 1:
                out.pixel_dists = out.pixel_dists.flatten(2, 3)  # [B,H,V*P,h,w]
            outs.append(out)
        fields = ("images", "pixel_dists", "robot", "masks")
        return VideoPrediction(*(_cat([getattr(o, k) for o in outs]) for k in fields))

    def advance(self, executed: Tensor, state: VideoState | None = None) -> None:
        """Predictor propagation: after executing `executed [n,A]` (real steps) from `state` (default
        the last observed), the designated distributions become the model's prediction after n steps."""
        state = state or self.last_state
        repeat, self.repeat = self.repeat, 1
        try:
            pred = self.rollout(state, torch.as_tensor(executed, dtype=torch.float32)[None])
        finally:
            self.repeat = repeat
        self.dists = pred.pixel_dists[0, -1]


class DesignatedPixelPropagation(Hook):
    """Runner hook (`vismpc.control.run_episode`): after each plan's actions ran on the real system,
    moves the world model's designated-pixel distributions by its prediction of those actions from
    the state the plan was made from (`VideoWorldModel.advance`), before the next plan observes.

    designated: the designated pixels `[P,2]` to set after each reset (or `(obs, info) -> [P,2]`,
    e.g. a click on the first image); None: the caller set them before the episode."""

    def __init__(self, world: VideoWorldModel, designated=None) -> None:
        self.world, self.designated = world, designated

    def on_reset(self, obs, info, goal) -> None:
        if self.designated is not None:
            d = self.designated(obs, info) if callable(self.designated) else self.designated
            self.world.set_designated(d)

    def on_executed(self, event: PlanEvent) -> None:
        self.world.advance(torch.as_tensor(event.record.executed), event.state)


def _cat(parts: list[Tensor | None]) -> Tensor | None:
    """Chunks concatenated on the batch dim, or None when they hold None."""
    return None if parts[0] is None else torch.cat(parts)
