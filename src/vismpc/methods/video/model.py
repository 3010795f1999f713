"""Action-conditioned video prediction by pixel transformation: DNA and SNA (Visual Foresight §4).

A stack of convolutional LSTMs (encoder-decoder with skip connections), conditioned on the action
and the pusher state at its bottleneck, predicts at each step a 2-D flow field (and, for SNA,
compositing masks):
  dna      eq. 1: Î_{t+1} = F ◇ Î_t
  sna      eq. 4: Î_{t+1} = M_0 I_0 + M_1 (F ◇ Î_t)               (I_0 untransformed)
  sna_all  eq. 3: Î_{t+1} = Σ_j M_j (F_j ◇ Î_j) over I_0 and every previous image
Designated-pixel distributions go through the same transformations (eq. 2), normalised each step.
I_0 is the last real context frame: the current camera image, on which designated pixels are given.

Several views (`cameras`, VF §7): one model over all of them. Each view runs through the same
encoder-decoder (the views ride in the batch, so weights are shared and each view keeps its own
pixel grid, flows and masks), and the bottleneck LSTM of every view also sees the mean of all
views' bottleneck features: one recurrent state per view that knows what the others see (an object's
height in the side view, its depth in the front view). One pass over V views costs V single-view
passes, like V separate models, but the views train each other's encoder and share the actions.
Multi-view tensors carry a view axis after time: context `[B,c,V,3,h,w]`, outputs `[B,H,V,...]`.

Shapes: `B` batch, `c` context frames, `H` predicted steps, `A` action and `R` robot-state dims,
`P` designated pixels, images `[3,h,w]` float in [0,1]. Also here: the training objective
(L2 + optional gradient difference, scheduled sampling) and held-out PSNR/SSIM as a `Recipe` for
the shared trainer (`vismpc.train`), the presets and `load_video_model`. In bf16 the convolutions
run under autocast; flows, mask softmax, warping and distribution normalisation stay fp32.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vismpc.checkpoint import load_model
from vismpc.config import Presets, to_dict
from vismpc.data.store import EpisodeStore
from vismpc.data.windows import (
    episode_bounds,
    original_episodes,
    resize_images,
    split_store,
    window_index,
    window_starts,
)
from vismpc.errors import ConfigError, DatasetError
from vismpc.methods.video.foresight_metric import STEPS, ForesightWindows, foresight_error
from vismpc.metrics import psnr, ssim
from vismpc.nn.convlstm import ConvLSTMCell
from vismpc.nn.warp import composite, normalise, warp
from vismpc.ops import to_float_images
from vismpc.train import Logger, StepContext, TrainConfig, TrainResult, train

MODELS = ("dna", "sna", "sna_all")


@dataclass(frozen=True)
class VideoConfig:
    """Model, data and objective settings (training budget and optimiser: `VideoTraining.train`)."""

    model: str = "sna"
    camera: str = "angled_south"           # '': the dataset's first camera
    cameras: tuple[str, ...] = ()          # two or more views, in order (overrides camera; VF §7)
    height: int = 64                       # height and width 0: the dataset's size (`data_size`)
    width: int = 64
    context: int = 2
    channels: tuple[int, int] = (32, 64)   # ConvLSTM widths at 1/2 and 1/4 resolution
    action_dim: int = 2                    # 0: from the dataset (set when training starts)
    robot_dim: int = 4                     # 0: from the dataset
    action_scale: float = 4.0              # normalise 'scale': actions (m/s) and robot state (m, m/s) times this
    normalise: str = "scale"               # 'scale' (action_scale) | 'data': per-dimension (x - mean) / std of the
    #                                        training data's actions and robot states, set when training starts
    action_mean: tuple[float, ...] = ()    # normalise 'data': the statistics (from the dataset's training episodes)
    action_std: tuple[float, ...] = ()
    robot_mean: tuple[float, ...] = ()
    robot_std: tuple[float, ...] = ()
    max_flow: float = 3.0                  # largest flow component, pixels per step at model resolution
    max_sources: int = 8                   # sna_all: I_0 plus the latest max_sources - 1 images
    horizon: int = 8                       # predicted steps per training sequence
    gdl_weight: float = 0.0                # weight of the gradient-difference term
    robot_weight: float = 1.0              # weight of the pusher-state prediction loss
    ss_k: float = 900.0                    # scheduled sampling: teacher prob k / (k + exp(step / k))
    val_fraction: float = 0.1
    train_episodes: int = 0                # train on the first this many training episodes (0: all of them); the
    #                                        held-out episodes stay the whole dataset's (a data-size study's cells
    #                                        are evaluated on the same windows)
    eval_windows: int = 64
    foresight_windows: int = 32            # held-out windows per class for the foresight metric (0: off)
    action_from_robot: tuple[int, ...] = (2, 3)  # robot-state entries equal to the previous action
    #                                        (pusher vx, vy; the gripper's (3, 4, 5, 7): vx, vy, vz, close);
    #                                        (): read it from the observation's "last_action" (external envs)

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ConfigError(f"unknown video model {self.model!r}: choose one of {', '.join(MODELS)}")
        size = (8, 8) if (self.height, self.width) == (0, 0) else (self.height, self.width)  # 0x0: the data's
        if min(size) < 8 or min(self.channels) < 1 or min(self.action_dim, self.robot_dim) < 0:
            raise ConfigError(f"video model needs height, width >= 8 (both 0: the dataset's), channels >= 1 and "
                              f"action_dim, robot_dim >= 0, got {self.height}x{self.width}, {list(self.channels)}, "
                              f"{self.action_dim}, {self.robot_dim}")
        if self.height % 4 or self.width % 4:
            raise ConfigError(f"video model image size must be divisible by 4, got {self.height}x{self.width}")
        if self.context < 1 or self.horizon < 1:
            raise ConfigError(f"need context >= 1 and horizon >= 1, got {self.context} and {self.horizon}")
        if self.max_sources < 2:
            raise ConfigError(f"max_sources must be at least 2, got {self.max_sources}")
        if self.train_episodes < 0:
            raise ConfigError(f"train_episodes must be >= 0 (0: all), got {self.train_episodes}")
        if len(self.cameras) == 1 or len(set(self.cameras)) != len(self.cameras):
            raise ConfigError(f"cameras lists two or more distinct views (one view: camera), got {self.cameras}")
        if self.action_from_robot and self.resolved and (
                len(self.action_from_robot) != self.action_dim
                or not all(0 <= i < self.robot_dim for i in self.action_from_robot)):
            raise ConfigError(f"action_from_robot needs {self.action_dim} robot-state indices below {self.robot_dim} "
                              f"(or none: the observation's last_action), got {self.action_from_robot}")
        if self.normalise not in ("scale", "data"):
            raise ConfigError(f"normalise must be 'scale' or 'data', got {self.normalise!r}")
        stats = (self.action_mean, self.action_std, self.robot_mean, self.robot_std)
        if self.normalise == "data" and any(stats) and (
                [len(x) for x in stats] != [self.action_dim] * 2 + [self.robot_dim] * 2
                or min(self.action_std + self.robot_std) <= 0):
            raise ConfigError(f"normalise 'data' needs action_mean/std of {self.action_dim} and robot_mean/std of "
                              f"{self.robot_dim} values (std > 0), got {[len(x) for x in stats]}")

    @property
    def resolved(self) -> bool:
        """Whether nothing is left to read from the dataset (dims and, for 'data', the statistics)."""
        return min(self.action_dim, self.robot_dim) > 0 and (self.normalise == "scale" or bool(self.action_std))

    def normaliser(self) -> tuple[Tensor, Tensor]:
        """(offset `[A+R]`, scale `[A+R]`): the model conditions on `(cat[action, robot] - offset) * scale`."""
        if not self.resolved:
            raise ConfigError("the video config still has dims or statistics to read from a dataset "
                              "(`resolve_from_data`)")
        if self.normalise == "scale":
            n = self.action_dim + self.robot_dim
            return torch.zeros(n), torch.full((n,), float(self.action_scale))
        std = torch.tensor(self.action_std + self.robot_std, dtype=torch.float32)
        return torch.tensor(self.action_mean + self.robot_mean, dtype=torch.float32), 1.0 / std

    @property
    def views(self) -> tuple[str, ...]:
        """The camera of each view, in order (one: `camera`)."""
        return self.cameras or (self.camera,)


@dataclass(frozen=True)
class VideoTraining:
    """What `vismpc train dna|sna|sna_all` runs: the model and the trainer's settings."""

    model: VideoConfig = field(default_factory=VideoConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(steps=20000, batch_size=16, lr=1e-3,
                                                                   eval_every=1000, precision="auto"))


