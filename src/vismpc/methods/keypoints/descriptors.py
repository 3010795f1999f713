"""Dense correspondence: a fully convolutional descriptor network, its losses and its training.

The network maps an RGB image [B,3,h,w] in [0,1] to a full-resolution descriptor image [B,D,h,w]
(Dense Object Nets; "Keypoints into the Future" appendix 6). It is trained self-supervised on two
camera views of the same time step, with matches from depth and the known cameras
(vismpc.data.correspondence), using the heatmap + spatial expectation losses (eqs. 9-14) or,
alternatively, the pixelwise contrastive loss of Dense Object Nets. Training goes through the
shared trainer (`vismpc.train`) with `DescriptorRecipe`; sizes are `PRESETS` ('small' for CPU,
'large' for GPU).

A variant without depth or a second camera (`WarpDescriptorTraining`, `vismpc train descriptors2d`):
the pairs are one camera's frame and a synthetic warp of it (random homography, crop, colour
jitter: vismpc.nn.homography) with matches from the known warp (`WarpPairSampler`); the same
network and losses, eq. 14 without its depth term (eq. 13) by default.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vismpc.checkpoint import load_module
from vismpc.config import Presets, from_dict, to_dict
from vismpc.data.correspondence import PairLabels, colour_foreground_mask, sample_training_pairs, sample_warp_pairs
from vismpc.data.store import EpisodeStore
from vismpc.data.windows import original_episodes, split_store
from vismpc.device import resolve_device
from vismpc.errors import ConfigError, DatasetError
from vismpc.nn.homography import WarpConfig, jitter_colours, sample_homography, sample_jitter, warp_image
from vismpc.ops import (
    bilinear_sample,
    descriptor_distance_sq,
    expected_depth,
    pixel_grid,
    spatial_expectation,
    to_float_images,
)
from vismpc.train import Logger, StepContext, TrainConfig, TrainResult, train

KIND = "descriptors"


# ---- the network ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class DescriptorNetConfig:
    """Architecture: a full-resolution stem, ResNet stages of basic blocks (stage i has blocks[i]
    blocks of width widths[i] and dilation dilations[i]) run at 1/stride resolution, then a head
    that upsamples to full resolution, fuses the stem features (1x1 conv) and outputs descriptor_dim
    channels (3x3 conv)."""

    descriptor_dim: int = 3
    stem_width: int = 32
    widths: tuple[int, ...] = (32, 64)
    blocks: tuple[int, ...] = (2, 2)
    dilations: tuple[int, ...] = (1, 2)
    stride: int = 2
    groups: int = 8  # GroupNorm groups

    def validate(self) -> None:
        if not (len(self.widths) == len(self.blocks) == len(self.dilations)) or not self.widths:
            raise ConfigError(f"descriptor net: widths, blocks and dilations need one entry per stage (got "
                              f"{len(self.widths)}, {len(self.blocks)}, {len(self.dilations)})")
        if self.descriptor_dim < 1 or self.stride not in (1, 2, 4) or min(self.blocks) < 1:
            raise ConfigError("descriptor net: need descriptor_dim >= 1, stride in {1, 2, 4}, blocks >= 1")
        if any(w % self.groups for w in (self.stem_width, *self.widths)):
            raise ConfigError(f"descriptor net: every width must be divisible by groups={self.groups}")


def _conv_norm(c_in: int, c_out: int, groups: int, dilation: int = 1, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
                         nn.GroupNorm(groups, c_out))


class BasicBlock(nn.Module):
    """ResNet basic block with dilation: two 3x3 convs + skip (1x1 conv where widths differ)."""

    def __init__(self, c_in: int, c_out: int, dilation: int, groups: int):
        super().__init__()
        self.conv1 = _conv_norm(c_in, c_out, groups, dilation)
        self.conv2 = _conv_norm(c_out, c_out, groups, dilation)
        self.skip = nn.Identity() if c_in == c_out else nn.Conv2d(c_in, c_out, 1, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.conv2(F.relu(self.conv1(x))) + self.skip(x))


class DescriptorNet(nn.Module):
    """Fully convolutional: images [B,3,h,w] float in [0,1] -> descriptor images [B,D,h,w]."""

    def __init__(self, config: DescriptorNetConfig = DescriptorNetConfig()):
        super().__init__()
        config.validate()
        self.config = config
        g = config.groups
        self.stem = nn.Sequential(_conv_norm(3, config.stem_width, g), nn.ReLU())
        self.down = (nn.Identity() if config.stride == 1 else
                     nn.Sequential(_conv_norm(config.stem_width, config.stem_width, g, stride=config.stride),
                                   nn.ReLU()))
        layers, c = [], config.stem_width
        for width, n, dilation in zip(config.widths, config.blocks, config.dilations, strict=False):
            for _ in range(n):
                layers.append(BasicBlock(c, width, dilation, g))
                c = width
        self.stages = nn.Sequential(*layers)
        self.fuse = nn.Sequential(nn.Conv2d(c + config.stem_width, config.stem_width, 1, bias=False),
                                  nn.GroupNorm(g, config.stem_width), nn.ReLU())
        self.out = nn.Conv2d(config.stem_width, config.descriptor_dim, 3, padding=1)

    def forward(self, images: Tensor) -> Tensor:
        stem = self.stem((images - 0.5) / 0.25)
        deep = self.stages(self.down(stem))
        if deep.shape[-2:] != stem.shape[-2:]:
            deep = F.interpolate(deep, size=stem.shape[-2:], mode="bilinear", align_corners=False)
        return self.out(self.fuse(torch.cat([deep, stem], dim=1)))


# ---- losses --------------------------------------------------------------------------------------
@dataclass
class PairBatch:
    """Two views (a, b) of the same time steps with correspondence labels (see PairLabels).

    rgb_a, rgb_b [B,3,h,w] float in [0,1]; depth_b [B,h,w]; match_a, match_b [B,M,2] (row, col);
    match_depth_b, match_valid [B,M]; nonmatch_a, nonmatch_b [B,N,2]; nonmatch_valid [B,N]."""

    rgb_a: Tensor
    rgb_b: Tensor
    depth_b: Tensor
    match_a: Tensor
    match_b: Tensor
    match_depth_b: Tensor
    match_valid: Tensor
    nonmatch_a: Tensor
    nonmatch_b: Tensor
    nonmatch_valid: Tensor

    def to(self, device: torch.device) -> PairBatch:
        return PairBatch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


def _masked_mean(values: Tensor, valid: Tensor) -> Tensor:
    """Mean of values [...] over valid [...] entries (0 when none are valid)."""
    w = valid.to(values.dtype)
    return (values * w).sum() / w.sum().clamp_min(1.0)


def target_heatmap(target: Tensor, h: int, w: int, sigma: float) -> Tensor:
    """Ground-truth heatmap exp(-||p - p*||^2 / sigma^2) (eq. 6). target [B,K,2] -> [B,K,h,w]."""
    grid = pixel_grid(h, w, target.device, target.dtype)
    return torch.exp(-(grid - target[:, :, None, None]).square().sum(-1) / sigma ** 2)


def heatmap_loss(heatmap: Tensor, target: Tensor, valid: Tensor, sigma: float) -> Tensor:
    """Eq. 9: per-match pixel-mean squared error of the unnormalised heatmap [B,K,h,w] to the
    Gaussian at target [B,K,2], averaged over valid [B,K] matches."""
    gt = target_heatmap(target, heatmap.shape[-2], heatmap.shape[-1], sigma)
    return _masked_mean((heatmap - gt).square().mean(dim=(-2, -1)), valid)


def spatial_pixel_loss(expected: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Eq. 12: L1 distance (pixels) of expected [B,K,2] to target [B,K,2], mean over valid [B,K]."""
    return _masked_mean((expected - target).abs().sum(-1), valid)


