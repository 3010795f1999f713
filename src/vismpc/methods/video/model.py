"""Action-conditioned video prediction by pixel transformation: DNA and SNA (Visual Foresight §4).

A stack of convolutional LSTMs (encoder-decoder with skip connections), conditioned on the action
and the pusher state at its bottleneck, predicts at each step a 2-D flow field (and, for SNA,
compositing masks):
  dna      eq. 1: Î_{t+1} = F ◇ Î_t
  sna      eq. 4: Î_{t+1} = M_0 I_0 + M_1 (F ◇ Î_t)               (I_0 untransformed)
  sna_all  eq. 3: Î_{t+1} = Σ_j M_j (F_j ◇ Î_j) over I_0 and every previous image
Designated-pixel distributions go through the same transformations (eq. 2), normalised each step.
I_0 is the last real context frame: the current camera image, on which designated pixels are given.

Shapes: `B` batch, `c` context frames, `H` predicted steps, `A` action and `R` robot-state dims,
`P` designated pixels, images `[3,h,w]` float in [0,1]. Also here: the training objective
(L2 + optional gradient difference, scheduled sampling), held-out PSNR/SSIM, `train_video` and
`load_video_model`.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from vismpc.checkpoint import load_module, save_checkpoint
from vismpc.errors import ConfigError, DatasetError
from vismpc.nn.convlstm import ConvLSTMCell
from vismpc.nn.warp import composite, normalise, warp

MODELS = ("dna", "sna", "sna_all")


@dataclass(frozen=True)
class VideoConfig:
    """Model and training settings; `VideoConfig.preset('small'|'cpu'|'gpu', **overrides)` for the sizes."""

    model: str = "sna"
    camera: str = "angled_south"
    height: int = 64
    width: int = 64
    context: int = 2
    channels: tuple[int, int] = (32, 64)   # ConvLSTM widths at 1/2 and 1/4 resolution
    action_dim: int = 2
    robot_dim: int = 4
    action_scale: float = 4.0              # actions (m/s) and robot state (m, m/s) are multiplied by this
    max_flow: float = 3.0                  # largest flow component, pixels per step at model resolution
    max_sources: int = 8                   # sna_all: I_0 plus the latest max_sources - 1 images
    # training
    horizon: int = 8                       # predicted steps per training sequence
    batch_size: int = 16
    steps: int = 20000
    lr: float = 1e-3
    gdl_weight: float = 0.0                # weight of the gradient-difference term
    robot_weight: float = 1.0              # weight of the pusher-state prediction loss
    ss_k: float = 900.0                    # scheduled sampling: teacher prob k / (k + exp(step / k))
    val_fraction: float = 0.1
    eval_every: int = 1000
    eval_windows: int = 64
    seed: int = 0
    threads: int = 0                       # torch CPU threads (0: leave as is)

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ConfigError(f"unknown video model {self.model!r}: choose one of {', '.join(MODELS)}")
        if self.height % 4 or self.width % 4:
            raise ConfigError(f"video model image size must be divisible by 4, got {self.height}x{self.width}")
        if self.context < 1 or self.horizon < 1:
            raise ConfigError(f"need context >= 1 and horizon >= 1, got {self.context} and {self.horizon}")
        if self.max_sources < 2:
            raise ConfigError(f"max_sources must be at least 2, got {self.max_sources}")

    @staticmethod
    def preset(name: str, **overrides) -> "VideoConfig":
        """'small': 32x32, narrow (the demo's model, minutes on a CPU core); 'cpu': 64x64, as narrow
        (about 30 min on one CPU core); 'gpu': 64x64, the larger model."""
        if name not in PRESETS:
            raise ConfigError(f"unknown video preset {name!r}: choose one of {', '.join(PRESETS)}")
        return replace(VideoConfig(), **{**PRESETS[name], **overrides})

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "VideoConfig":
        known = {f.name for f in fields(VideoConfig)}
        bad = set(d) - known
        if bad:
            raise ConfigError(f"unknown video config key(s) {sorted(bad)}")
        d = dict(d)
        if "channels" in d:
            d["channels"] = tuple(d["channels"])
        return VideoConfig(**d)


_SMALL = dict(height=32, width=32, channels=(12, 24), max_flow=2.0, batch_size=12, horizon=6, steps=2800,
              ss_k=300.0, eval_every=700, eval_windows=32, threads=1)
PRESETS: dict[str, dict] = {
    "small": _SMALL,
    "cpu": {**_SMALL, "height": 64, "width": 64, "max_flow": 3.0},  # the same network at full size
    "gpu": dict(height=64, width=64, channels=(32, 64), max_flow=3.0, batch_size=32, horizon=10, steps=20000,
                ss_k=900.0, eval_every=1000, eval_windows=256),
}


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
        self.lstm2 = ConvLSTMCell(c2 + cond, c2)
        self.lstm3 = ConvLSTMCell(c2 + c1, c1)
        self.dec = nn.Conv2d(c1 + 3, c1, 3, padding=1)
        self.head = nn.Conv2d(c1, 2 * self.n_flows + self.n_masks, 3, padding=1)
        self.robot_step = nn.Linear(cond, config.robot_dim)
        with torch.no_grad():  # start near the identity flow; SNA starts favouring the warped image
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()
            if config.model == "sna":
                self.head.bias[2:].copy_(torch.tensor([-1.0, 1.0]))

    # ---- one step -------------------------------------------------------------------------
    def core(self, x: Tensor, action: Tensor, robot: Tensor, state: list | None):
        """Flows `[B,n_flows,2,h,w]` (pixels), mask logits `[B,n_masks,h,w]`, next robot `[B,R]`
        and the new recurrent state, from image `x [B,3,h,w]`, action `[B,A]`, robot `[B,R]`."""
        s = self.config.action_scale
        cond = torch.cat([action, robot], dim=1) * s
        st = state or [None, None, None]
        e1 = F.relu(self.enc1(x))
        h1, st[0] = self.lstm1(e1, st[0])
        e2 = F.relu(self.enc2(h1))
        tiled = cond[:, :, None, None].expand(-1, -1, *e2.shape[-2:])
        h2, st[1] = self.lstm2(torch.cat([e2, tiled], dim=1), st[1])
        h3, st[2] = self.lstm3(torch.cat([F.interpolate(h2, scale_factor=2.0), h1], dim=1), st[2])
        d = F.relu(self.dec(torch.cat([F.interpolate(h3, scale_factor=2.0), x], dim=1)))
        out = self.head(d)
        nf = 2 * self.n_flows
        flows = self.config.max_flow * torch.tanh(out[:, :nf]).unflatten(1, (self.n_flows, 2))
        next_robot = robot + self.robot_step(cond) / s
        return flows, out[:, nf:], next_robot, st

    def compose(self, x: Tensor, dist: Tensor | None, flows: Tensor, logits: Tensor,
                sources: _Sources) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """Next image `[B,3,h,w]`, distributions `[B,P,h,w]` and masks `[B,S,h,w]` from the
        current input `x`, its distributions `dist` and `sources` (sources[0] is I_0)."""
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
                truth: tuple[Tensor, Tensor] | None = None, teacher_prob: float = 0.0,
                generator: torch.Generator | None = None) -> VideoOutput:
        """Rolls out from `context [B,c,3,h,w]` with robot states `[B,c,R]` and actions
        `[B,c-1+H,A]` (the c-1 actions between context frames, then H future ones).

        dists `[B,P,h,w]`: designated-pixel distributions on the last context frame (I_0).
        truth: ground-truth future (images `[B,H,3,h,w]`, robot `[B,H,R]`) fed instead of the
        model's own predictions with probability `teacher_prob` per sample and step (training).
        """
        b, c = context.shape[:2]
        horizon = actions.shape[1] - (c - 1)
        if horizon < 1 or robot.shape[1] != c:
            raise ConfigError(f"need actions [B,c-1+H,A] with H >= 1 and robot [B,c,R] for c={c} context frames, "
                              f"got {list(actions.shape)} and {list(robot.shape)}")
        state, sources = None, _Sources()
        images, robots, masks, out_dists = [], [], [], []
        x, r, dist = context[:, 0], robot[:, 0], dists
        for t in range(c - 1 + horizon):
            if t < c:
                x, r = context[:, t], robot[:, t]
            elif truth is not None and teacher_prob > 0:
                use = torch.rand(b, device=x.device, generator=generator) < teacher_prob
                x = torch.where(use[:, None, None, None], truth[0][:, t - c], x)
                r = torch.where(use[:, None], truth[1][:, t - c], r)
            flows, logits, r_next, state = self.core(x, actions[:, t], r, state)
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
    """L2 over predicted frames `[B,H,3,h,w]` (+ gdl, + robot-state L2); returns (loss, parts)."""
    l2 = F.mse_loss(out.images, images)
    parts = {"l2": l2, "robot": F.mse_loss(out.robot * config.action_scale, robot * config.action_scale)}
    loss = l2 + config.robot_weight * parts["robot"]
    if config.gdl_weight > 0:
        parts["gdl"] = gradient_difference(out.images, images)
        loss = loss + config.gdl_weight * parts["gdl"]
    return loss, {k: float(v.detach()) for k, v in parts.items()}


def psnr(pred: Tensor, target: Tensor) -> Tensor:
    """Peak signal-to-noise ratio (dB, peak 1) of images `[...,C,h,w]`: `[...]`."""
    mse = ((pred - target) ** 2).mean((-3, -2, -1)).clamp_min(1e-10)
    return -10.0 * torch.log10(mse)


def ssim(pred: Tensor, target: Tensor, window: int = 7, sigma: float = 1.5) -> Tensor:
    """Mean SSIM (Wang et al. 2004, Gaussian window, valid region) of images `[...,C,h,w]`: `[...]`."""
    shape = pred.shape[:-3]
    x, y = pred.reshape(-1, *pred.shape[-3:]), target.reshape(-1, *target.shape[-3:])
    ch = x.shape[1]
    g = torch.exp(-((torch.arange(window, dtype=x.dtype, device=x.device) - window // 2) ** 2) / (2 * sigma**2))
    g = g / g.sum()
    k = (g[:, None] * g[None, :]).expand(ch, 1, window, window)
    blur = lambda z: F.conv2d(z, k, groups=ch)  # noqa: E731
    mx, my = blur(x), blur(y)
    vx, vy, cxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return s.mean((-3, -2, -1)).reshape(shape)


# ---- data ------------------------------------------------------------------------------------
class VideoSequences:
    """Training windows of `context + horizon` frames from an episode store, resized to the model
    size once at load (area averaging). Episodes are split into train and held-out by index."""

    def __init__(self, dataset_path: str | Path, config: VideoConfig):
        from vismpc.data.store import EpisodeStore

        store = EpisodeStore.open(dataset_path)
        if config.camera not in store.camera_names:
            raise DatasetError(f"{dataset_path}: no camera {config.camera!r} (has {', '.join(store.camera_names)})")
        self.fingerprint = store.fingerprint()
        self.length = config.context + config.horizon
        rgb = np.asarray(store.array(f"rgb/{config.camera}"))
        self.images = resize_images(torch.from_numpy(rgb), config.height, config.width)  # [N,3,h,w] uint8
        self.actions = torch.from_numpy(np.asarray(store.array("action"), dtype=np.float32))
        self.robot = torch.from_numpy(np.asarray(store.array("robot"), dtype=np.float32))
        ends = np.asarray(store.episode_ends)
        starts = np.concatenate([[0], ends[:-1]])
        n_val = max(1, int(round(config.val_fraction * len(ends)))) if len(ends) > 1 else 0
        split = len(ends) - n_val
        self.train = self._windows(starts[:split], ends[:split])
        self.val = self._windows(starts[split:], ends[split:]) if n_val else self.train
        if len(self.train) == 0:
            raise DatasetError(f"{dataset_path}: no episode has {self.length} frames for context + horizon")

    def _windows(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        return np.array([s for a, e in zip(starts, ends) for s in range(a, e - self.length + 1)], dtype=np.int64)

    def batch(self, starts: np.ndarray, context: int, device) -> dict[str, Tensor]:
        """Windows starting at `starts [B]`: images `[B,T,3,h,w]` float, actions `[B,T-1,A]`, robot `[B,T,R]`."""
        idx = torch.from_numpy(starts)[:, None] + torch.arange(self.length)
        return {"images": (self.images[idx].float() / 255.0).to(device),
                "actions": self.actions[idx[:, :-1]].to(device), "robot": self.robot[idx].to(device)}


def resize_images(rgb: Tensor, height: int, width: int) -> Tensor:
    """uint8 `[N,H,W,3]` -> uint8 `[N,3,height,width]` (area averaging when shrinking), in chunks."""
    out = []
    for chunk in rgb.split(2048):
        x = chunk.permute(0, 3, 1, 2).float()
        if x.shape[-2:] != (height, width):
            x = F.interpolate(x, size=(height, width), mode="area")
        out.append(x.round().clamp(0, 255).to(torch.uint8))
    return torch.cat(out)


def split_window(batch: dict[str, Tensor], context: int):
    """(context images, context robot, actions, future images, future robot) of a window batch."""
    im, rb = batch["images"], batch["robot"]
    return im[:, :context], rb[:, :context], batch["actions"], im[:, context:], rb[:, context:]


@torch.no_grad()
def evaluate_video(model: VideoPredictor, data: VideoSequences, n: int, device, seed: int = 0) -> dict:
    """Held-out PSNR/SSIM per prediction step (no teacher forcing) on `n` windows, plus the L2."""
    rng = np.random.default_rng(seed)
    starts = rng.choice(data.val, size=min(n, len(data.val)), replace=False)
    model.eval()
    ps, ss, l2 = [], [], []
    for chunk in np.array_split(starts, max(1, len(starts) // 32)):
        ctx, rob, act, fut, _ = split_window(data.batch(chunk, model.config.context, device), model.config.context)
        out = model(ctx, rob, act)
        ps.append(psnr(out.images, fut))
        ss.append(ssim(out.images, fut))
        l2.append(((out.images - fut) ** 2).mean((2, 3, 4)))
    model.train()
    p, s = torch.cat(ps).mean(0), torch.cat(ss).mean(0)
    return {"psnr_per_step": [round(float(v), 3) for v in p], "ssim_per_step": [round(float(v), 4) for v in s],
            "val_l2": float(torch.cat(l2).mean()), "val_windows": int(len(starts))}


def strip(out_images: Tensor, truth: Tensor) -> np.ndarray:
    """GIF frames `[H,2h,w,3]` uint8: truth on top, prediction below, for the first sequence."""
    both = torch.cat([truth[0], out_images[0]], dim=-2).clamp(0, 1)  # [H,3,2h,w]
    return (both.permute(0, 2, 3, 1).cpu().numpy() * 255).round().astype(np.uint8)


# ---- training ------------------------------------------------------------------------------
def teacher_probability(step: int, k: float) -> float:
    """Scheduled sampling (Bengio et al. 2015; Finn et al. 2016): k / (k + exp(step / k))."""
    return k / (k + math.exp(min(step / k, 700.0)))


def train_video(dataset_path: str | Path, out_dir: str | Path, config: VideoConfig | None = None,
                progress: bool = True, device: str = "auto") -> Path:
    """Trains a DNA/SNA model on an episode store and writes a checkpoint folder to `out_dir`
    (model.safetensors, config.json, meta.json with held-out PSNR/SSIM per step and the training
    time), TensorBoard logs under `out_dir/tb` and predicted-vs-true GIF strips under
    `out_dir/samples`. Returns `out_dir`."""
    from torch.utils.tensorboard import SummaryWriter

    from vismpc.device import resolve_device
    from vismpc.viz import upscale, write_gif

    config = config or VideoConfig()
    dev = resolve_device(device)
    if config.threads:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    gen = torch.Generator(device=dev).manual_seed(config.seed)
    data = VideoSequences(dataset_path, config)
    out_dir = Path(out_dir)
    model = VideoPredictor(config).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    writer = SummaryWriter(str(out_dir / "tb"))
    start, metrics, history = time.perf_counter(), {}, []

    def evaluate_and_save(step: int) -> None:
        nonlocal metrics
        metrics = evaluate_video(model, data, config.eval_windows, dev, config.seed)
        for k, v in enumerate(metrics["psnr_per_step"]):
            writer.add_scalar(f"val/psnr_step{k + 1}", v, step)
        writer.add_scalar("val/l2", metrics["val_l2"], step)
        ctx, rob, act, fut, _ = split_window(data.batch(data.val[:1], config.context, dev), config.context)
        with torch.no_grad():
            frames = strip(model(ctx, rob, act).images, fut)
        writer.add_image("val/true_top_pred_bottom", np.concatenate(list(frames), axis=1), step, dataformats="HWC")
        write_gif(out_dir / "samples" / f"step{step:06d}.gif", upscale(frames, 4), fps=4)
        history.append({"step": step, **metrics})
        save_checkpoint(out_dir, model, config.to_dict(), kind="video", meta={
            "dataset": str(dataset_path), "dataset_fingerprint": data.fingerprint, "step": step,
            "train_time_s": round(time.perf_counter() - start, 1), "metrics": metrics, "history": history})

    bar = tqdm(range(1, config.steps + 1), desc=f"train {config.model}", disable=not progress, dynamic_ncols=True)
    for step in bar:
        batch = data.batch(rng.choice(data.train, size=config.batch_size), config.context, dev)
        ctx, rob, act, fut, fut_rob = split_window(batch, config.context)
        p = teacher_probability(step, config.ss_k)
        out = model(ctx, rob, act, truth=(fut, fut_rob), teacher_prob=p, generator=gen)
        loss, parts = video_loss(out, fut, fut_rob, config)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 25 == 0 or step == 1:
            for k, v in parts.items():
                writer.add_scalar(f"train/{k}", v, step)
            writer.add_scalar("train/teacher_prob", p, step)
            bar.set_postfix(l2=f"{parts['l2']:.5f}", tp=f"{p:.2f}")
        if step % config.eval_every == 0 or step == config.steps:
            evaluate_and_save(step)
    writer.close()
    return out_dir


def load_video_model(path: str | Path, device: str | torch.device = "cpu") -> VideoPredictor:
    """A trained VideoPredictor in eval mode; its config is `.config` and the checkpoint's meta `.meta`."""
    model, _, meta = load_module(path, lambda d: VideoPredictor(VideoConfig.from_dict(d)), kind="video",
                                 device=device)
    model.meta = meta
    return model.eval()