_SMALL = {"model.height": 32, "model.width": 32, "model.channels": (12, 24), "model.max_flow": 2.0,
          "model.horizon": 6, "model.ss_k": 300.0, "model.eval_windows": 32,
          "train.batch_size": 12, "train.steps": 2800, "train.eval_every": 700, "train.threads": 1}
# cpu: the benchmark's model. On a CPU without native bf16 the paper's CEM (600 rollouts of 16 steps per
# MPC step) costs ~6x more at 64x64 than at 32x32 for the same widths, and the small models controlled
# alike at both sizes (experiments/2026-12-13-video-push-small-models/), so the budget goes into width (24/48),
# horizon (10 steps; plans look 15 ahead) and contact-rich data rather than resolution.
# Its training runs on every core (train.threads 0), bf16 only where the CPU has it natively (the preset's
# `auto`), channels-last (faster since the ConvLSTM's gates take one sigmoid of the whole gate tensor) and
# eager (torch.compile of the step within the run-to-run noise: the step is mostly oneDNN convolutions, which
# inductor calls alike; results/video_speed.json). Beside other work: --set train.threads=1.
_CPU = {**_SMALL, "model.channels": (24, 48), "model.horizon": 10, "model.eval_windows": 64,
        "train.batch_size": 12, "train.steps": 3000, "train.eval_every": 500, "train.schedule": "cosine",
        "train.threads": 0, "train.channels_last": True}
