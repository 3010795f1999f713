"""The Autoencoder baseline of Keypoints into the Future (Appendix 9.3, Tables 2-3): a
convolutional autoencoder trained jointly with the keypoint methods' dynamics MLP on its latent.

    encoder  6 convolutions, kernels [3,4,3,4,4,4], strides [1,2,1,2,2,2], filters
             [64,64,64,128,256,256], leaky ReLU between them (the paper's appendix; ReLU-like),
             flattened, then a dense layer -> z_object `[64]`
    decoder  a dense layer, then 4 transposed convolutions (kernel 4, stride 2) up to the image
             (PlaNet's decoder, the paper's [11])
    state    z = (z_object, pusher x-y) `[66]`, simulated by the same `KeypointDynamics` MLP as the
             keypoint methods, with dims 1 (z_object as 64 one-dimensional "keypoints")
    loss     eq. 1 (`multi_step_loss`, errors in units of the dynamics' one-step std per latent
             dimension) + the squared L2 reconstruction error of every frame; the encoder, decoder
             and dynamics train together ({θ_dyn, θ_autoencoder}, Table 3)

Frames are resized to 64x64 (the paper's) before the encoder. Planning uses the keypoint world
model (`KeypointWorldModel`) with this latent as its state and its latent L2 cost to the goal
image's latent (§9.2). Shapes: `B` windows, `T` = l+1+H frames, `L` latent size, `A` action size.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from vismpc.checkpoint import load_module
from vismpc.config import Presets, from_dict, to_dict
from vismpc.data.store import EpisodeStore
from vismpc.data.windows import resize_images, split_store, window_index, window_starts
from vismpc.errors import ConfigError, DatasetError
from vismpc.methods.keypoints.dynamics import (
    ACTION_DIM,
    PUSHER_DIM,
    DynamicsConfig,
    IdentityKeypoints,
    KeypointDynamics,
    make_latent,
    multi_step_loss,
)
from vismpc.methods.keypoints.viz import LatentOverlay
from vismpc.metrics import ridge_r2
from vismpc.ops import to_float_images
from vismpc.train import Logger, StepContext, TrainConfig, TrainResult, local_device, train
from vismpc.viz import upscale

KIND = "autoencoder"
KERNELS = (3, 4, 3, 4, 4, 4)
STRIDES = (1, 2, 1, 2, 2, 2)  # four halvings: the encoder's last map and the decoder's first are (h/16, w/16)


@dataclass(frozen=True)
class AutoencoderConfig:
    """Network, objective and data settings; defaults are the paper's (64x64 frames, latent 64)."""

    camera: str = ""                          # "": the dataset's first camera
    height: int = 64
    width: int = 64
    latent: int = 64
    filters: tuple[int, int, int, int, int, int] = (64, 64, 64, 128, 256, 256)
    dynamics: DynamicsConfig = field(default_factory=lambda: DynamicsConfig(augment=False))
    reconstruction_weight: float = 1.0
    dynamics_weight: float = 1.0
    eval_windows: int = 256                   # held-out windows of each evaluation
    # "kaiming": He-normal weights for leaky ReLU (a=0.2), zero biases, in the encoder and decoder.
    # torch's default ("torch": kaiming-uniform, a=sqrt(5)) shrinks the signal through the six
    # convolutions until every top-down frame encodes to nearly one code (spread 1% of its norm),
    # and the decoder settles on the mean image (benchmarks/diagnose/autoencoder_diagnosis.py)
    init: str = "kaiming"

    def __post_init__(self) -> None:
        if self.height < 16 or self.width < 16 or self.height % 16 or self.width % 16:
            raise ConfigError(f"autoencoder images: both sides multiples of 16 (four stride-2 layers), got "
                              f"{self.height}x{self.width}")
        if self.latent < 1 or len(self.filters) != 6 or min(self.filters) < 1:
            raise ConfigError(f"autoencoder needs latent >= 1 and six positive filter counts, got {self.latent}, "
                              f"{self.filters}")
        if self.dynamics.augment or self.dynamics.relative:
            raise ConfigError("autoencoder: set model.dynamics.augment=false and model.dynamics.relative=false "
                              "(SE(2) augmentation and pusher-relative inputs need world keypoints)")
        if self.reconstruction_weight < 0 or self.dynamics_weight < 0 or self.eval_windows < 1:
            raise ConfigError("autoencoder needs non-negative loss weights and eval_windows >= 1")
        if self.init not in ("kaiming", "torch"):
            raise ConfigError(f"autoencoder init: 'kaiming' or 'torch', got {self.init!r}")