def spatial_depth_loss(expected: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Eq. 13: L1 error (metres) of expected depth [B,K] to target [B,K], mean over valid [B,K]."""
    return _masked_mean((expected - target).abs(), valid)


def pixelwise_contrastive_loss(desc_a: Tensor, desc_b: Tensor, batch: PairBatch, margin: float) -> dict[str, Tensor]:
    """Dense Object Nets: matches pulled together (squared L2), non-matches pushed beyond `margin`
    (squared hinge), the non-match term averaged over the hard (non-zero) ones."""
    da, db = bilinear_sample(desc_a, batch.match_a), bilinear_sample(desc_b, batch.match_b)
    match = _masked_mean((da - db).square().sum(-1), batch.match_valid)
    na, nb = bilinear_sample(desc_a, batch.nonmatch_a), bilinear_sample(desc_b, batch.nonmatch_b)
    hinge = (margin - (na - nb).square().sum(-1).add(1e-12).sqrt()).clamp_min(0).square()
    hard = batch.nonmatch_valid & (hinge > 0)
    nonmatch = (hinge * hard).sum() / hard.sum().clamp_min(1)
    return {"match": match, "nonmatch": nonmatch, "total": match + nonmatch}


@dataclass(frozen=True)
class DescriptorLossConfig:
    """Objective and labels. loss: 'spatial' (eq. 14: heatmap_weight * eq. 9 + spatial_weight * eq. 12 +
    depth_weight * eq. 13; the paper's eq. 14 is depth_weight = spatial_weight) or 'contrastive'."""

    loss: str = "spatial"
    eta: float = 1.0             # heatmap temperature (eq. 7), descriptor units
    sigma: float = 1.0           # ground-truth heatmap width (eq. 6), pixels
    heatmap_weight: float = 100.0
    spatial_weight: float = 1.0
    depth_weight: float = 10.0
    margin: float = 0.5          # contrastive non-match margin
    n_matches: int = 64
    n_nonmatches: int = 64
    depth_tolerance: float = 0.01
    val_fraction: float = 0.1
    val_pairs: int = 128

    def validate(self) -> None:
        if self.loss not in ("spatial", "contrastive"):
            raise ConfigError(f"descriptor training: unknown loss {self.loss!r}: spatial or contrastive")
        if self.n_matches < 1 or self.val_pairs < 1:
            raise ConfigError("descriptor training: n_matches and val_pairs must be >= 1")
        if self.eta <= 0 or self.sigma <= 0:
            raise ConfigError("descriptor training: eta and sigma must be positive")
        if not 0 < self.val_fraction < 1:
            raise ConfigError(f"descriptor training: val_fraction must be in (0, 1), got {self.val_fraction}")

    def __post_init__(self) -> None:
        self.validate()


@dataclass(frozen=True)
class DescriptorTraining:
    """What `vismpc train descriptors` runs: network, objective and the trainer's settings."""

    net: DescriptorNetConfig = field(default_factory=lambda: DescriptorNetConfig(
        stem_width=16, widths=(32, 32, 32), blocks=(1, 1, 2), dilations=(1, 2, 4), stride=2))
    loss: DescriptorLossConfig = field(default_factory=DescriptorLossConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(steps=1400, batch_size=8, lr=1e-3, eval_every=200,
                                                                   log_every=20))


_LARGE = {"net.stem_width": 64, "net.widths": (64, 128, 256, 256), "net.blocks": (2, 2, 2, 2),
          "net.dilations": (1, 2, 4, 8), "net.stride": 1, "train.steps": 3000}  # no striding, as the paper (GPU)
PRESETS = Presets(DescriptorTraining(), {
    "small": {},   # half-resolution stages: 1400 steps take about 10 min at 64x64 on two CPU cores
    "large": _LARGE,
})


@dataclass(frozen=True)
class WarpDescriptorTraining:
    """What `vismpc train descriptors2d` runs: descriptors from synthetic warps of one camera's
    frames (`camera`; None: the dataset's first), no depth and no second camera. The network and
    trainer settings are `DescriptorTraining`'s; the loss is eq. 14 without eq. 13 (depth_weight 0);
    `foreground`: matches on the pixels whose colour differs from the table's (else anywhere)."""

    net: DescriptorNetConfig = field(default_factory=lambda: DescriptorTraining().net)
    loss: DescriptorLossConfig = field(default_factory=lambda: DescriptorLossConfig(depth_weight=0.0))
    warp: WarpConfig = field(default_factory=WarpConfig)
    camera: str | None = None
    foreground: bool = True
    train: TrainConfig = field(default_factory=lambda: DescriptorTraining().train)


WARP_PRESETS = Presets(WarpDescriptorTraining(), {"small": {}, "large": _LARGE})


def correspondence_logits(desc_a: Tensor, desc_b: Tensor, points_a: Tensor, eta: float) -> Tensor:
    """-||I_D^b(p) - I_D^a(q)||^2 / eta^2 for the descriptors at a's points: the log of eq. 7.

    desc_a, desc_b [B,D,h,w], points_a [B,K,2] -> [B,K,h,w]."""
    return -descriptor_distance_sq(desc_b, bilinear_sample(desc_a, points_a)) / eta ** 2


def _softmax_2d(logits: Tensor) -> Tensor:
    b, k, h, w = logits.shape
    return torch.softmax(logits.reshape(b, k, h * w), dim=-1).reshape(b, k, h, w)


def spatial_losses(desc_a: Tensor, desc_b: Tensor, batch: PairBatch, cfg: DescriptorLossConfig) -> dict[str, Tensor]:
    """Heatmap (eq. 9), spatial pixel (eq. 12) and depth (eq. 13) losses and their total (eq. 14)."""
    logits = correspondence_logits(desc_a, desc_b, batch.match_a, cfg.eta)
    prob = _softmax_2d(logits)
    losses = {"heatmap": heatmap_loss(logits.exp(), batch.match_b, batch.match_valid, cfg.sigma),
              "pixel": spatial_pixel_loss(spatial_expectation(prob), batch.match_b, batch.match_valid),
              "depth": spatial_depth_loss(expected_depth(prob, batch.depth_b), batch.match_depth_b, batch.match_valid)}
    losses["total"] = (cfg.heatmap_weight * losses["heatmap"] + cfg.spatial_weight * losses["pixel"]
                       + cfg.depth_weight * losses["depth"])
    return losses


def pair_losses(desc_a: Tensor, desc_b: Tensor, batch: PairBatch, cfg: DescriptorLossConfig) -> dict[str, Tensor]:
    """The configured loss (cfg.loss) of descriptor images [B,D,h,w] of a batch of pairs; 'total' is minimised."""
    if cfg.loss == "contrastive":
        return pixelwise_contrastive_loss(desc_a, desc_b, batch, cfg.margin)
    return spatial_losses(desc_a, desc_b, batch, cfg)


def describe_pairs(net: nn.Module, batch: PairBatch) -> tuple[Tensor, Tensor]:
    """Descriptor images of both views in one forward pass: ([B,D,h,w], [B,D,h,w])."""
    return net(torch.cat([batch.rgb_a, batch.rgb_b])).chunk(2)


def match_pixel_errors(desc_a: Tensor, desc_b: Tensor, batch: PairBatch, eta: float) -> Tensor:
    """Pixel distance of each valid match's spatial-expectation localisation in b to its label: [n]."""
    pred = spatial_expectation(_softmax_2d(correspondence_logits(desc_a, desc_b, batch.match_a, eta)))
    return torch.linalg.vector_norm(pred - batch.match_b, dim=-1)[batch.match_valid]


# ---- data ----------------------------------------------------------------------------------------
def _episode_steps(store: EpisodeStore, episodes: np.ndarray) -> np.ndarray:
    """Frame indices `[T]` of the chosen episodes."""
    return np.concatenate([np.arange(store.episode_slice(int(k)).start, store.episode_slice(int(k)).stop)
                           for k in episodes])


def _pair_batch(labels: list[PairLabels], rgb_a: Tensor, rgb_b: Tensor, depth_b: Tensor) -> PairBatch:
    """A PairBatch of images `[B,3,h,w]`, depth `[B,h,w]` and B pairs' labels."""
    def stack(name: str, dtype=torch.float32) -> Tensor:
        return torch.from_numpy(np.stack([getattr(lab, name) for lab in labels])).to(dtype)

    return PairBatch(rgb_a=rgb_a, rgb_b=rgb_b, depth_b=depth_b, match_a=stack("match_a"), match_b=stack("match_b"),
                     match_depth_b=stack("match_depth_b"), match_valid=stack("match_valid", torch.bool),
                     nonmatch_a=stack("nonmatch_a"), nonmatch_b=stack("nonmatch_b"),
                     nonmatch_valid=stack("nonmatch_valid", torch.bool))


class PairSampler:
    """Draws pairs of different cameras at one time step from chosen episodes, with their labels."""

    no_matches = ("no correspondences in the validation episodes: no object seen above the table by two cameras "
                  "(check the depth images and camera parameters)")

    def __init__(self, store: EpisodeStore, episodes: np.ndarray, cfg: DescriptorLossConfig):
        self.cams = store.attrs["cameras"]
        names = [c["name"] for c in self.cams]
        if len(names) < 2:
            raise DatasetError(f"{store.path}: descriptor training needs two or more cameras, it has {names}")
        missing = [n for n in names if f"depth/{n}" not in store.specs]
        if missing:
            raise DatasetError(f"{store.path}: descriptor training needs depth images; none for cameras {missing}")
        self.steps = _episode_steps(store, episodes)
        self.rgb = np.stack([store.array(f"rgb/{n}")[self.steps] for n in names])      # [C,T,h,w,3]
        self.depth = np.stack([store.array(f"depth/{n}")[self.steps] for n in names])  # [C,T,h,w]
        self.robot = store.array("robot")[self.steps, :2]
        self.cfg = cfg

    def sample(self, n: int, rng: np.random.Generator) -> PairBatch:
        """n random (time step, ordered camera pair) draws with labels."""
        steps = rng.integers(0, len(self.steps), size=n)
        cams = np.stack([rng.choice(len(self.cams), size=2, replace=False) for _ in range(n)])
        return self.batch(steps, cams[:, 0], cams[:, 1], rng)

    def validation_batch(self, n: int, rng: np.random.Generator) -> PairBatch:
        """n pairs with every camera first in turn, each with another camera."""
        steps = rng.integers(0, len(self.steps), size=n)
        cam_a = np.arange(n) % len(self.cams)
        cam_b = (cam_a + 1 + rng.integers(0, len(self.cams) - 1, size=n)) % len(self.cams)
        return self.batch(steps, cam_a, cam_b, rng)

    def batch(self, steps: np.ndarray, cam_a: np.ndarray, cam_b: np.ndarray, rng: np.random.Generator) -> PairBatch:
        labels = [sample_training_pairs(self.depth[a, t], self.cams[a], self.depth[b, t], self.cams[b], rng,
                                        self.cfg.n_matches, self.cfg.n_nonmatches, pusher_a=self.robot[t],
                                        pusher_b=self.robot[t], tolerance=self.cfg.depth_tolerance)
                  for t, a, b in zip(steps, cam_a, cam_b, strict=False)]
        return _pair_batch(labels, to_float_images(self.rgb[cam_a, steps]), to_float_images(self.rgb[cam_b, steps]),
                           torch.from_numpy(self.depth[cam_b, steps].astype(np.float32)))


class WarpPairSampler:
    """Draws one camera's frames from chosen episodes and pairs each with a random warp of itself
    (homography and crop, then independent colour jitter of both images), labelled by the known
    warp (`sample_warp_pairs`): no depth, no camera parameters. The depth of PairBatch is a unit
    depth everywhere, so eq. 13 is identically zero."""

    no_matches = "no correspondences in the validation frames: every sampled warp moved the image out of view"

    def __init__(self, store: EpisodeStore, episodes: np.ndarray, cfg: DescriptorLossConfig,
                 warp: WarpConfig | None = None, camera: str | None = None, foreground: bool = True):
        names = store.camera_names
        self.camera = camera or names[0]
        if self.camera not in names:
            raise ConfigError(f"{store.path}: no camera {self.camera!r}; it has {', '.join(names)}")
        self.steps = _episode_steps(store, episodes)
        self.rgb = store.array(f"rgb/{self.camera}")[self.steps]  # [T,h,w,3]
        self.masks = colour_foreground_mask(self.rgb) if foreground else None  # [T,h,w]
        self.cfg, self.warp = cfg, warp or WarpConfig()

    def sample(self, n: int, rng: np.random.Generator) -> PairBatch:
        """n random frames, each with a random warp, with labels."""
        return self.batch(rng.integers(0, len(self.steps), size=n), rng)

    def validation_batch(self, n: int, rng: np.random.Generator) -> PairBatch:
        return self.sample(n, rng)

    def batch(self, steps: np.ndarray, rng: np.random.Generator) -> PairBatch:
        h, w = self.rgb.shape[1:3]
        homographies = np.stack([sample_homography(rng, h, w, self.warp) for _ in steps])  # [B,3,3]
        labels = [sample_warp_pairs(H, (h, w), rng, self.cfg.n_matches, self.cfg.n_nonmatches,
                                    None if self.masks is None else self.masks[t])
                  for H, t in zip(homographies, steps, strict=False)]
        images = to_float_images(self.rgb[steps])
        warped, _ = warp_image(images, torch.from_numpy(homographies))
        rgb_a = jitter_colours(images, **sample_jitter(rng, len(steps), self.warp))
        rgb_b = jitter_colours(warped, **sample_jitter(rng, len(steps), self.warp))
        batch = _pair_batch(labels, rgb_a, rgb_b, torch.ones(len(steps), h, w))
        batch.match_depth_b = torch.ones_like(batch.match_depth_b)
        return batch


# ---- logging -------------------------------------------------------------------------------------
def descriptor_rgb(desc: Tensor) -> Tensor:
    """A descriptor image [D,h,w] as RGB [3,h,w] in [0,1]: first three channels, each min-max scaled."""
    d = desc[:3] if desc.shape[0] >= 3 else torch.cat([desc, desc[:1].expand(3 - desc.shape[0], -1, -1)])
    lo, hi = d.amin(dim=(1, 2), keepdim=True), d.amax(dim=(1, 2), keepdim=True)
    return (d - lo) / (hi - lo).clamp_min(1e-8)


def heatmap_overlay(rgb: Tensor, heatmap: Tensor, target: Tensor) -> Tensor:
    """rgb [3,h,w] darkened, heatmap [h,w] in red, the labelled match (row, col) [2] in green."""
    img = 0.4 * rgb.clone()
    img[0] = img[0] + 0.6 * heatmap / heatmap.max().clamp_min(1e-8)
    r, c = (int(round(v)) for v in target.tolist())
    if 0 <= r < img.shape[1] and 0 <= c < img.shape[2]:
        img[:, r, c] = torch.tensor([0.0, 1.0, 0.0])
    return img.clamp(0, 1)


class _Validator:
    """A fixed validation set of labelled pairs, evaluated in chunks: loss and match pixel errors."""

    def __init__(self, sampler: PairSampler | WarpPairSampler, cfg: DescriptorLossConfig, seed: int,
                 chunk: int = 16):
        self.batch = sampler.validation_batch(cfg.val_pairs, np.random.default_rng([seed, 1]))
        if not self.batch.match_valid.any():
            raise DatasetError(sampler.no_matches)
        self.cfg, self.chunk = cfg, chunk

    @torch.no_grad()
    def __call__(self, net: nn.Module) -> tuple[dict[str, float], tuple[Tensor, Tensor]]:
        device = next(net.parameters()).device
        errors, losses, first = [], [], None
        for start in range(0, self.cfg.val_pairs, self.chunk):
            part = PairBatch(**{f.name: getattr(self.batch, f.name)[start:start + self.chunk]
                                for f in fields(self.batch)}).to(device)
            desc_a, desc_b = describe_pairs(net, part)
            if first is None:
                first = (desc_a[0].cpu(), desc_b[0].cpu())
            errors.append(match_pixel_errors(desc_a, desc_b, part, self.cfg.eta).cpu())
            losses.append(pair_losses(desc_a, desc_b, part, self.cfg)["total"].item())
        err = torch.cat(errors)
        metrics = {"val_loss": float(np.mean(losses)), "val_median_px": float(err.median()),
                   "val_mean_px": float(err.mean()), "val_within_2px": float((err < 2).float().mean()),
                   "val_matches": len(err)}
        return metrics, first

    def log_images(self, log: Logger, desc: tuple[Tensor, Tensor], step: int, eta: float) -> None:
        b = self.batch
        hwc = lambda x: x.permute(1, 2, 0).numpy()  # noqa: E731
        log.image("val/rgb_a", hwc(b.rgb_a[0]), step)
        log.image("val/descriptors_a", hwc(descriptor_rgb(desc[0])), step)
        log.image("val/descriptors_b", hwc(descriptor_rgb(desc[1])), step)
        if b.match_valid[0, 0]:
            logits = correspondence_logits(desc[0][None], desc[1][None], b.match_a[:1, :1], eta)
            log.image("val/heatmap_b", hwc(heatmap_overlay(b.rgb_b[0], logits.exp()[0, 0], b.match_b[0, 0])), step)


# ---- training ------------------------------------------------------------------------------------
class DescriptorRecipe:
    """The trainer's recipe: two-view pairs with labels from depth and cameras, eq. 14 (or the
    contrastive loss); selected on the held-out median match error in pixels. The losses run in
    fp32 (the heatmaps of eq. 7 exponentiate descriptor distances); only the network autocasts.
    With `warp`: pairs of one camera's frame (`camera`, default the first) and a synthetic warp of
    it (`WarpPairSampler`) instead, no depth; `foreground` draws their matches on the colour
    foreground."""

    kind = KIND
    select = "val_median_px"

    def __init__(self, dataset_path: str | Path, net: DescriptorNetConfig, loss: DescriptorLossConfig, seed: int = 0,
                 warp: WarpConfig | None = None, camera: str | None = None, foreground: bool = True):
        net.validate()
        loss.validate()
        self.net_config, self.cfg, self.warp, self.foreground = net, loss, warp, foreground
        store = EpisodeStore.open(dataset_path)
        self.fingerprint = store.fingerprint()
        train_eps, val_eps = split_store(store, loss.val_fraction)  # the one rule (vismpc.data.windows)
        if not len(val_eps):
            raise DatasetError(f"descriptor training needs at least 2 episodes (one held out), the dataset has "
                               f"{store.n_episodes}" + ("" if original_episodes(store) is None else
                                                        f" ({original_episodes(store)} of them its original's)"))
        if warp is None:
            self.train_data, val = PairSampler(store, train_eps, loss), PairSampler(store, val_eps, loss)
        else:
            self.train_data, val = (WarpPairSampler(store, eps, loss, warp, camera, foreground)
                                    for eps in (train_eps, val_eps))
        self.validator = _Validator(val, loss, seed)

    def build(self) -> DescriptorNet:
        return DescriptorNet(self.net_config)

    def steps_per_epoch(self, batch_size: int) -> int:
        return max(1, len(self.train_data.steps) // batch_size)

    def batch(self, ctx: StepContext) -> PairBatch:
        batch = self.train_data.sample(ctx.batch_size, ctx.rng)
        if ctx.world > 1:
            batch = PairBatch(**{f.name: ctx.shard(getattr(batch, f.name)) for f in fields(batch)})
        return batch.to(ctx.device)

    def loss(self, model: DescriptorNet, batch: PairBatch, ctx: StepContext) -> tuple[Tensor, dict]:
        desc_a, desc_b = describe_pairs(model, batch)
        with torch.autocast(device_type=desc_a.device.type, enabled=False):
            losses = pair_losses(desc_a.float(), desc_b.float(), batch, self.cfg)
        return losses["total"], {k: float(v.detach()) for k, v in losses.items() if k != "total"}

    def evaluate(self, model: DescriptorNet, log: Logger, step: int) -> dict:
        metrics, desc = self.validator(model)
        self.validator.log_images(log, desc, step, self.cfg.eta)
        return metrics

    def checkpoint_config(self) -> dict:
        if self.warp is None:
            return {"net": to_dict(self.net_config), "loss": to_dict(self.cfg)}
        return {"net": to_dict(self.net_config), "loss": to_dict(self.cfg), "warp": to_dict(self.warp),
                "camera": self.train_data.camera, "foreground": self.foreground}


def build_descriptor_net(config: dict) -> DescriptorNet:
    """The network described by a checkpoint's config.json ({"net": ..., "loss": ...})."""
    return DescriptorNet(from_dict(DescriptorNetConfig, config.get("net", {}), "descriptors config.json net"))


def load_descriptor_net(path: str | Path, device: str | torch.device = "cpu") -> tuple[DescriptorNet, dict]:
    """(network in eval mode, config dict {"net": ..., "loss": ...}) of a descriptors checkpoint;
    `config["loss"]["eta"]` is the heatmap temperature its keypoints are localised with, and a
    warp-trained one (descriptors2d) also names its `camera`."""
    net, config, _ = load_module(path, build_descriptor_net, kind=KIND, device=resolve_device(str(device)))
    from_dict(DescriptorLossConfig, config.get("loss", {}), f"{path}/config.json loss")  # eta etc. typed too
    return net.eval(), config


def train_descriptors(dataset_path: str | Path, out_dir: str | Path,
                      training: DescriptorTraining | WarpDescriptorTraining | None = None,
                      progress: bool = True, overwrite: bool = False) -> TrainResult:
    """Trains a descriptor network through the shared trainer on two-view pairs of a dataset, or,
    for a `WarpDescriptorTraining`, on synthetic warps of one camera's frames; the checkpoint
    (kind 'descriptors') holds the best-on-validation weights."""
    training = training or DescriptorTraining()
    if isinstance(training, WarpDescriptorTraining):
        recipe = DescriptorRecipe(dataset_path, training.net, training.loss, training.train.seed, training.warp,
                                  training.camera, training.foreground)
    else:
        recipe = DescriptorRecipe(dataset_path, training.net, training.loss, training.train.seed)
    return train(recipe, out_dir, training.train, progress=progress, overwrite=overwrite)
