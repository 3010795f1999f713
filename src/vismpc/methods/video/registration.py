"""Visual Foresight's self-supervised registration network R (§5.2-5.3, eqs. 7-11).

R takes two images stacked on channels, `R(I_a, I_b) -> F [B,2,H,W]`, the flow that warps I_b onto
I_a with the video model's bilinear operator (`vismpc.nn.warp.warp`, eq. 1): `warp(I_b, F) ≈ I_a`,
i.e. the content at pixel p of I_a is at `p - F(p)` in I_b (vismpc's sign convention; the paper
writes eq. 9 with `+`).

Architecture (§5.3): three convolutions each followed by bilinear downsampling (x1/2), three each
followed by bilinear upsampling (x2), stride 1 throughout, and a 3x3 output convolution to the
two flow channels (initialised small: R starts near the identity). `skips` (default on) concatenates
each encoder level into the decoder at its size: the paper does not say; with an 8x8 bottleneck
at 64x64 the flow at object boundaries comes out blurred without them.

Training (eq. 11, no labels): frames t and t+h of one episode of the random-policy data, warped to
each other in both directions; loss = Charbonnier photometric error (UnFlow's robust
`(x^2 + eps^2)^alpha`, over pixels whose sample lies inside the image) + `smooth_weight` x
Charbonnier of the flow's first differences. Curriculum (§5.3): the largest h grows linearly from
1 to `max_gap` over the first `curriculum` fraction of the steps (paper: 1 -> 8 over 20k of 60k).
Validation: the photometric loss on fixed held-out pairs (what selects the checkpoint: no labels)
and, where the dataset has object points, the error (px) of registering each object's true point
against its true point in the other frame (`val_registration_px`, beside the no-motion error).

Test time (eqs. 7-9, 10): `Registration.track(current, reference, points)` registers the current
image to a reference (the start or the goal image), reads the flow in a (2r+1)^2 neighbourhood of
each point and takes the per-component median, and returns the points in the current image with
the photometric error `||I_ref(d) - Î_ref(d)||_2` (averaged over the same neighbourhood) that
eq. 10 turns into weights (`vismpc.costs.registration_weights`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vismpc.checkpoint import checkpoint_dataset, load_model
from vismpc.config import Presets, to_dict
from vismpc.data.frame_pairs import FramePairs
from vismpc.errors import ConfigError
from vismpc.nn.warp import warp
from vismpc.ops import pixel_grid, to_float_images
from vismpc.train import Logger, StepContext, TrainConfig, TrainResult, train


@dataclass(frozen=True)
class RegistrationConfig:
    """Network, data and loss settings of R (training budget: `RegistrationTraining.train`)."""

    camera: str = "angled_south"
    height: int = 0                       # image size R works at; 0: the dataset camera's
    width: int = 0
    channels: tuple[int, int, int] = (32, 64, 64)   # encoder widths; the decoder mirrors them
    kernel: int = 5
    skips: bool = True
    flow_scale: float = 4.0               # output convolution x this = flow in pixels
    max_gap: int = 16                     # largest temporal distance h between the two frames (paper: 8)
    curriculum: float = 1 / 3             # fraction of the steps over which h grows from 1 to max_gap
    smooth_weight: float = 0.01            # 0.1 held the flow at zero over 600 steps here
    scales: int = 3                       # photometric loss on images blurred 1, 2, 4, ... x (1: full resolution only)
    charbonnier_alpha: float = 0.45       # UnFlow's robust penalty (x^2 + eps^2)^alpha
    charbonnier_eps: float = 1e-3
    val_fraction: float = 0.1
    eval_pairs: int = 128
    radius: int = 2                       # test time: the (2r+1)^2 neighbourhood of eqs. 9-10

    def __post_init__(self) -> None:
        if len(self.channels) != 3 or min(self.channels) < 1:
            raise ConfigError(f"registration channels must be three positive widths, got {self.channels}")
        if self.kernel < 1 or self.kernel % 2 == 0:
            raise ConfigError(f"registration kernel must be odd, got {self.kernel}")
        if self.max_gap < 1 or not 0.0 <= self.curriculum <= 1.0 or self.radius < 0:
            raise ConfigError("registration needs max_gap >= 1, 0 <= curriculum <= 1 and radius >= 0")
        if (self.height > 0) != (self.width > 0) or self.height < 0:
            raise ConfigError(f"give both height and width (or 0 for the dataset's), got {self.height}x{self.width}")


@dataclass(frozen=True)
class RegistrationTraining:
    """What `vismpc train registration` runs."""

    model: RegistrationConfig = field(default_factory=RegistrationConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(steps=60000, batch_size=16, lr=1e-3,
                                                                   eval_every=2000, precision="auto"))


PRESETS = Presets(RegistrationTraining(), {
    "small": {"model.channels": (16, 32, 32), "train.steps": 600, "train.eval_every": 200, "train.threads": 1},
    # cpu: the benchmark's R, ~25 min on one core of this machine (fp32)
    "cpu": {"train.steps": 4000, "train.batch_size": 12, "train.lr": 2e-3, "train.eval_every": 500,
            "train.schedule": "cosine",
            "train.threads": 1},
    "paper": {"model.max_gap": 8},   # 60k steps, h 1 -> 8 over the first 20k (§5.3)
})


def _conv(cin: int, cout: int, k: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2), nn.LeakyReLU(0.1))


class RegistrationNet(nn.Module):
    """R of §5.3: `forward(a [B,3,H,W], b [B,3,H,W]) -> F_{a<-b} [B,2,H,W]` with `warp(b, F) ≈ a`."""

    def __init__(self, config: RegistrationConfig):
        super().__init__()
        self.config = config
        c1, c2, c3 = config.channels
        k, s = config.kernel, config.skips
        self.encoder = nn.ModuleList([_conv(6, c1, k), _conv(c1, c2, k), _conv(c2, c3, k)])
        self.decoder = nn.ModuleList([_conv(c3, c3, 3), _conv(c3 + s * c3, c2, 3), _conv(c2 + s * c2, c1, 3)])
        self.head = nn.Conv2d(c1 + s * c1, 2, 3, padding=1)
        with torch.no_grad():  # small, not zero: a zero head passes no gradient to the layers below it
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()

    def forward(self, a: Tensor, b: Tensor) -> Tensor:
        x = torch.cat([a, b], 1) - 0.5
        skips = []
        for conv in self.encoder:  # conv, then bilinear x1/2
            x = conv(x)
            skips.append(x)
            x = F.interpolate(x, size=(max(1, x.shape[-2] // 2), max(1, x.shape[-1] // 2)), mode="bilinear",
                              align_corners=False)
        for conv, skip in zip(self.decoder, reversed(skips), strict=True):  # conv, bilinear x2 (to the skip's size)
            x = F.interpolate(conv(x), size=skip.shape[-2:], mode="bilinear", align_corners=False)
            if self.config.skips:
                x = torch.cat([x, skip], 1)
        return self.head(x).float() * self.config.flow_scale


# ---- loss (eq. 11) --------------------------------------------------------------------------
def charbonnier(x: Tensor, alpha: float, eps: float) -> Tensor:
    """UnFlow's robust penalty `(x^2 + eps^2)^alpha`, elementwise."""
    return (x.float() ** 2 + eps**2) ** alpha