# grasp: the two-view model of the gripper scene (front and side cameras, x-y-z velocity + close command);
# twice the cpu preset's cost per step, so a resume state every 100 steps (about 10 min here)
_GRASP = {**_CPU, "model.cameras": ("front", "side"), "model.action_dim": 4, "model.robot_dim": 8,
          "model.action_from_robot": (3, 4, 5, 7), "model.foresight_windows": 0, "train.checkpoint_every": 100}
# external: any env's dataset (vismpc.envs.adapters): the cpu preset's widths and budget at the data's own
# image size (longest side at most 64 px: `data_size`; what the user rendered, and clicks pixels in), its
# first camera, dims and per-dimension normalisation from the data, the previous action from observations'
# last_action; max_flow as the 64x64 model's (cpu64), in pixels per step at model resolution
_EXTERNAL = {**_CPU, "model.height": 0, "model.width": 0, "model.max_flow": 3.0, "model.camera": "",
             "model.action_dim": 0, "model.robot_dim": 0, "model.normalise": "data", "model.action_from_robot": (),
             "model.foresight_windows": 0}
PRESETS = Presets(VideoTraining(), {
    "small": _SMALL,                                                            # the demo's model, minutes on one core
    "cpu": _CPU,
    "grasp": _GRASP,                                                            # two views, gripper actions
    "external": _EXTERNAL,                                                      # any Gymnasium env's data
    "cpu64": {**_SMALL, "model.height": 64, "model.width": 64, "model.max_flow": 3.0},  # the first wave's benchmark
    "gpu": {"model.channels": (32, 64), "model.horizon": 10, "train.batch_size": 32, "train.steps": 20000,
            "model.eval_windows": 256},
})


@dataclass
class VideoOutput:
    """Predictions for `H` steps: images `[B,H,3,h,w]`, robot `[B,H,R]`, masks `[B,H,S,h,w]` (None
    for DNA), pixel_dists `[B,H,P,h,w]` (None without designated pixels)."""

    images: Tensor
    robot: Tensor
    masks: Tensor | None = None
    pixel_dists: Tensor | None = None


@dataclass
class _Sources:
    """What the next frame is composed from: images `[B,3,h,w]` and distributions `[B,P,h,w]`."""

    images: list[Tensor] = field(default_factory=list)
    dists: list[Tensor | None] = field(default_factory=list)


