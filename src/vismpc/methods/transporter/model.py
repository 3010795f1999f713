"""The Transporter keypoint autoencoder (Kulkarni et al. 2019, the keypoint paper's baseline [15],
its Appendix "Transporter"): unsupervised image-plane keypoints from frame pairs.

For a source frame x_s and a target frame x_t of one episode:
    Φ(x)   feature maps `[B,C,h,w]` (a stride-4 convolutional encoder)
    Ψ(x)   K heatmaps -> spatial softmax -> keypoints μ_k (row, col) -> Gaussian maps G_k `[B,K,h,w]`
    transport  Φ̂ = (1 - H_s)(1 - H_t) Φ(x_s) + H_t Φ(x_t),  H = min(1, Σ_k G_k)
    decoder    x̂_t = D(Φ̂), loss = ||x̂_t - x_t||²
so the keypoints must land on what moved between the frames. `keypoints(images)` returns μ in
normalised image coordinates (row, col in [0, 1], as vismpc's image keypoints); the keypoint
methods freeze the trained network and lift μ to 3-D with depth and the camera (Transporter 3D)
or use it as is (Transporter 2D).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vismpc.checkpoint import load_model
from vismpc.config import Presets, to_dict
from vismpc.errors import ConfigError
from vismpc.ops import pixel_grid, spatial_expectation
from vismpc.train import Logger, StepContext, TrainConfig, TrainResult, train


@dataclass(frozen=True)
class TransporterConfig:
    """Network and data settings (the paper's baseline: K = 6 keypoints)."""

    camera: str = "top"
    height: int = 0                       # image size; 0: the dataset camera's
    width: int = 0
    keypoints: int = 6
    channels: tuple[int, int, int] = (32, 64, 128)
    sigma: float = 0.1                    # Gaussian std of a keypoint map, as a fraction of the feature map's size
    max_gap: int = 10                     # frames between source and target
    val_fraction: float = 0.1
    eval_pairs: int = 64

    def __post_init__(self) -> None:
        if self.keypoints < 1 or len(self.channels) != 3 or min(self.channels) < 1:
            raise ConfigError(f"transporter needs keypoints >= 1 and three positive widths, got {self.keypoints}, "
                              f"{self.channels}")
        if self.sigma <= 0 or self.max_gap < 1:
            raise ConfigError("transporter needs sigma > 0 and max_gap >= 1")
        if (self.height > 0) != (self.width > 0) or self.height % 4 or self.width % 4:
            raise ConfigError(f"transporter images: both sides multiples of 4 (or 0 for the dataset's), got "
                              f"{self.height}x{self.width}")


@dataclass(frozen=True)
class TransporterTraining:
    """What `vismpc train transporter` runs."""

    model: TransporterConfig = field(default_factory=TransporterConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(steps=6000, batch_size=16, lr=1e-3,
                                                                   eval_every=500, precision="auto"))


PRESETS = Presets(TransporterTraining(), {
    "small": {"model.channels": (8, 16, 16), "train.steps": 300, "train.eval_every": 100, "train.threads": 1},
    "cpu": {"model.channels": (16, 32, 64), "train.steps": 3000, "train.threads": 1},
})


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.BatchNorm2d(cout), nn.ReLU())


def _encoder(channels: tuple[int, int, int], cout: int | None = None) -> nn.Sequential:
    a, b, c = channels
    layers = [_block(3, a), _block(a, a), _block(a, b, 2), _block(b, b), _block(b, c, 2)]
    return nn.Sequential(*layers, *([nn.Conv2d(c, cout, 1)] if cout else []))


def gaussian_maps(points: Tensor, h: int, w: int, sigma: float) -> Tensor:
    """Gaussian maps `[B,K,h,w]` (peak 1) at (row, col) `points [B,K,2]` in feature-map pixels;
    `sigma` as a fraction of the map's size."""
    grid = pixel_grid(h, w, points.device, points.dtype)  # [h,w,2]
    s = sigma * max(h, w)
    d2 = ((grid[None, None] - points[:, :, None, None]) ** 2).sum(-1)
    return torch.exp(-d2 / (2 * s * s))