@dataclass(frozen=True)
class AutoencoderTraining:
    """What `vismpc train autoencoder` runs (the paper's dynamics budget: Adam at 1e-4, 1000 epochs)."""

    model: AutoencoderConfig = field(default_factory=AutoencoderConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(epochs=1000, batch_size=32, lr=1e-4))


PRESETS = Presets(AutoencoderTraining(), {
    "paper": {},
    # narrower filters and a step budget for a CPU core: every window encodes and decodes its 12
    # frames; 1.6 s a step (batch 8) on one busy core of this 2-core machine (the paper's widths: ~60 s)
    "cpu": {"model.filters": (16, 16, 16, 32, 64, 64), "train.epochs": 0, "train.steps": 1500,
            "train.batch_size": 8, "train.lr": 1e-3, "train.schedule": "cosine", "train.eval_every": 250,
            "train.threads": 1},
})


class ConvEncoder(nn.Module):
    """`[M,3,h,w]` -> z_object `[M,L]`: the six convolutions (leaky ReLU after each), then a dense layer."""

    def __init__(self, config: AutoencoderConfig) -> None:
        super().__init__()
        layers, cin = [], 3
        for cout, k, s in zip(config.filters, KERNELS, STRIDES, strict=True):
            layers += [nn.Conv2d(cin, cout, k, s, 1), nn.LeakyReLU(0.2)]
            cin = cout
        self.convs = nn.Sequential(*layers)
        self.dense = nn.Linear(cin * (config.height // 16) * (config.width // 16), config.latent)

    def forward(self, images: Tensor) -> Tensor:
        return self.dense(self.convs(images).flatten(1))


class ConvDecoder(nn.Module):
    """z_object `[M,L]` -> images `[M,3,h,w]`: a dense layer to `[C,h/16,w/16]`, then four transposed
    convolutions (kernel 4, stride 2) with the encoder's widths in reverse."""

    def __init__(self, config: AutoencoderConfig) -> None:
        super().__init__()
        f = config.filters
        widths = (f[5], f[3], f[1], f[0])
        self.start = (widths[0], config.height // 16, config.width // 16)
        self.dense = nn.Linear(config.latent, widths[0] * self.start[1] * self.start[2])
        layers: list[nn.Module] = []
        for cin, cout in zip(widths, (*widths[1:], 3), strict=True):
            layers += [nn.LeakyReLU(0.2), nn.ConvTranspose2d(cin, cout, 4, 2, 1)]
        self.deconvs = nn.Sequential(*layers)

    def forward(self, latent: Tensor) -> Tensor:
        return self.deconvs(self.dense(latent).unflatten(-1, self.start))


class Autoencoder(nn.Module):
    """The encoder, decoder and the latent dynamics (`KeypointDynamics`, dims 1) in one module, so
    one checkpoint holds all three (keys `encoder.*`, `decoder.*`, `dynamics.*`)."""

    def __init__(self, config: AutoencoderConfig, action_dim: int = ACTION_DIM) -> None:
        super().__init__()
        self.config = config
        self.encoder, self.decoder = ConvEncoder(config), ConvDecoder(config)
        if config.init == "kaiming":
            for layer in [*self.encoder.modules(), *self.decoder.modules()]:
                if isinstance(layer, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
                    nn.init.kaiming_normal_(layer.weight, a=0.2, nonlinearity="leaky_relu")
                    nn.init.zeros_(layer.bias)
        d = config.dynamics
        self.dynamics = KeypointDynamics(config.latent, d.hidden, d.history, action_dim, relative=False, dims=1)

    def encode(self, images: Tensor) -> Tensor:
        """z_object `[...,L]` of float images `[...,3,h,w]` in [0, 1]."""
        return self.encoder(images.flatten(0, -4)).unflatten(0, images.shape[:-3])

    def latents(self, images: Tensor, pusher: Tensor) -> Tensor:
        """The dynamics' state z `[...,L+2]` of images `[...,3,h,w]` and pusher x-y `[...,2]`."""
        return make_latent(self.encode(images)[..., None], pusher)


def autoencoder_loss(model: Autoencoder, images: Tensor, pusher: Tensor, actions: Tensor
                     ) -> tuple[Tensor, Tensor, Tensor]:
    """(total, eq. 1, reconstruction) of windows: images `[B,T,3,h,w]`, pusher `[B,T,2]`, actions
    `[B,T,A]`. Eq. 1 rolls the dynamics out from the first l+1 latents on a_{t..t+H-1}, errors in
    units of the dynamics' one-step std (`delta_std`, per latent dimension, fixed at build); the
    reconstruction is ||x̂ - x||² summed over a frame's pixels, mean over the B*T frames."""
    cfg = model.config
    flat = images.flatten(0, 1)
    code = model.encoder(flat)
    recon = (model.decoder(code).float() - flat.float()).pow(2).sum((1, 2, 3)).mean()
    z = make_latent(code.unflatten(0, images.shape[:2])[..., None], pusher)
    eq1 = multi_step_loss(model.dynamics, z, actions[:, model.dynamics.history:-1], model.dynamics.delta_std)
    return cfg.dynamics_weight * eq1 + cfg.reconstruction_weight * recon, eq1, recon


class AutoencoderRecipe:
    """The trainer's recipe: windows of l+1+H frames of one camera (resized once), train/held-out
    split by episode by the one rule (`vismpc.data.windows.split_store`, `DynamicsConfig.val_fraction`);
    the joint loss of `autoencoder_loss`; selected on the held-out joint loss. Where the dataset has
    ground truth (`object_pose`, vismpc's scenes), each evaluation also reports linear probes of the
    first object's x, y and yaw (cos, sin) from z_object on the held-out frames (`ridge_r2`: fit on
    the even held-out episodes, scored on the odd ones): what the latent carries of the object,
    measured only, never trained on."""

    kind = KIND
    select = "val_loss"

    def __init__(self, dataset_path: str | Path, config: AutoencoderConfig, seed: int = 0,
                 device: str | torch.device = "cpu") -> None:
        store = EpisodeStore.open(dataset_path)
        camera = config.camera or store.camera_names[0]
        if camera not in store.camera_names:
            raise DatasetError(f"{dataset_path}: no camera {camera!r} (has {', '.join(store.camera_names)})")
        self.config, self.seed, self.dataset = replace(config, camera=camera), seed, str(dataset_path)
        self.fingerprint = store.fingerprint()
        dev = torch.device(device)
        self.images = resize_images(torch.from_numpy(np.asarray(store.array(f"rgb/{camera}"))), config.height,
                                    config.width).to(dev)  # uint8 [N,3,h,w]
        self.pusher = torch.as_tensor(np.asarray(store.array("robot"))[:, :PUSHER_DIM], dtype=torch.float32,
                                      device=dev)
        self.actions = torch.as_tensor(np.asarray(store.array("action")), dtype=torch.float32, device=dev)
        if not (torch.isfinite(self.pusher).all() and torch.isfinite(self.actions).all()):
            raise DatasetError(f"{dataset_path}: robot positions and actions must be finite")
        ends = np.asarray(store.episode_ends, dtype=np.int64)
        d = config.dynamics
        self.length = d.history + d.horizon + 1
        train_ep, val_ep = split_store(store, d.val_fraction)
        self.train_starts = window_starts(ends, self.length, train_ep)
        if len(self.train_starts) == 0:
            raise DatasetError(f"{dataset_path}: no training window of {self.length} frames (history {d.history} + "
                               f"horizon {d.horizon} + 1) fits in the episodes; shorten the horizon")
        val = window_starts(ends, self.length, val_ep)
        val = val if len(val) else self.train_starts  # no held-out episodes: select on the training windows
        keep = np.unique(np.linspace(0, len(val) - 1, min(config.eval_windows, len(val))).round().astype(np.int64))
        self.val_starts = val[keep]
        self.probe = self._probe_frames(store, ends, val_ep)

    @staticmethod
    def _probe_frames(store: EpisodeStore, ends: np.ndarray, val_ep) -> tuple | None:
        """(frame indices `[M]`, whether each is a test frame `[M]`, targets {name: `[M,D]`}) of every frame
        of the held-out episodes, or None without ground truth or with fewer than two held-out episodes."""
        from vismpc.envs.tasks import quat_yaw

        episodes = np.sort(np.asarray(val_ep, dtype=np.int64))
        if "object_pose" not in store.specs or len(episodes) < 2:
            return None
        starts = np.r_[0, ends[:-1]]
        frames = np.concatenate([np.arange(starts[e], ends[e]) for e in episodes])
        test = np.concatenate([np.full(ends[e] - starts[e], k % 2 == 1) for k, e in enumerate(episodes)])
        pose = np.asarray(store.array("object_pose"))[frames, 0].astype(np.float64)  # [M,7]
        yaw = quat_yaw(pose[:, 3:7])
        return frames, test, {"x": pose[:, :1], "y": pose[:, 1:2], "yaw": np.c_[np.cos(yaw), np.sin(yaw)]}

    def windows(self, starts: np.ndarray, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
        """Float images `[B,T,3,h,w]`, pusher `[B,T,2]` and actions `[B,T,A]` of windows starting at `starts [B]`."""
        idx = window_index(starts, self.length, self.images.device)
        images = to_float_images(self.images[idx], device, channels_last=False)
        return images, self.pusher[idx].to(device), self.actions[idx].to(device)

    def build(self) -> Autoencoder:
        """The model, its dynamics' normalisation fit on the initial encoder's latents of up to 256
        training windows (as the keypoint dynamics fit theirs on the keypoints)."""
        model = Autoencoder(self.config, self.actions.shape[1])
        rng = np.random.default_rng(self.seed)
        sample = rng.choice(self.train_starts, size=min(256, len(self.train_starts)), replace=False)
        with torch.no_grad():
            images, pusher, actions = self.windows(sample, torch.device("cpu"))
            model.dynamics.fit_normalization(model.latents(images, pusher), actions[:, :-1])
        return model

    def steps_per_epoch(self, batch_size: int) -> int:
        return -(-len(self.train_starts) // batch_size)

    def batch(self, ctx: StepContext) -> tuple[Tensor, Tensor, Tensor]:
        return self.windows(ctx.shard(self.train_starts[ctx.epoch_batch(len(self.train_starts))]), ctx.device)

    def loss(self, model: Autoencoder, batch, ctx: StepContext) -> tuple[Tensor, dict]:
        total, eq1, recon = autoencoder_loss(model, *batch)
        return total, {"eq1": float(eq1.detach()), "reconstruction": float(recon.detach())}

    @torch.no_grad()
    def evaluate(self, model: Autoencoder, log: Logger, step: int) -> dict:
        """Held-out joint loss and its two parts (the trainer logs them)."""
        device = next(model.parameters()).device
        sums = np.zeros(3)
        for part in np.array_split(self.val_starts, max(1, len(self.val_starts) // 32)):
            sums += len(part) * np.array([float(x) for x in autoencoder_loss(model, *self.windows(part, device))])
        total, eq1, recon = sums / len(self.val_starts)
        out = {"val_loss": float(total), "val_eq1": float(eq1), "val_reconstruction": float(recon)}
        if self.probe is not None:
            frames, test, targets = self.probe
            idx = torch.as_tensor(frames, device=self.images.device)
            z = torch.cat([model.encode(to_float_images(self.images[part], device, channels_last=False)).float().cpu()
                           for part in idx.split(256)]).numpy()  # [M,L]
            for name, t in targets.items():
                out[f"val_probe_{name}_r2"] = float(ridge_r2(z[~test], t[~test], z[test], t[test]).mean())
        return out

    def checkpoint_config(self) -> dict:
        return {"model": to_dict(self.config), "action_dim": int(self.actions.shape[1]), "dataset": self.dataset}


def train_autoencoder(dataset_path: str | Path, out_dir: str | Path, training: AutoencoderTraining | None = None,
                      progress: bool = True, overwrite: bool = False) -> TrainResult:
    """Trains the autoencoder and its dynamics jointly through the shared trainer into the checkpoint
    folder `out_dir` (kind 'autoencoder')."""
    training = training or AutoencoderTraining()
    recipe = AutoencoderRecipe(dataset_path, training.model, training.train.seed, local_device(training.train.device))
    return train(recipe, out_dir, training.train, progress=progress, overwrite=overwrite)


def _build(cfg: dict) -> Autoencoder:
    try:
        return Autoencoder(from_dict(AutoencoderConfig, cfg["model"], "autoencoder config.json model"),
                           int(cfg["action_dim"]))
    except KeyError as exc:
        raise ConfigError(f"autoencoder checkpoint config lacks {exc.args[0]!r}") from exc


def load_autoencoder(path: str | Path, device: str | torch.device = "cpu") -> Autoencoder:
    """A trained autoencoder (with its dynamics) in eval mode."""
    model, _, _ = load_module(path, _build, kind=KIND, device=device)
    return model.eval()


# ---- planning -------------------------------------------------------------------------------------
class AutoencoderEncoder:
    """KeypointEncoder: observation -> z_object `[L,1]` of the camera's RGB (`obs["rgb"][camera]`,
    resized to the autoencoder's size), the learnt latent as L one-dimensional keypoints."""

    def __init__(self, model: Autoencoder, camera_params: list[dict]) -> None:
        self.model = model.eval()
        if not any(c["name"] == model.config.camera for c in camera_params):
            raise ConfigError(f"the env has no camera {model.config.camera!r} that the autoencoder was trained on")

    @torch.inference_mode()
    def __call__(self, obs: dict) -> Tensor:
        cfg = self.model.config
        rgb = torch.as_tensor(np.ascontiguousarray(obs["rgb"][cfg.camera]))[None]
        images = to_float_images(resize_images(rgb, cfg.height, cfg.width), next(self.model.parameters()).device,
                                 channels_last=False)
        return self.model.encode(images)[0, :, None].float().cpu()

    def overlay(self, world) -> ReconstructionOverlay:
        """The GIF hook of an episode planned with this latent (it has no points to draw)."""
        return ReconstructionOverlay(world, self.model)


class ReconstructionOverlay(LatentOverlay):
    """The autoencoder baseline's episode frames, whose latent has no points to mark: per plan, the
    camera image | the decoded current latent | the decoded last latent of the chosen plan (where
    the model believes the plan ends) | the decoded goal latent, side by side, upscaled `scale`x
    (`[H,4W+6,3]`)."""

    def __init__(self, world, model: Autoencoder, scale: int = 4) -> None:
        super().__init__(world, scale)
        self.model = model

    @torch.inference_mode()
    def decode(self, latent: Tensor, size: int) -> np.ndarray:
        """uint8 `[size,size',3]` of a state z `[L+2]` (its z_object part through the decoder)."""
        z = latent.reshape(-1)[:self.model.config.latent].float().to(next(self.model.parameters()).device)
        image = self.model.decoder(z[None])[0].clamp(0, 1).permute(1, 2, 0).cpu().numpy()
        return upscale((image * 255).round().astype(np.uint8), max(1, size // image.shape[0]))

    def frame(self, obs: dict, latent: Tensor, planned: Tensor | None) -> np.ndarray:
        real = upscale(np.asarray(obs["rgb"][self.model.config.camera]), self.scale)
        size = real.shape[0]
        panels = [real, self.decode(latent, size),
                  self.decode(planned[-1], size) if planned is not None else np.zeros_like(real),
                  self.decode(self.goal, size)]
        out = np.full((size, 4 * real.shape[1] + 6, 3), 255, np.uint8)  # white 2-px gaps between panels
        for k, panel in enumerate(panels):
            panel = panel[:size, :real.shape[1]]
            c = k * (real.shape[1] + 2)
            out[:panel.shape[0], c:c + panel.shape[1]] = panel
        return out


@dataclass(frozen=True)
class AutoencoderModelFactory:
    """The Autoencoder baseline's `KeypointWorldModel` for an env, from its checkpoint folder: the
    latent z = (z_object, pusher) simulated by the jointly trained dynamics; the keypoint world
    model's latent L2 cost (`KeypointLatentCost`) plans to the goal image's latent."""

    checkpoint: Path
    precision: str = "fp32"
    device: str = "cpu"

    @property
    def ground_truth(self) -> bool:
        return False

    def __call__(self, env):
        from vismpc.envs.adapters import find_pixel_env
        from vismpc.methods.keypoints.world import KeypointWorldModel

        model = load_autoencoder(self.checkpoint, self.device)
        pixel = find_pixel_env(env)
        cameras = pixel.camera_params() if pixel is not None else env.unwrapped.camera_params()
        return KeypointWorldModel(model.dynamics, IdentityKeypoints(model.config.latent),
                                  AutoencoderEncoder(model, cameras), self.precision, self.device)