class VideoPredictor(nn.Module):
    """DNA / SNA video predictor (see the module docstring). `forward` rolls out `H` steps."""

    def __init__(self, config: VideoConfig):
        super().__init__()
        self.config = config
        c1, c2 = config.channels
        cond = config.action_dim + config.robot_dim
        self.n_flows = config.max_sources if config.model == "sna_all" else 1
        self.n_masks = {"dna": 0, "sna": 2, "sna_all": config.max_sources}[config.model]
        self.enc1 = nn.Conv2d(3, c1, 5, stride=2, padding=2)
        self.lstm1 = ConvLSTMCell(c1, c1)
        self.enc2 = nn.Conv2d(c1, c2, 3, stride=2, padding=1)
        self.n_views = len(config.views)
        self.lstm2 = ConvLSTMCell(c2 + (c2 if self.n_views > 1 else 0) + cond, c2)
        self.lstm3 = ConvLSTMCell(c2 + c1, c1)
        self.dec = nn.Conv2d(c1 + 3, c1, 3, padding=1)
        self.head = nn.Conv2d(c1, 2 * self.n_flows + self.n_masks, 3, padding=1)
        self.robot_step = nn.Linear(cond, config.robot_dim)
        offset, scale = config.normaliser()  # from the config, so not stored with the weights
        self.register_buffer("cond_offset", offset, persistent=False)
        self.register_buffer("cond_scale", scale, persistent=False)
        with torch.no_grad():  # start near the identity flow; SNA starts favouring the warped image
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()
            if config.model == "sna":
                self.head.bias[2:].copy_(torch.tensor([-1.0, 1.0]))

    # ---- one step -------------------------------------------------------------------------
    def core(self, x: Tensor, action: Tensor, robot: Tensor, state: list | None):
        """Flows `[B,n_flows,2,h,w]` (pixels), mask logits `[B,n_masks,h,w]`, next robot `[B,R]`
        and the new recurrent state, from image `x [B,3,h,w]`, action `[B,A]`, robot `[B,R]`."""
        cond = (torch.cat([action, robot], dim=1) - self.cond_offset) * self.cond_scale
        st = state or [None, None, None]
        e1 = F.relu(self.enc1(x))
        h1, st[0] = self.lstm1(e1, st[0])
        e2 = F.relu(self.enc2(h1))
        tiled = cond[:, :, None, None].expand(-1, -1, *e2.shape[-2:])
        parts = [e2, tiled]
        if self.n_views > 1:  # every view also sees the mean of all views' bottleneck features
            v = self.n_views
            parts.insert(1, e2.unflatten(0, (-1, v)).mean(1).repeat_interleave(v, dim=0))
        h2, st[1] = self.lstm2(torch.cat(parts, dim=1), st[1])
        h3, st[2] = self.lstm3(torch.cat([F.interpolate(h2, scale_factor=2.0), h1], dim=1), st[2])
        up = F.interpolate(h3, scale_factor=2.0)
        d = F.relu(self.dec(torch.cat([up, _same_format(x, up)], dim=1)))
        out = self.head(d).float().contiguous()  # flows and mask logits in fp32 under bf16 autocast; NCHW
        # (a slice of a channels-last tensor is strided, on which tanh runs ~10x slower)
        nf = 2 * self.n_flows
        flows = self.config.max_flow * torch.tanh(out[:, :nf]).unflatten(1, (self.n_flows, 2))
        next_robot = robot + self.robot_step(cond) / self.cond_scale[self.config.action_dim:]
        return flows, out[:, nf:], next_robot, st

    def compose(self, x: Tensor, dist: Tensor | None, flows: Tensor, logits: Tensor,
                sources: _Sources) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """Next image `[B,3,h,w]`, distributions `[B,P,h,w]` and masks `[B,S,h,w]` from the
        current input `x`, its distributions `dist` and `sources` (sources[0] is I_0)."""
        with torch.autocast(device_type=x.device.type, enabled=False):
            return self._compose(x.float(), dist, flows, logits, sources)

    def _compose(self, x: Tensor, dist: Tensor | None, flows: Tensor, logits: Tensor,
                 sources: _Sources) -> tuple[Tensor, Tensor | None, Tensor | None]:
        model = self.config.model
        if model == "dna":
            warped = warp(x, flows[:, 0])
            return warped, None if dist is None else normalise(warp(dist, flows[:, 0], "zeros")), None
        if model == "sna":
            imgs = [sources.images[0], warp(x, flows[:, 0])]
            ds = None if dist is None else [sources.dists[0], warp(dist, flows[:, 0], "zeros")]
            masks = torch.softmax(logits, dim=1)
        else:
            n = len(sources.images)
            imgs = [warp(im, flows[:, j]) for j, im in enumerate(sources.images)]
            ds = None if dist is None else [warp(d, flows[:, j], "zeros") for j, d in enumerate(sources.dists)]
            masks = torch.softmax(logits[:, :n], dim=1)
        image = composite(torch.stack(imgs, 1), masks)
        new_dist = None if ds is None else normalise(composite(torch.stack(ds, 1), masks))
        return image, new_dist, masks

    def _add_source(self, sources: _Sources, image: Tensor, dist: Tensor | None) -> None:
        """sna_all keeps I_0 and the latest max_sources - 1 inputs."""
        sources.images.append(image)
        sources.dists.append(dist)
        if len(sources.images) > self.config.max_sources:
            del sources.images[1], sources.dists[1]

    # ---- rollout ---------------------------------------------------------------------------
    def forward(self, context: Tensor, robot: Tensor, actions: Tensor, dists: Tensor | None = None,
                truth: tuple[Tensor, Tensor] | None = None, teacher_prob: float | Tensor = 0.0,
                generator: torch.Generator | None = None) -> VideoOutput:
        """Rolls out from `context [B,c,3,h,w]` with robot states `[B,c,R]` and actions
        `[B,c-1+H,A]` (the c-1 actions between context frames, then H future ones).

        dists `[B,P,h,w]`: designated-pixel distributions on the last context frame (I_0).
        truth: ground-truth future (images `[B,H,3,h,w]`, robot `[B,H,R]`) fed instead of the
        model's own predictions with probability `teacher_prob` per sample and step (training).
        With V > 1 views: context `[B,c,V,3,h,w]`, dists `[B,V,P,h,w]`, truth images `[B,H,V,3,h,w]`;
        outputs images `[B,H,V,3,h,w]`, masks `[B,H,V,S,h,w]`, pixel_dists `[B,H,V,P,h,w]`.
        """
        v = self.n_views
        if v > 1:
            if context.dim() != 6 or context.shape[2] != v:
                raise ConfigError(f"a {v}-view model needs context [B,c,{v},3,h,w], got {list(context.shape)}")
            views = lambda x: None if x is None else x.repeat_interleave(v, dim=0)  # noqa: E731
            out = self._forward(context.transpose(1, 2).flatten(0, 1), views(robot), views(actions),
                                None if dists is None else dists.flatten(0, 1),
                                None if truth is None else (truth[0].transpose(1, 2).flatten(0, 1), views(truth[1])),
                                teacher_prob, generator)
            unview = lambda x: None if x is None else x.unflatten(0, (-1, v)).transpose(1, 2)  # noqa: E731
            return VideoOutput(unview(out.images), out.robot[::v], unview(out.masks), unview(out.pixel_dists))
        return self._forward(context, robot, actions, dists, truth, teacher_prob, generator)

    def _forward(self, context: Tensor, robot: Tensor, actions: Tensor, dists: Tensor | None,
                 truth: tuple[Tensor, Tensor] | None, teacher_prob: float | Tensor,
                 generator: torch.Generator | None) -> VideoOutput:
        """The rollout over `B` sequences (`B*V` with views, each view's items consecutive).

        A context (and robot) of one sequence for `B` action sequences whose first c-1 actions agree
        (planning: every sample starts from the same real frames) runs its first c-1 steps once and
        then continues as `B` copies; with differing past actions it is copied up front."""
        b, c, n = actions.shape[0], context.shape[1], context.shape[0]
        horizon = actions.shape[1] - (c - 1)
        if horizon < 1 or robot.shape[1] != c or robot.shape[0] != n or b % n:
            raise ConfigError(f"need actions [B,c-1+H,A] with H >= 1 and robot [B,c,R] (or context and robot of "
                              f"one sequence) for c={c} context frames, got context {list(context.shape)}, "
                              f"actions {list(actions.shape)} and robot {list(robot.shape)}")
        shared = n < b  # one context for every sequence
        if shared and not bool((actions[:, :c - 1] == actions[:n, :c - 1].repeat(b // n, 1, 1)).all()):
            context, robot, shared = _tile(context, b // n), _tile(robot, b // n), False
        if dists is not None and dists.shape[0] < b:
            dists = _tile(dists, b // dists.shape[0])
        state, sources = None, _Sources()
        images, robots, masks, out_dists = [], [], [], []
        x, r, dist = context[:, 0], robot[:, 0], dists
        for t in range(c - 1 + horizon):
            if t < c:
                x, r = context[:, t], robot[:, t]
            elif truth is not None and (torch.is_tensor(teacher_prob) or teacher_prob > 0):
                v = self.n_views  # one draw per sequence, shared by its views
                use = (torch.rand(b // v, device=x.device, generator=generator) < teacher_prob).repeat_interleave(v)
                x = torch.where(use[:, None, None, None], truth[0][:, t - c], x)
                r = torch.where(use[:, None], truth[1][:, t - c], r)
            action = actions[:, t]
            if shared and t < c - 1:
                action = action[:n]
            elif shared:  # the first step whose action differs between sequences: continue as B copies
                x, r = _tile(x, b // n), _tile(r, b // n)
                state = None if state is None else [(_tile(h, b // n), _tile(cell, b // n)) for h, cell in state]
                shared = False
            flows, logits, r_next, state = self.core(x, action, r, state)
            if t < c - 1:
                continue
            if t == c - 1:
                sources = _Sources([x], [dist])
            elif self.config.model == "sna_all":
                self._add_source(sources, x, dist)
            x, dist, m = self.compose(x, dist, flows, logits, sources)
            r = r_next
            images.append(x)
            robots.append(r)
            masks.append(None if m is None else F.pad(m, (0, 0, 0, 0, 0, self.n_masks - m.shape[1])))
            out_dists.append(dist)
        return VideoOutput(torch.stack(images, 1), torch.stack(robots, 1), _stack(masks), _stack(out_dists))


def _same_format(x: Tensor, like: Tensor) -> Tensor:
    """`x` in `like`'s memory format: the composed image (NCHW) beside channels-last features, so
    their concatenation needs no transposing copy (5% of a channels-last CEM step)."""
    cl = torch.channels_last
    return x.contiguous(memory_format=cl) if like.is_contiguous(memory_format=cl) and like.dim() == 4 else x


def _tile(x: Tensor, k: int) -> Tensor:
    """`x [n,...]` -> `[k*n,...]`, the n items repeated k times in order (a view when n == 1)."""
    return x.unsqueeze(0).expand(k, *x.shape).flatten(0, 1)


def _stack(xs: list[Tensor | None]) -> Tensor | None:
    """Per-step tensors stacked on dim 1, or None when the steps hold None."""
    return None if xs[0] is None else torch.stack(xs, 1)


# ---- objective and metrics --------------------------------------------------------------------
def gradient_difference(pred: Tensor, target: Tensor) -> Tensor:
    """Gradient-difference loss (Mathieu et al. 2016, alpha=1) over `[...,h,w]`, a scalar."""
    def grads(x):
        return (x[..., 1:, :] - x[..., :-1, :]).abs(), (x[..., :, 1:] - x[..., :, :-1]).abs()
    (pr, pc), (tr, tc) = grads(pred), grads(target)
    return (pr - tr).abs().mean() + (pc - tc).abs().mean()


def video_loss(out: VideoOutput, images: Tensor, robot: Tensor, config: VideoConfig) -> tuple[Tensor, dict]:
    """L2 over predicted frames `[B,H,3,h,w]` (+ gdl, + robot-state L2 in normalised units); returns (loss, parts)."""
    l2 = F.mse_loss(out.images, images)
    scale = config.normaliser()[1][config.action_dim:].to(robot.device)
    parts = {"l2": l2, "robot": F.mse_loss(out.robot * scale, robot * scale)}
    loss = l2 + config.robot_weight * parts["robot"]
    if config.gdl_weight > 0:
        parts["gdl"] = gradient_difference(out.images, images)
        loss = loss + config.gdl_weight * parts["gdl"]
    return loss, {k: float(v.detach()) for k, v in parts.items()}


# ---- data ------------------------------------------------------------------------------------
DATA_SIZE_MAX = 64  # model.height = model.width = 0: the dataset's size, its longest side at most this (px)


def data_size(height: int, width: int, longest: int = DATA_SIZE_MAX) -> tuple[int, int]:
    """The model size for a dataset's `height`x`width` images (model size 0x0): theirs, shrunk so
    the longer side is at most `longest`, each side rounded down to a multiple of 4 (at least 8)."""
    scale = min(1.0, longest / max(height, width))
    return tuple(max(8, int(round(x * scale)) // 4 * 4) for x in (height, width))


def size_note(config: VideoConfig, source: tuple[int, int]) -> str:
    """One line: the size a video model sees, from which of the dataset's images, and how to change it."""
    h, w = source
    how = ("" if (config.height, config.width) == (h, w) else
           ", downscaled (area averaging)" if config.height * config.width < h * w else ", resized")
    cams = ", ".join(repr(c) for c in config.views)
    return (f"{config.model} trains at {config.height}x{config.width}: the dataset's {h}x{w} images of camera "
            f"{cams}{how}; --set model.height=H --set model.width=W trains at another size (both 0: the data's, "
            f"longest side at most {DATA_SIZE_MAX})")


class VideoSequences:
    """Training windows of `context + horizon` frames from an episode store, resized to the model
    size once at load (area averaging). Episodes are split into train and held-out by the one rule
    of `vismpc.data.windows.split_store` (the last `val_fraction` of the original episodes; an
    aggregate's appended episodes train); `config.train_episodes` keeps the first that many training
    episodes (the held-out ones unchanged). `train`, `val`, `appended`: window starts; `val_bounds`:
    the held-out episodes' (starts, ends)."""

    def __init__(self, dataset_path: str | Path, config: VideoConfig):
        store = EpisodeStore.open(dataset_path)
        if not config.cameras and not config.camera:  # '': the dataset's first camera
            config = replace(config, camera=store.camera_names[0])
        self.ground_truth = "object_points" in store.specs  # simulator truth for the foresight metric
        missing = [c for c in config.views if c not in store.camera_names]
        if missing:
            raise DatasetError(f"{dataset_path}: no camera {missing[0]!r} (has {', '.join(store.camera_names)}; "
                               f"choose one with --camera)")
        self.source_size = tuple(int(x) for x in store.array(f"rgb/{config.views[0]}").shape[1:3])  # (h, w)
        if (config.height, config.width) == (0, 0):
            config = replace(config, **dict(zip(("height", "width"), data_size(*self.source_size), strict=True)))
        self.fingerprint = store.fingerprint()
        self.length = config.context + config.horizon
        views = [resize_images(torch.from_numpy(np.asarray(store.array(f"rgb/{cam}"))), config.height, config.width)
                 for cam in config.views]
        self.images = views[0] if len(views) == 1 else torch.stack(views, 1)  # [N,3,h,w] or [N,V,3,h,w] uint8
        self.actions = torch.from_numpy(np.asarray(store.array("action"), dtype=np.float32))
        self.robot = torch.from_numpy(np.asarray(store.array("robot"), dtype=np.float32))
        ends = np.asarray(store.episode_ends)
        train_ep, val_ep = split_store(store, config.val_fraction)
        if config.train_episodes:
            if config.train_episodes > len(train_ep):
                raise DatasetError(f"{dataset_path}: model.train_episodes {config.train_episodes}, but the dataset has "
                                   f"{len(train_ep)} training episodes (0: all of them)")
            train_ep = train_ep[:config.train_episodes]
        if not len(val_ep):  # nothing held out (one episode): select on the training episodes
            val_ep = train_ep
        train, self.val_bounds = episode_bounds(ends, train_ep), episode_bounds(ends, val_ep)
        # normalisation statistics from the training episodes before the held-out ones (an aggregate's
        # original data: what a fine-tuned model's init was trained with)
        before = train[1][train[1] <= self.val_bounds[0][0]] if val_ep is not train_ep else train[1]
        self.config = config = resolve_from_data(config, self.actions, self.robot,
                                                 int(before[-1]) if len(before) else int(train[1][-1]))
        for name, arr, dim in (("action", self.actions, config.action_dim), ("robot", self.robot, config.robot_dim)):
            if arr.shape[1] != dim:
                raise DatasetError(f"{dataset_path}: {name} has {arr.shape[1]} dims, the model {dim} "
                                   f"(set model.{name}_dim, 0 for the dataset's; the grasp scene: action 4, robot 8)")
        self.train = window_starts(ends, self.length, train_ep)
        self.val = window_starts(ends, self.length, val_ep) if val_ep is not train_ep else self.train
        first = original_episodes(store)  # an aggregate's original episode count (None: plain store)
        # windows of the episodes appended to an aggregate (the planner's own; they train): empty otherwise
        self.appended = (window_starts(ends, self.length, train_ep[train_ep >= first])
                         if first is not None else np.zeros(0, np.int64))
        if len(self.train) == 0:
            raise DatasetError(f"{dataset_path}: no episode has {self.length} frames for context + horizon")

    def batch(self, starts: np.ndarray, context: int, device, length: int | None = None) -> dict[str, Tensor]:
        """Windows of `length` (default context + horizon) frames starting at `starts [B]`: images
        `[B,T,3,h,w]` (views: `[B,T,V,3,h,w]`) float, actions `[B,T-1,A]`, robot `[B,T,R]`."""
        idx = window_index(starts, length or self.length)
        return {"images": to_float_images(self.images[idx], device, channels_last=False),
                "actions": self.actions[idx[:, :-1]].to(device), "robot": self.robot[idx].to(device)}


def resolve_from_data(config: VideoConfig, actions: Tensor, robot: Tensor, n_train: int) -> VideoConfig:
    """`config` with what it leaves to the dataset filled in from actions `[N,A]` and robot states
    `[N,R]`, of which the first `n_train` rows are the training episodes': dims given as 0, and for
    normalise 'data' the per-dimension mean and std (a constant dimension gets std 1)."""
    updates = {}
    if config.action_dim == 0:
        updates["action_dim"] = int(actions.shape[1])
    if config.robot_dim == 0:
        updates["robot_dim"] = int(robot.shape[1])
    if config.normalise == "data" and not config.action_std:
        for name, x in (("action", actions[:n_train]), ("robot", robot[:n_train])):
            if not torch.isfinite(x).all():
                raise DatasetError(f"the dataset's {name} array holds NaN or infinite values")
            mean, std = x.double().mean(0), x.double().std(0)
            std = torch.where(std > 1e-6 * (1 + mean.abs()), std, torch.ones_like(std))
            updates[f"{name}_mean"], updates[f"{name}_std"] = tuple(mean.tolist()), tuple(std.tolist())
    return replace(config, **updates) if updates else config


def split_window(batch: dict[str, Tensor], context: int):
    """(context images, context robot, actions, future images, future robot) of a window batch."""
    im, rb = batch["images"], batch["robot"]
    return im[:, :context], rb[:, :context], batch["actions"], im[:, context:], rb[:, context:]


@torch.no_grad()
def evaluate_video(model: VideoPredictor, data: VideoSequences, n: int, device, seed: int = 0,
                   pool: np.ndarray | None = None) -> dict:
    """PSNR/SSIM per prediction step (no teacher forcing) on `n` windows drawn from `pool` (window
    starts; default the held-out `data.val`), plus the L2."""
    pool = data.val if pool is None else pool
    if len(pool) == 0:
        raise DatasetError("no windows to evaluate the video model on")
    rng = np.random.default_rng(seed)
    starts = rng.choice(pool, size=min(n, len(pool)), replace=False)
    model.eval()
    ps, ss, l2 = [], [], []
    for chunk in np.array_split(starts, max(1, len(starts) // 32)):
        ctx, rob, act, fut, _ = split_window(data.batch(chunk, model.config.context, device), model.config.context)
        pred, fut = by_view(model(ctx, rob, act).images), by_view(fut)
        ps.append(psnr(pred, fut))
        ss.append(ssim(pred, fut))
        l2.append(((pred - fut) ** 2).mean((2, 3, 4)))
    model.train()
    p, s = torch.cat(ps).mean(0), torch.cat(ss).mean(0)
    return {"psnr_per_step": [round(float(v), 3) for v in p], "ssim_per_step": [round(float(v), 4) for v in s],
            "val_l2": float(torch.cat(l2).mean()), "val_windows": int(len(starts))}


def by_view(images: Tensor) -> Tensor:
    """`[B,H,V,3,h,w]` -> `[B*V,H,3,h,w]` (views as sequences); single-view `[B,H,3,h,w]` as it is."""
    return images.transpose(1, 2).flatten(0, 1) if images.dim() == 6 else images


def strip(out_images: Tensor, truth: Tensor) -> np.ndarray:
    """GIF frames `[H,2h,V*w,3]` uint8: truth on top, prediction below, for the first sequence
    (views side by side)."""
    if out_images.dim() == 6:
        out_images, truth = (torch.cat(x.unbind(2), dim=-1) for x in (out_images, truth))
    both = torch.cat([truth[0], out_images[0]], dim=-2).clamp(0, 1)  # [H,3,2h,w]
    return (both.permute(0, 2, 3, 1).cpu().numpy() * 255).round().astype(np.uint8)


# ---- training ------------------------------------------------------------------------------
def teacher_probability(step: int, k: float) -> float:
    """Scheduled sampling (Bengio et al. 2015; Finn et al. 2016): k / (k + exp(step / k))."""
    return k / (k + math.exp(min(step / k, 700.0)))


class VideoRecipe:
    """The trainer's recipe for DNA/SNA: windows of the dataset, eq. 1/3/4 rollouts with scheduled
    sampling, L2 (+ gdl, + robot state); held-out PSNR/SSIM per step, selected on held-out L2."""

    kind = "video"
    select = "val_l2"

    def __init__(self, dataset_path: str | Path, config: VideoConfig, seed: int = 0):
        self.seed, self.dataset = seed, str(dataset_path)
        self.data = VideoSequences(dataset_path, config)
        self.config = config = self.data.config  # dims and statistics the dataset gave
        self.fingerprint = self.data.fingerprint
        self.foresight = None
        if config.foresight_windows > 0 and len(config.views) == 1 and self.data.ground_truth:  # (one view)
            self.foresight = ForesightWindows(self.data, dataset_path, config.camera, config.context,
                                              config.foresight_windows, seed)

    def build(self) -> VideoPredictor:
        return VideoPredictor(self.config)

    def steps_per_epoch(self, batch_size: int) -> int:
        return max(1, len(self.data.train) // batch_size)

    def batch(self, ctx: StepContext) -> dict[str, Tensor]:
        starts = ctx.shard(ctx.rng.choice(self.data.train, size=ctx.batch_size))
        return self.data.batch(starts, self.config.context, ctx.device)

    def loss(self, model: VideoPredictor, batch: dict[str, Tensor], ctx: StepContext) -> tuple[Tensor, dict]:
        ctx_im, rob, act, fut, fut_rob = split_window(batch, self.config.context)
        p = teacher_probability(ctx.step + 1, self.config.ss_k)
        # a tensor, not a float: torch.compile (train.compile) would specialise on every step's value and recompile
        out = model(ctx_im, rob, act, truth=(fut, fut_rob), teacher_prob=torch.tensor(p), generator=ctx.generator)
        loss, parts = video_loss(out, fut, fut_rob, self.config)
        return loss, {**parts, "teacher_prob": p}

    def evaluate(self, model: VideoPredictor, log: Logger, step: int) -> dict:
        from vismpc.viz import upscale, write_gif

        device = next(model.parameters()).device
        metrics = evaluate_video(model, self.data, self.config.eval_windows, device, self.seed)
        log.scalars("val", {f"psnr_step{k + 1}": v for k, v in enumerate(metrics["psnr_per_step"])}, step)
        if self.foresight is not None and len(self.foresight):
            metrics["foresight"] = foresight_error(model, self.data, self.foresight, device)
            log.scalars("foresight", {f"{k}_step{t}": v[f"step{t}_px"][0] for k, v in metrics["foresight"].items()
                                      for t in STEPS}, step)
        ctx_im, rob, act, fut, _ = split_window(self.data.batch(self.data.val[:1], self.config.context, device),
                                                self.config.context)
        frames = strip(model(ctx_im, rob, act).images, fut)
        log.image("val/true_top_pred_bottom", np.concatenate(list(frames), axis=1), step)
        if log.folder is not None:
            write_gif(log.folder / "samples" / f"step{step:06d}.gif", upscale(frames, 4), fps=4)
        return metrics

    def checkpoint_config(self) -> dict:
        model = {k: v for k, v in to_dict(self.config).items() if k not in _LATER_DEFAULTS or v != _LATER_DEFAULTS[k]}
        return {"model": model, "dataset": self.dataset}


# config fields added after checkpoints and resume states were written: at their defaults they are left out of
# config.json and so of the run key (`vismpc.train.run_key`), so those runs still resume and stay finished
_LATER_DEFAULTS = {"train_episodes": 0}


def train_video(dataset_path: str | Path, out_dir: str | Path, training: VideoTraining | None = None,
                progress: bool = True, overwrite: bool = False) -> TrainResult:
    """Trains a DNA/SNA model through the shared trainer into the checkpoint folder `out_dir`
    (TensorBoard under `out_dir/tensorboard`, predicted-vs-true GIF strips under `out_dir/samples`)."""
    training = training or VideoTraining()
    model = training.model
    if training.train.init and model.normalise == "data" and not model.action_std:
        import json  # fine-tuning keeps the normalisation statistics the init's weights were trained with

        init = json.loads((Path(training.train.init) / "config.json").read_text()).get("model", {})
        stats = ("action_mean", "action_std", "robot_mean", "robot_std")
        # with the statistics go the dims they are sized by, where this config reads them from the data (0);
        # the recipe still checks them against the dataset
        dims = {k: int(init[k]) for k in ("action_dim", "robot_dim") if not getattr(model, k) and init.get(k)}
        model = replace(model, **dims, **{k: tuple(init[k]) for k in stats if init.get(k)})
    recipe = VideoRecipe(dataset_path, model, training.train.seed)
    if progress:
        print(size_note(recipe.config, recipe.data.source_size), flush=True)
    return train(recipe, out_dir, training.train, progress=progress, overwrite=overwrite)


def load_video_model(path: str | Path, device: str | torch.device = "cpu") -> VideoPredictor:
    """A trained VideoPredictor in eval mode; its config is `.config` and the checkpoint's meta `.meta`."""
    return load_model(path, VideoPredictor, VideoConfig, "video", device)