class Transporter(nn.Module):
    """`forward(source, target [B,3,H,W]) -> reconstruction of target`; `keypoints(images) -> [B,K,2]`."""

    def __init__(self, config: TransporterConfig):
        super().__init__()
        self.config = config
        c = config.channels
        self.features = _encoder(c)
        self.keypointer = _encoder(c, config.keypoints)
        up = lambda: nn.Upsample(scale_factor=2, mode="bilinear")
        self.decoder = nn.Sequential(_block(c[2], c[1]), up(), _block(c[1], c[1]), _block(c[1], c[0]), up(),
                                     _block(c[0], c[0]), nn.Conv2d(c[0], 3, 3, 1, 1))

    def keypoint_maps(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """Keypoints `[B,K,2]` in feature-map pixels and their Gaussian maps `[B,K,h,w]`."""
        logits = self.keypointer(images)
        b, k, h, w = logits.shape
        prob = torch.softmax(logits.float().flatten(2), -1).reshape(b, k, h, w)
        points = spatial_expectation(prob)
        return points, gaussian_maps(points, h, w, self.config.sigma)

    def image_distribution(self, images: Tensor) -> Tensor:
        """Each keypoint's spatial softmax spread over the image pixels, `[B,K,H,W]` (sums to one):
        feature pixel p's mass shared evenly by the stride x stride image pixels it covers, so its
        spatial expectation (eq. 10 of the keypoint paper) is the keypoint at image resolution and
        its expected depth (eq. 11) lifts it to 3-D (Transporter 3D)."""
        logits = self.keypointer(images)
        b, k, h, w = logits.shape
        (H, W) = images.shape[-2:]
        prob = torch.softmax(logits.float().flatten(2), -1).reshape(b, k, h, w)
        return F.interpolate(prob, size=(H, W), mode="nearest") * (h * w / (H * W))

    def keypoints(self, images: Tensor) -> Tensor:
        """Keypoints `[B,K,2]` (row, col) normalised to [0, 1] over the image (0: the first pixel's
        centre, 1: the last's); feature pixel p covers image pixels around (p + 0.5) * stride - 0.5."""
        pixels = spatial_expectation(self.image_distribution(images))
        H, W = images.shape[-2:]
        return pixels / torch.tensor([max(H - 1, 1), max(W - 1, 1)], dtype=pixels.dtype, device=pixels.device)

    def forward(self, source: Tensor, target: Tensor) -> Tensor:
        fs, ft = self.features(source), self.features(target)
        _, gs = self.keypoint_maps(source)
        _, gt = self.keypoint_maps(target)
        hs, ht = gs.sum(1, keepdim=True).clamp_max(1), gt.sum(1, keepdim=True).clamp_max(1)
        transported = (1 - hs) * (1 - ht) * fs + ht * ft
        return self.decoder(transported)


def transporter_loss(model: Transporter, source: Tensor, target: Tensor) -> Tensor:
    """Mean squared reconstruction error of the target frame."""
    return F.mse_loss(model(source, target).float(), target.float())


class TransporterRecipe:
    """The trainer's recipe: frame pairs up to `max_gap` apart; selected on held-out reconstruction."""

    kind = "transporter"
    select = "val_loss"

    def __init__(self, dataset_path: str | Path, config: TransporterConfig, seed: int = 0):
        from vismpc.data.frame_pairs import FramePairs

        self.dataset, self.seed = str(dataset_path), seed
        self.data = FramePairs(dataset_path, config.camera, (config.height, config.width), config.val_fraction)
        h, w = self.data.size
        if h % 4 or w % 4:
            raise ConfigError(f"transporter images must have sides that are multiples of 4, the dataset's are {h}x{w}")
        self.config = TransporterConfig(**{**to_dict(config), "height": h, "width": w})
        self.fingerprint = self.data.fingerprint
        self.val_pairs = self.data.pairs(np.random.default_rng(seed), config.eval_pairs, config.max_gap, True)

    def build(self) -> Transporter:
        return Transporter(self.config)

    def steps_per_epoch(self, batch_size: int) -> int:
        return max(1, len(self.data.images) // batch_size)

    def batch(self, ctx: StepContext) -> tuple[Tensor, Tensor]:
        return self.data.batch(ctx.shard(self.data.pairs(ctx.rng, ctx.batch_size, self.config.max_gap)), ctx.device)

    def loss(self, model: Transporter, batch, ctx: StepContext) -> tuple[Tensor, dict]:
        loss = transporter_loss(model, *batch)
        return loss, {"reconstruction": loss.item()}

    @torch.no_grad()
    def evaluate(self, model: Transporter, log: Logger, step: int) -> dict:
        device = next(model.parameters()).device
        was = model.training
        model.eval()
        losses = [float(transporter_loss(model, *self.data.batch(part, device))) * len(part)
                  for part in np.array_split(self.val_pairs, max(1, len(self.val_pairs) // 32))]
        model.train(was)
        metrics = {"val_loss": sum(losses) / len(self.val_pairs)}
        log.scalars("val", metrics, step)
        return metrics

    def checkpoint_config(self) -> dict:
        return {"model": to_dict(self.config), "dataset": self.dataset}


def train_transporter(dataset_path: str | Path, out_dir: str | Path, training: TransporterTraining | None = None,
                      progress: bool = True, overwrite: bool = False) -> TrainResult:
    """Trains the Transporter through the shared trainer into the checkpoint folder `out_dir`."""
    training = training or TransporterTraining()
    recipe = TransporterRecipe(dataset_path, training.model, training.train.seed)
    return train(recipe, out_dir, training.train, progress=progress, overwrite=overwrite)


def load_transporter(path: str | Path, device: str | torch.device = "cpu") -> Transporter:
    """A trained Transporter in eval mode."""
    return load_model(path, Transporter, TransporterConfig, "transporter", device)
