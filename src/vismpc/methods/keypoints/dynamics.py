"""Keypoint-latent dynamics (Keypoints into the Future §3.1-3.3, appendix §7).

The latent state is z = (z_object, o_robot): object keypoints in the 3-D world frame, flattened
`[K*3]`, followed by the pusher x-y position `[2]` (eqs. 2, 4), so `dz = 3K + 2`. An MLP with two
hidden layers of 500 units maps the history z_{t-l:t} (l = 1) and the action a_t to z_{t+1}; it
predicts a normalised residual z_{t+1} - z_t. Training minimises the multi-step simulation error
of eq. 1 over a horizon H, with SE(2) trajectory augmentation (§7.1) and, for WDS/WSDS, a
learnable convex combination of the keypoints (eq. 3) trained jointly. The same code trains the
ground-truth 3-D baseline (4 fixed object points from the simulator instead of learned keypoints).

Image-plane keypoints (SDS-2D, a variant without depth, and Transporter 2D): `dims = 2`, keypoints
`[K,2]` normalised image coordinates, `dz = 2K + 2` (the pusher stays the robot's own x-y). The
Autoencoder baseline's learnt latent `[K]` is `dims = 1` (`dz = K + 2`). The SE(2) augmentation of
§7.1 needs physically grounded world keypoints (the image-to-table map is unknown without camera
matrices), and so does `relative`: both are refused for `dims = 2`.

Shapes: `N` frames, `E` episodes, `W` windows, `T` window length, `K` raw keypoints, `K'` latent
keypoints, `dz` latent size, `A` action size, `H` loss horizon, `l` history.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from vismpc.checkpoint import load_module
from vismpc.config import Presets, from_dict, to_dict
from vismpc.data.windows import original_episodes, split_episodes, window_index, window_starts
from vismpc.errors import ConfigError, DatasetError
from vismpc.train import Logger, StepContext, TrainConfig, TrainResult, local_device, train

PUSHER_DIM = 2
ACTION_DIM = 2


# ---- configuration ------------------------------------------------------------------------------
@dataclass(frozen=True)
class DynamicsConfig:
    """Model and objective; the architecture is the paper's (§7.2). Optimiser and budget: `DynamicsTraining`."""

    hidden: tuple[int, ...] = (500, 500)
    history: int = 1  # l: the model sees z_{t-l:t}
    horizon: int = 10  # H of the multi-step loss, eq. 1 (the MPC horizon of §8)
    augment: bool = True  # SE(2) trajectory augmentation, §7.1
    augment_translation: float = 0.05  # metres: shifts uniform in [-t, t]^2
    augment_yaw: float = math.pi  # radians: yaws uniform in [-yaw, yaw]
    loss_unit: float = 0.01  # metres per loss unit: eq. 1 is computed in centimetres
    relative: bool = False  # MLP sees keypoints relative to the pusher (exact x-y translation invariance)
    val_fraction: float = 0.1  # share of episodes held out for best-on-validation selection
    keep_spread: bool = True  # WDS/WSDS: eq. 1 divided by how much W shrank the keypoints (see spread_factor)

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if self.history < 0 or self.horizon < 1:
            raise ConfigError(f"dynamics needs history >= 0 and horizon >= 1; got {self.history}, {self.horizon}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"val_fraction must be in [0, 1), got {self.val_fraction}")


@dataclass(frozen=True)
class DynamicsTraining:
    """What `vismpc train <keypoint method>` runs: the dynamics and the trainer's settings (the
    paper's: Adam at 1e-4 for 1000 epochs)."""

    model: DynamicsConfig = field(default_factory=DynamicsConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(epochs=1000, batch_size=256, lr=1e-4))


PRESETS = Presets(DynamicsTraining(), {
    "paper": {},
    # about 9 min for SDS on one quiet CPU core with 500 x 40 frames (the first wave's wall-clock
    # budget reached 86-196 epochs); a 10x larger lr decayed to 0 on a cosine makes up for the epochs
    "cpu": {"train.epochs": 120, "train.lr": 1e-3, "train.batch_size": 512, "train.schedule": "cosine"},
})


# ---- latent maps (eq. 3) -----------------------------------------------------------------------
class WeightedKeypoints(nn.Module):
    """Eq. 3: ỹ_k = Σ_i softmax(α_k)_i y_i, a learnable convex combination of keypoints.

    `y [...,K,B] -> ỹ [...,K',B]` (B = 3, or 2 for image keypoints). α `[K',K]` starts near the
    identity (row k puts `init_weight` on keypoint k), so WDS starts as DS.
    """

    def __init__(self, n_in: int, n_out: int | None = None, init_weight: float = 0.9) -> None:
        super().__init__()
        n_out = n_in if n_out is None else n_out
        if n_in < 1 or not 1 <= n_out <= n_in:
            raise ConfigError(f"WeightedKeypoints needs 1 <= n_out <= n_in, got n_in={n_in}, n_out={n_out}")
        logit = math.log(init_weight * (n_in - 1) / (1 - init_weight)) if n_in > 1 else 0.0
        self.n_in, self.n_out = n_in, n_out
        self.alpha = nn.Parameter(torch.eye(n_out, n_in) * logit)

    @property
    def weights(self) -> Tensor:
        """W `[K',K]`: non-negative rows summing to 1."""
        return torch.softmax(self.alpha, dim=-1)

    def forward(self, y: Tensor) -> Tensor:
        return torch.einsum("ki,...id->...kd", self.weights.to(y.dtype), y)


class IdentityKeypoints(nn.Module):
    """The latent map of DS, SDS and GT-3D: ỹ = y `[...,K,3]`."""

    def __init__(self, n_in: int) -> None:
        super().__init__()
        self.n_in = self.n_out = n_in

    def forward(self, y: Tensor) -> Tensor:
        return y


def make_latent_map(kind: str, n_in: int, n_out: int | None = None) -> nn.Module:
    """'identity' (DS/SDS/GT-3D) or 'weighted' (WDS/WSDS)."""
    if kind == "identity":
        return IdentityKeypoints(n_in)
    if kind == "weighted":
        return WeightedKeypoints(n_in, n_out)
    raise ConfigError(f"unknown latent map {kind!r}: use identity or weighted")


def latent_map_kind(latent_map: nn.Module) -> str:
    if isinstance(latent_map, WeightedKeypoints):
        return "weighted"
    if isinstance(latent_map, IdentityKeypoints):
        return "identity"
    raise ConfigError(f"unsupported latent map {type(latent_map).__name__}: use IdentityKeypoints or WeightedKeypoints")


def make_latent(keypoints: Tensor, pusher: Tensor) -> Tensor:
    """z = (flattened keypoints, pusher): `[...,K,B]`, `[...,2]` -> `[...,BK+2]` (B = 3, or 2 in the image)."""
    return torch.cat([keypoints.flatten(-2), pusher], dim=-1)


def split_latent(z: Tensor, dims: int = 3) -> tuple[Tensor, Tensor]:
    """Inverse of make_latent: `[...,dz]` -> keypoints `[...,K,dims]`, pusher `[...,2]`."""
    kp = z[..., :-PUSHER_DIM]
    return kp.unflatten(-1, (kp.shape[-1] // dims, dims)), z[..., -PUSHER_DIM:]


# ---- SE(2) augmentation (§7.1) ------------------------------------------------------------------
def se2_transform(keypoints: Tensor, pusher: Tensor, actions: Tensor, yaw: Tensor,
                  shift: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Rotates by `yaw [B]` about world z, then translates by `shift [B,2]` in x-y.

    keypoints `[B,T,K,3]` (z unchanged), pusher positions `[B,T,2]`; actions `[B,T,2]` are x-y
    velocities, so they are rotated but not translated.
    """
    c, s = torch.cos(yaw), torch.sin(yaw)
    rot = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2).to(keypoints.dtype)  # [B,2,2]
    kp_xy = torch.einsum("bij,btkj->btki", rot, keypoints[..., :2]) + shift[:, None, None]
    kp = torch.cat([kp_xy, keypoints[..., 2:]], dim=-1)
    pu = torch.einsum("bij,btj->bti", rot, pusher) + shift[:, None]
    act = torch.einsum("bij,btj->bti", rot, actions)
    return kp, pu, act


def se2_augment(keypoints: Tensor, pusher: Tensor, actions: Tensor, generator: torch.Generator,
                translation: float = 0.05, yaw: float = math.pi) -> tuple[Tensor, Tensor, Tensor]:
    """A random SE(2) transform per trajectory (yaw uniform in [-yaw, yaw], shift uniform in
    [-translation, translation]^2), applied consistently to keypoints `[B,T,K,3]`, pusher `[B,T,2]`
    and actions `[B,T,2]`; returns the same shapes."""
    b, dev = keypoints.shape[0], keypoints.device
    angles = (torch.rand(b, generator=generator, device=generator.device).to(dev) * 2 - 1) * yaw
    shifts = (torch.rand(b, 2, generator=generator, device=generator.device).to(dev) * 2 - 1) * translation
    return se2_transform(keypoints, pusher, actions, angles.to(keypoints.dtype), shifts.to(keypoints.dtype))


# ---- the dynamics MLP ---------------------------------------------------------------------------
def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=False)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _block_stats(x: Tensor, n_keypoints: int, floor: float, dims: int = 3) -> tuple[Tensor, Tensor]:
    """Mean and std `[dz]` of latents `x [M,dz]`, pooled per axis over keypoints (so that they do
    not depend on which keypoint is which) and per axis for the pusher; std floored."""
    kp, pu = split_latent(x, dims)
    kp_mean, kp_std = kp.mean((0, 1)), kp.std((0, 1))  # [dims]
    pu_mean, pu_std = pu.mean(0), pu.std(0)  # [2]
    mean = torch.cat([kp_mean.repeat(n_keypoints), pu_mean])
    std = torch.cat([kp_std.repeat(n_keypoints), pu_std]).clamp_min(floor)
    return mean, std


def centre_on_pusher(z: Tensor) -> Tensor:
    """Keypoint x-y relative to the pusher x-y, the pusher part zeroed: `[...,dz] -> [...,dz]`."""
    kp, pu = split_latent(z)
    kp = torch.cat([kp[..., :2] - pu[..., None, :], kp[..., 2:]], dim=-1)
    return make_latent(kp, torch.zeros_like(pu))


class KeypointDynamics(nn.Module):
    """ẑ_{t+1} = z_t + σ_Δ · MLP([norm(c(z_t)), norm(z_t - z_{t-1}), ..., norm(a_t)]).

    `forward(history [...,l+1,dz] (oldest first), action [...,A]) -> z_{t+1} [...,dz]`. With
    `relative`, c centres the current latent on the pusher (the dynamics do not depend on where
    on the table the push happens); otherwise c is the identity. Normalisation statistics are
    buffers (saved with the weights); set them with `fit_normalization`. `dims`: 3 (world
    keypoints), 2 (image keypoints, not `relative`) or 1 (a learnt latent vector `[K]` seen as K
    one-dimensional "keypoints": the Autoencoder baseline, `vismpc.methods.autoencoder`).
    """

    def __init__(self, n_keypoints: int, hidden: tuple[int, ...] = (500, 500), history: int = 1,
                 action_dim: int = ACTION_DIM, relative: bool = False, dims: int = 3) -> None:
        super().__init__()
        if dims not in (1, 2, 3) or (relative and dims != 3):
            raise ConfigError(f"keypoint dynamics: dims must be 3, or 2 or 1 without `relative` (image keypoints, a "
                              f"learnt latent and the pusher's x-y are in different frames); got dims={dims}, "
                              f"relative={relative}")
        self.n_keypoints, self.history, self.action_dim, self.relative = n_keypoints, history, action_dim, relative
        self.dims = dims
        self.latent_dim = dims * n_keypoints + PUSHER_DIM
        dz = self.latent_dim
        self.net = _mlp([dz * (history + 1) + action_dim, *hidden, dz])
        for name, size in (("z_mean", dz), ("z_std", dz), ("delta_std", dz), ("action_mean", action_dim),
                           ("action_std", action_dim)):
            self.register_buffer(name, torch.zeros(size) if "mean" in name else torch.ones(size))

    @torch.no_grad()
    def fit_normalization(self, z: Tensor, actions: Tensor, floor: float = 1e-3) -> None:
        """Statistics from latent windows `z [W,T,dz]` and their actions `[W,T-1,A]`."""
        z = z.float()
        mean, std = _block_stats(self.centre(z).flatten(0, 1), self.n_keypoints, floor, self.dims)
        _, dstd = _block_stats((z[:, 1:] - z[:, :-1]).flatten(0, 1), self.n_keypoints, floor, self.dims)
        a = actions.float().flatten(0, 1)
        self.z_mean.copy_(mean), self.z_std.copy_(std), self.delta_std.copy_(dstd)
        self.action_mean.copy_(a.mean(0)), self.action_std.copy_(a.std(0).clamp_min(1e-6))

    def centre(self, z: Tensor) -> Tensor:
        return centre_on_pusher(z) if self.relative else z

    def features(self, history: Tensor, action: Tensor) -> Tensor:
        """MLP input `[...,dz(l+1)+A]` from `history [...,l+1,dz]` and `action [...,A]`."""
        current = (self.centre(history[..., -1, :]) - self.z_mean) / self.z_std
        deltas = (history[..., 1:, :] - history[..., :-1, :]) / self.delta_std
        parts = [current, deltas.flatten(-2), (action - self.action_mean) / self.action_std]
        return torch.cat(parts, dim=-1)

    def forward(self, history: Tensor, action: Tensor) -> Tensor:
        out = self.net(self.features(history, action))
        return history[..., -1, :] + out.to(history.dtype) * self.delta_std

    def rollout(self, history: Tensor, actions: Tensor) -> Tensor:
        """Simulates `actions [B,H,A]` from `history [B,l+1,dz]` feeding back its own predictions:
        `[B,H,dz]` (ẑ_{t+1..t+H})."""
        hist, out = history, []
        for h in range(actions.shape[1]):
            nxt = self(hist, actions[:, h])
            out.append(nxt)
            hist = torch.cat([hist[:, 1:], nxt[:, None]], dim=1)
        return torch.stack(out, dim=1)


def keypoint_spread(keypoints: Tensor) -> Tensor:
    """Mean squared distance of keypoints `[...,K,B]` from their per-frame centroid (a scalar)."""
    return (keypoints - keypoints.mean(-2, keepdim=True)).pow(2).sum(-1).mean()


def spread_factor(latent_map: nn.Module, keypoints: Tensor, z: Tensor, config: DynamicsConfig) -> Tensor | float:
    """max(1, spread(y) / spread(ỹ)) for a WeightedKeypoints map, else 1; `keypoints [B,T,K,dims]`,
    z `[B,T,dz]` its latents. Eq. 3's convexity alone lets W drift to the keypoints' centroid,
    which is smoother to predict but carries no orientation; scaling eq. 1 by this factor makes
    shrinking the object cost as much as it saves, while W can still drop unreliable keypoints."""
    if not (config.keep_spread and isinstance(latent_map, WeightedKeypoints)):
        return 1.0
    mapped = split_latent(z, keypoints.shape[-1])[0]
    return (keypoint_spread(keypoints) / keypoint_spread(mapped).clamp_min(1e-12)).clamp_min(1.0)


def multi_step_loss(model: KeypointDynamics, z: Tensor, actions: Tensor, unit: float = 1.0) -> Tensor:
    """Eq. 1: Σ_{h=1}^H ||ẑ_{t+h} - z_{t+h}||² / dz with ẑ_t = z_t, rolled out on the model's own
    predictions; z `[B,l+1+H,dz]` (latent-map outputs), actions `[B,H,A]` (a_t..a_{t+H-1}),
    errors in units of `unit` (a float, or per latent dimension `[dz]`). Mean over the batch."""
    ctx = model.history + 1
    pred = model.rollout(z[:, :ctx], actions)
    err = (pred - z[:, ctx:]) / unit
    return err.pow(2).mean(-1).sum(-1).mean()


# ---- windows ------------------------------------------------------------------------------------
def gather_windows(keypoints: Tensor, pusher: Tensor, actions: Tensor, starts: np.ndarray,
                   length: int) -> tuple[Tensor, Tensor, Tensor]:
    """Windows `[W,T,K,dims]`, `[W,T,2]`, `[W,T,A]` (T = length) from per-frame arrays (window
    starts: `vismpc.data.windows.window_starts`)."""
    idx = window_index(starts, length)
    return keypoints[idx], pusher[idx], actions[idx]


# ---- training -----------------------------------------------------------------------------------
@dataclass
class _Windows:
    keypoints: Tensor  # [W,T,K,dims]
    pusher: Tensor  # [W,T,2]
    actions: Tensor  # [W,T,A]

    def __len__(self) -> int:
        return self.keypoints.shape[0]

    def batch(self, idx: Tensor) -> _Windows:
        return _Windows(self.keypoints[idx], self.pusher[idx], self.actions[idx])

    def to(self, device: torch.device) -> _Windows:
        return _Windows(self.keypoints.to(device), self.pusher.to(device), self.actions.to(device))


def _latents_and_actions(w: _Windows, latent_map: nn.Module, history: int) -> tuple[Tensor, Tensor]:
    """z `[B,T,dz]` (through the latent map) and the actions the loss uses `[B,H,A]`."""
    z = make_latent(latent_map(w.keypoints), w.pusher)
    return z, w.actions[:, history:-1]


def _augmented(w: _Windows, config: DynamicsConfig, generator: torch.Generator) -> _Windows:
    if not config.augment:
        return w
    return _Windows(*se2_augment(w.keypoints, w.pusher, w.actions, generator, config.augment_translation,
                                 config.augment_yaw))


def _check_inputs(keypoints: Tensor, pusher: Tensor, actions: Tensor, episode_ends: np.ndarray, dims: int = 3) -> None:
    n = keypoints.shape[0]
    if keypoints.dim() != 3 or keypoints.shape[-1] != dims:
        raise DatasetError(f"keypoints must be [N,K,{dims}], got {list(keypoints.shape)}")
    if pusher.shape != (n, PUSHER_DIM) or actions.shape[0] != n or actions.dim() != 2:
        raise DatasetError(f"pusher must be [N,2] and actions [N,A] with N={n}, got {list(pusher.shape)} "
                           f"and {list(actions.shape)}")
    if len(episode_ends) == 0:
        raise DatasetError("episode_ends is empty: no episodes to train on")
    if int(episode_ends[-1]) != n or np.any(np.diff(episode_ends) <= 0) or int(episode_ends[0]) <= 0:
        raise DatasetError(f"episode_ends must be increasing and end at N={n}, got {np.asarray(episode_ends)[-3:]}")
    if not (torch.isfinite(keypoints).all() and torch.isfinite(pusher).all() and torch.isfinite(actions).all()):
        raise DatasetError("keypoints, pusher and actions must be finite")


def _evaluate(model: KeypointDynamics, latent_map: nn.Module, data: _Windows, config: DynamicsConfig) -> dict:
    """Validation loss (eq. 1) and mean one-step / H-step latent errors in cm (world keypoints) or
    in percent of the image size (`_pct`: image keypoints)."""
    unit = "cm" if model.dims == 3 else "pct"
    if len(data) == 0:
        return {"loss": float("nan"), f"err1_{unit}": float("nan"), f"errH_{unit}": float("nan")}
    total, err1, errh = 0.0, 0.0, 0.0
    with torch.no_grad():
        for i in range(0, len(data), 4096):
            w = data.batch(slice(i, i + 4096))
            z, a = _latents_and_actions(w, latent_map, config.history)
            ctx = config.history + 1
            pred = model.rollout(z[:, :ctx], a)
            err = ((pred - z[:, ctx:]) / config.loss_unit).pow(2)
            total += float(err.mean(-1).sum(-1).sum() * spread_factor(latent_map, w.keypoints, z, config))
            dist = torch.linalg.vector_norm(split_latent(pred - z[:, ctx:], model.dims)[0], dim=-1).mean(-1) * 100
            err1 += float(dist[:, 0].sum())
            errh += float(dist[:, -1].sum())
    n = len(data)
    return {"loss": total / n, f"err1_{unit}": err1 / n, f"errH_{unit}": errh / n}


def _normalization_sample(train: _Windows, latent_map: nn.Module, config: DynamicsConfig,
                          generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Latent windows and actions of the (augmented) training data, for the statistics."""
    w = _augmented(train, config, generator)
    return make_latent(latent_map(w.keypoints), w.pusher), w.actions[:, :-1]


# ---- the trainer's recipe and checkpoints ----------------------------------------------------------
class DynamicsBundle(nn.Module):
    """The dynamics and its latent map in one module, so one checkpoint holds both
    (keys `dynamics.*`, `latent_map.*`)."""

    def __init__(self, dynamics: KeypointDynamics, latent_map: nn.Module) -> None:
        super().__init__()
        self.dynamics, self.latent_map = dynamics, latent_map


def _build_bundle(cfg: dict) -> DynamicsBundle:
    try:
        model = from_dict(DynamicsConfig, cfg["model"], "dynamics config.json model")
        dyn = KeypointDynamics(cfg["n_keypoints"], model.hidden, model.history, cfg["action_dim"], model.relative,
                               int(cfg.get("dims", 3)))
        return DynamicsBundle(dyn, make_latent_map(cfg["latent_map"], cfg["n_keypoints_in"], cfg["n_keypoints"]))
    except KeyError as exc:
        raise ConfigError(f"dynamics checkpoint config lacks {exc.args[0]!r}") from exc


def _array_fingerprint(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


class DynamicsRecipe:
    """The trainer's recipe: windows of l+1+H frames, SE(2)-augmented (§7.1), eq. 1 through the
    latent map (eq. 3 for WDS/WSDS, trained jointly); one evaluation per epoch, selected on the
    held-out eq. 1 loss. Epoch order and augmentation come from the trainer's seeded context.
    `dims`: 3 for world keypoints `[N,K,3]`, 2 for image keypoints `[N,K,2]` (no augmentation)."""

    kind = "dynamics"
    select = "val_loss"

    def __init__(self, data: TrajectoryArrays, config: DynamicsConfig, latent_map: str = "identity",
                 n_keypoints: int | None = None, seed: int = 0, device: str | torch.device = "cpu",
                 extra_meta: dict | None = None, dims: int = 3):
        kp, pu, act = (torch.as_tensor(np.asarray(x), dtype=torch.float32)
                       for x in (data.keypoints, data.pusher, data.actions))
        ends = np.asarray(data.episode_ends, dtype=np.int64)
        _check_inputs(kp, pu, act, ends, dims)
        if dims != 3 and (config.augment or config.relative):
            raise ConfigError("image keypoints (dims 2): set model.augment=false and model.relative=false (SE(2) "
                              "augmentation and pusher-relative inputs need world keypoints)")
        self.config, self.seed, self.latent_kind, self.dims = config, seed, latent_map, dims
        self.n_in, self.n_out, self.action_dim = kp.shape[1], n_keypoints or kp.shape[1], act.shape[1]
        self.fingerprint = data.fingerprint or _array_fingerprint(kp.numpy(), pu.numpy(), act.numpy(), ends)
        self.extra_meta = dict(extra_meta or {})
        length = config.history + config.horizon + 1
        train_ep, val_ep = split_episodes(ends, config.val_fraction, data.original_episodes)
        self.train_w, val = (_Windows(*gather_windows(kp, pu, act, window_starts(ends, length, eps), length))
                             .to(torch.device(device)) for eps in (train_ep, val_ep))
        if len(self.train_w) == 0:
            raise DatasetError(f"no training window of {length} frames (history {config.history} + horizon "
                               f"{config.horizon} + 1) fits in the episodes; shorten the horizon")
        self.val_w = val if len(val) else self.train_w  # no held-out episodes: select on the training windows

    def build(self) -> DynamicsBundle:
        latent_map = make_latent_map(self.latent_kind, self.n_in, self.n_out)
        model = KeypointDynamics(self.n_out, self.config.hidden, self.config.history, self.action_dim,
                                 self.config.relative, self.dims)
        generator = torch.Generator().manual_seed(self.seed)
        with torch.no_grad():
            train_cpu = self.train_w.to(torch.device("cpu"))
            model.fit_normalization(*_normalization_sample(train_cpu, latent_map, self.config, generator))
        return DynamicsBundle(model, latent_map)

    def steps_per_epoch(self, batch_size: int) -> int:
        return -(-len(self.train_w) // batch_size)

    def batch(self, ctx: StepContext) -> _Windows:
        idx = torch.as_tensor(ctx.epoch_batch(len(self.train_w)), device=self.train_w.keypoints.device)
        w = _augmented(self.train_w.batch(idx), self.config, ctx.generator)
        return _Windows(ctx.shard(w.keypoints), ctx.shard(w.pusher), ctx.shard(w.actions)).to(ctx.device)

    def loss(self, model: DynamicsBundle, w: _Windows, ctx: StepContext) -> tuple[Tensor, dict]:
        z, a = _latents_and_actions(w, model.latent_map, self.config.history)
        loss = multi_step_loss(model.dynamics, z, a, self.config.loss_unit)
        return loss * spread_factor(model.latent_map, w.keypoints, z, self.config), {"eq1": float(loss.detach())}

    def evaluate(self, model: DynamicsBundle, log: Logger, step: int) -> dict:
        scores = _evaluate(model.dynamics, model.latent_map, self.val_w.to(next(model.parameters()).device),
                           self.config)
        return {f"val_{k}": v for k, v in scores.items()}

    def checkpoint_config(self) -> dict:
        dims = {} if self.dims == 3 else {"dims": self.dims}
        return {"model": to_dict(self.config), "n_keypoints_in": self.n_in, "n_keypoints": self.n_out,
                "latent_map": self.latent_kind, "action_dim": self.action_dim, **dims, **self.extra_meta}


def train_dynamics(data: TrajectoryArrays, out_dir: str | Path, training: DynamicsTraining | None = None,
                   latent_map: str = "identity", progress: bool = True, overwrite: bool = False,
                   extra_config: dict | None = None, dims: int = 3) -> TrainResult:
    """Trains the dynamics (and the latent map's α for 'weighted') on per-frame arrays through the
    shared trainer; the checkpoint folder `out_dir` (kind 'dynamics') holds both. `extra_config`
    (e.g. {"method": "SDS"}) is stored in config.json; `dims` 2 for image keypoints `[N,K,2]`."""
    training = training or DynamicsTraining()
    recipe = DynamicsRecipe(data, training.model, latent_map, seed=training.train.seed,
                            device=local_device(training.train.device),
                            extra_meta=extra_config, dims=dims)
    return train(recipe, out_dir, training.train, progress=progress, overwrite=overwrite)


def load_dynamics(path: str | Path, device: str | torch.device = "cpu"
                  ) -> tuple[KeypointDynamics, nn.Module, dict, dict]:
    """(dynamics, latent map, config, meta) of a dynamics checkpoint, in eval mode."""
    bundle, cfg, meta = load_module(path, _build_bundle, kind="dynamics", device=device)
    bundle.eval()
    return bundle.dynamics, bundle.latent_map, cfg, meta


# ---- datasets -----------------------------------------------------------------------------------
@dataclass
class TrajectoryArrays:
    """Per-frame training arrays: keypoints `[N,K,3]` (or `[N,K,2]` image keypoints), pusher `[N,2]`,
    actions `[N,A]`, ends `[E]`; `original_episodes`: an aggregate's original episode count (its
    appended episodes always train; `vismpc.data.windows.split_episodes`), None otherwise."""

    keypoints: np.ndarray
    pusher: np.ndarray
    actions: np.ndarray
    episode_ends: np.ndarray
    fingerprint: str = ""
    extra: dict = field(default_factory=dict)
    original_episodes: int | None = None


def gt3d_arrays(store, obj: int = 0) -> TrajectoryArrays:
    """The GT-3D baseline's data from an EpisodeStore: the simulator's 4 fixed points of object
    `obj` (`object_points [N,O,4,3]`), the pusher x-y (`robot[:, :2]`) and the actions."""
    points = store.array("object_points")
    if not 0 <= obj < points.shape[1]:
        raise DatasetError(f"{store.path}: object {obj} out of range (dataset has {points.shape[1]})")
    return TrajectoryArrays(points[:, obj].astype(np.float32), store.array("robot")[:, :PUSHER_DIM].astype(np.float32),
                            store.array("action").astype(np.float32), np.asarray(store.episode_ends),
                            store.fingerprint(), original_episodes=original_episodes(store))