def blur(images: Tensor, factor: int) -> Tensor:
    """`images [B,C,H,W]` area-downsampled by `factor` and bilinearly upsampled back (1: unchanged)."""
    if factor == 1:
        return images
    h, w = images.shape[-2:]
    small = F.adaptive_avg_pool2d(images, (max(1, h // factor), max(1, w // factor)))
    return F.interpolate(small, size=(h, w), mode="bilinear", align_corners=False)


def inside(flow: Tensor) -> Tensor:
    """`[B,1,H,W]` 1 where `p - flow(p)` (the pixel `warp` samples) lies inside the image."""
    h, w = flow.shape[-2:]
    src = pixel_grid(h, w, flow.device, flow.dtype).permute(2, 0, 1) - flow
    ok = (src[:, 0] >= 0) & (src[:, 0] <= h - 1) & (src[:, 1] >= 0) & (src[:, 1] <= w - 1)
    return ok[:, None].float()


def registration_loss(net: RegistrationNet, a: Tensor, b: Tensor, config: RegistrationConfig
                      ) -> tuple[Tensor, dict[str, float]]:
    """Eq. 11 both ways for frame pairs `a, b [B,3,H,W]`: photometric (Charbonnier, in-image pixels)
    + smooth_weight x smoothness (Charbonnier of the flow's x and y differences)."""
    flows = net(torch.cat([a, b]), torch.cat([b, a]))  # [2B,2,H,W]: F_{a<-b}, F_{b<-a}
    target, source = torch.cat([a, b]), torch.cat([b, a])
    mask = inside(flows)
    photometric = 0.0
    for k in range(config.scales):  # the source and target blurred 2^k: wider basins for motions of many pixels
        src, tgt = blur(source, 2**k), blur(target, 2**k)
        pen = charbonnier(warp(src, flows) - tgt, config.charbonnier_alpha, config.charbonnier_eps)  # [2B,3,H,W]
        photometric = photometric + (pen * mask).sum() / (mask.sum() * 3).clamp_min(1.0) / config.scales
    dy, dx = flows[..., 1:, :] - flows[..., :-1, :], flows[..., :, 1:] - flows[..., :, :-1]
    alpha, eps = config.charbonnier_alpha, config.charbonnier_eps
    smooth = charbonnier(dy, alpha, eps).mean() + charbonnier(dx, alpha, eps).mean()
    loss = photometric + config.smooth_weight * smooth
    return loss, {"photometric": float(photometric.detach()), "smooth": float(smooth.detach())}


def curriculum_gap(step: int, total: int, config: RegistrationConfig) -> int:
    """§5.3: the largest temporal distance at `step` of `total`: 1 -> max_gap linearly over the
    first `curriculum` fraction, then max_gap."""
    ramp = config.curriculum * total
    if ramp <= 0 or step >= ramp:
        return config.max_gap
    return int(round(1 + (config.max_gap - 1) * step / ramp))


# ---- data -------------------------------------------------------------------------------------
class RegistrationRecipe:
    """The trainer's recipe for R: curriculum pairs, eq. 11 both ways; selected on held-out photometric loss."""

    kind = "registration"
    select = "val_photometric"

    def __init__(self, dataset_path: str | Path, config: RegistrationConfig, seed: int = 0):
        self.dataset, self.seed = str(dataset_path), seed
        self.data = FramePairs(dataset_path, config.camera, (config.height, config.width), config.val_fraction)
        self.config = RegistrationConfig(**{**to_dict(config), "height": self.data.size[0],
                                            "width": self.data.size[1]})
        self.fingerprint = self.data.fingerprint
        self.val_pairs = self.data.pairs(np.random.default_rng(seed), config.eval_pairs, config.max_gap, True)

    def build(self) -> RegistrationNet:
        return RegistrationNet(self.config)

    def steps_per_epoch(self, batch_size: int) -> int:
        return max(1, len(self.data.images) // batch_size)

    def batch(self, ctx: StepContext) -> tuple[Tensor, Tensor]:
        gap = curriculum_gap(ctx.step, ctx.total_steps, self.config)
        idx = ctx.shard(self.data.pairs(ctx.rng, ctx.batch_size, gap))
        return self.data.batch(idx, ctx.device)

    def loss(self, model: RegistrationNet, batch: tuple[Tensor, Tensor], ctx: StepContext) -> tuple[Tensor, dict]:
        loss, parts = registration_loss(model, *batch, self.config)
        return loss, {**parts, "gap": curriculum_gap(ctx.step, ctx.total_steps, self.config)}

    def evaluate(self, model: RegistrationNet, log: Logger, step: int) -> dict:
        device = next(model.parameters()).device
        metrics = registration_metrics(model, self.data, self.val_pairs, device)
        log.scalars("val", metrics, step)
        with torch.no_grad():
            a, b = self.data.batch(self.val_pairs[:1], device)
            panel = torch.cat([a[0], b[0], warp(b, model(a, b))[0]], -1).clamp(0, 1)  # I_a | I_b | I_b warped to I_a
        log.image("val/a_b_warped", (panel.permute(1, 2, 0).cpu().numpy() * 255).astype(np.uint8), step)
        return metrics

    def checkpoint_config(self) -> dict:
        return {"model": to_dict(self.config), "dataset": self.dataset}


@torch.no_grad()
def registration_metrics(net: RegistrationNet, data: FramePairs, pairs: np.ndarray, device) -> dict:
    """On held-out frame pairs `[n,2]`: the photometric term of the loss (`val_photometric`, as
    trained: both ways, every blur scale) beside the same for no registration (zero flow,
    `val_photometric_identity`), and where the data has object points the mean error (px) of
    finding each object's true point of the first frame in the second (eq. 9, `val_registration_px`)
    beside the true displacement (`val_no_motion_px`)."""
    config = net.config
    was_training = net.training
    net.eval()
    zero = lambda a, b: torch.zeros(a.shape[0], 2, *a.shape[-2:], device=a.device)  # noqa: E731
    photometric, identity, errors, still = [], [], [], []
    for part in np.array_split(pairs, max(1, len(pairs) // 32)):
        a, b = data.batch(part, device)
        photometric.append(registration_loss(net, a, b, config)[1]["photometric"] * len(part))
        identity.append(registration_loss(zero, a, b, config)[1]["photometric"] * len(part))
        if data.points is not None:
            flows = net(a, b).cpu()  # F_{a<-b}: true points of a found in b
            for k in range(data.points.shape[1]):
                pa = torch.as_tensor(data.points[part[:, 0], k], dtype=torch.float32)
                found = torch.stack([locate(f, p[None], config.radius)[0] for f, p in zip(flows, pa, strict=True)])
                errors.append(np.linalg.norm(found.numpy() - data.points[part[:, 1], k], axis=-1))
                still.append(np.linalg.norm(pa.numpy() - data.points[part[:, 1], k], axis=-1))
    net.train(was_training)
    metrics = {"val_photometric": sum(photometric) / len(pairs), "val_photometric_identity": sum(identity) / len(pairs)}
    if errors:
        metrics.update(val_registration_px=float(np.concatenate(errors).mean()),
                       val_no_motion_px=float(np.concatenate(still).mean()))
    return metrics


def checkpoint_registration(path: str | Path, device="cpu", seed: int = 0) -> dict:
    """`registration_metrics` of a registration checkpoint on its own dataset's held-out episodes
    (the pairs its training evaluated, for the same `seed`), with its training summary."""
    import json

    from vismpc.train import describe_training

    net = load_registration(path, device)
    dataset = json.loads((Path(path) / "config.json").read_text())["dataset"]  # as recorded, for the report
    data = FramePairs(checkpoint_dataset(path), net.config.camera, (net.config.height, net.config.width),
                      net.config.val_fraction)
    pairs = data.pairs(np.random.default_rng(seed), net.config.eval_pairs, net.config.max_gap, True)
    return {"checkpoint": str(path), "dataset": dataset, "training": describe_training(net.meta),
            **{k: round(v, 5) for k, v in registration_metrics(net, data, pairs, device).items()}}


def train_registration(dataset_path: str | Path, out_dir: str | Path, training: RegistrationTraining | None = None,
                       progress: bool = True, overwrite: bool = False) -> TrainResult:
    """Trains R through the shared trainer into the checkpoint folder `out_dir`."""
    training = training or RegistrationTraining()
    recipe = RegistrationRecipe(dataset_path, training.model, training.train.seed)
    return train(recipe, out_dir, training.train, progress=progress, overwrite=overwrite)


def load_registration(path: str | Path, device: str | torch.device = "cpu") -> RegistrationNet:
    """A trained R in eval mode (`.config`, the checkpoint's `.meta`)."""
    return load_model(path, RegistrationNet, RegistrationConfig, "registration", device)


# ---- test time (eqs. 7-10) --------------------------------------------------------------------
def neighbourhood(points: Tensor, radius: int, h: int, w: int) -> tuple[Tensor, Tensor]:
    """Integer (rows, cols) `[P,(2r+1)^2]` of the pixels around each of `points [P,2]`, clamped."""
    offs = torch.arange(-radius, radius + 1)
    dr, dc = torch.meshgrid(offs, offs, indexing="ij")
    rows = (points[:, :1].round().long() + dr.reshape(1, -1)).clamp(0, h - 1)
    cols = (points[:, 1:].round().long() + dc.reshape(1, -1)).clamp(0, w - 1)
    return rows, cols


def locate(flow: Tensor, points: Tensor, radius: int = 2) -> Tensor:
    """Eq. 9 with the median: where `points [P,2]` of the reference image are in the registered
    image, `points - median F(neighbourhood)` per component, for `flow = R(I_ref, I_t) [2,H,W]`."""
    rows, cols = neighbourhood(points, radius, *flow.shape[-2:])
    vectors = flow[:, rows, cols]  # [2,P,n]
    return points.float() - vectors.median(-1).values.T.float()


def photometric_error(reference: Tensor, warped: Tensor, points: Tensor, radius: int = 2) -> Tensor:
    """Eq. 10's `||I_ref(d) - Î_ref(d)||_2` (RGB in [0,1]) averaged over the neighbourhood of each of
    `points [P,2]`: `[P]`. reference, warped `[3,H,W]`."""
    rows, cols = neighbourhood(points, radius, *reference.shape[-2:])
    diff = reference[:, rows, cols] - warped[:, rows, cols]  # [3,P,n]
    return torch.linalg.vector_norm(diff.float(), dim=0).mean(-1)


class Registration:
    """Test-time registration with a trained R: `track(current, reference, points)`."""

    def __init__(self, net: RegistrationNet, device: str | torch.device = "cpu"):
        self.net, self.device = net.to(device).eval(), torch.device(device)
        self.size, self.radius = (net.config.height, net.config.width), net.config.radius

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu") -> Registration:
        return cls(load_registration(path, device), device)

    def _image(self, rgb) -> Tensor:
        arr = np.asarray(rgb)
        if arr.ndim != 3 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
            raise ConfigError(f"registration needs uint8 [H,W,3] images, got {arr.dtype} {list(arr.shape)}")
        if tuple(arr.shape[:2]) != self.size:
            raise ConfigError(f"registration network works on {self.size[0]}x{self.size[1]} images, got "
                              f"{arr.shape[0]}x{arr.shape[1]} (train R on data of this camera size)")
        return to_float_images(arr, self.device)

    @torch.no_grad()
    def track(self, current, reference, points) -> tuple[Tensor, Tensor, Tensor]:
        """Eqs. 7-10 for one reference: `current`, `reference` uint8 `[H,W,3]`, `points [P,2]` (row,
        col) in the reference. Returns the points in the current image `[P,2]`, their photometric
        errors `[P]` and the current image warped onto the reference `[3,H,W]` (Fig. 8's rows)."""
        cur, ref = self._image(current)[None], self._image(reference)[None]
        flow = self.net(ref, cur)  # F_{ref<-t}, eq. 7
        warped = warp(cur, flow)[0]  # eq. 8
        pts = torch.as_tensor(np.asarray(points, dtype=np.float32)).reshape(-1, 2)
        found = locate(flow[0].cpu(), pts, self.radius)
        return found, photometric_error(ref[0].cpu(), warped.cpu(), pts, self.radius), warped.cpu()
