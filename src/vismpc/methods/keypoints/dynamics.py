"""Keypoint-latent dynamics (Keypoints into the Future §3.1-3.3, appendix §7).

The latent state is z = (z_object, o_robot): object keypoints in the 3-D world frame, flattened
`[K*3]`, followed by the pusher x-y position `[2]` (eqs. 2, 4), so `dz = 3K + 2`. An MLP with two
hidden layers of 500 units maps the history z_{t-l:t} (l = 1) and the action a_t to z_{t+1}; it
predicts a normalised residual z_{t+1} - z_t. Training minimises the multi-step simulation error
of eq. 1 over a horizon H, with SE(2) trajectory augmentation (§7.1) and, for WDS/WSDS, a
learnable convex combination of the keypoints (eq. 3) trained jointly. The same code trains the
ground-truth 3-D baseline (4 fixed object points from the simulator instead of learned keypoints).

Shapes: `N` frames, `E` episodes, `W` windows, `T` window length, `K` raw keypoints, `K'` latent
keypoints, `dz` latent size, `A` action size, `H` loss horizon, `l` history.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from vismpc.checkpoint import load_module, save_checkpoint
from vismpc.data.store import split_episodes
from vismpc.device import resolve_device
from vismpc.errors import ConfigError, DatasetError

PUSHER_DIM = 2
ACTION_DIM = 2


# ---- configuration ------------------------------------------------------------------------------
@dataclass
class DynamicsConfig:
    """Dynamics training settings; architecture, optimiser and lr are the paper's (§7.2)."""

    hidden: tuple[int, ...] = (500, 500)
    history: int = 1  # l: the model sees z_{t-l:t}
    horizon: int = 10  # H of the multi-step loss, eq. 1 (the MPC horizon of §8)
    lr: float = 1e-4
    epochs: int = 1000
    batch_size: int = 256
    weight_decay: float = 0.0
    augment: bool = True  # SE(2) trajectory augmentation, §7.1
    augment_translation: float = 0.05  # metres: shifts uniform in [-t, t]^2
    augment_yaw: float = math.pi  # radians: yaws uniform in [-yaw, yaw]
    loss_unit: float = 0.01  # metres per loss unit: eq. 1 is computed in centimetres
    relative: bool = False  # MLP sees keypoints relative to the pusher (exact x-y translation invariance)
    seed: int = 0
    device: str = "auto"
    val_fraction: float = 0.1  # share of episodes held out for best-on-validation selection
    max_time_s: float | None = None  # stop after this much training time (the best weights are kept)
    lr_schedule: str = "constant"  # or "cosine": lr decays to 0 over epochs (or max_time_s, whichever ends first)
    keep_spread: bool = True  # WDS/WSDS: eq. 1 divided by how much W shrank the keypoints (see spread_factor)

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        if self.history < 0 or self.horizon < 1 or self.epochs < 1 or self.batch_size < 1:
            raise ConfigError(f"dynamics needs history >= 0, horizon >= 1, epochs >= 1, batch_size >= 1; got "
                              f"{self.history}, {self.horizon}, {self.epochs}, {self.batch_size}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ConfigError(f"lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"val_fraction must be in [0, 1), got {self.val_fraction}")

    @classmethod
    def cpu_preset(cls, **overrides) -> "DynamicsConfig":
        """A few minutes on two CPU cores: fewer epochs than the paper's 1000 and a 10x larger lr
        (Adam at 1e-4 needs the paper's epoch count) decayed to 0 on a cosine, with a wall-clock cap."""
        return replace(cls(epochs=150, lr=1e-3, batch_size=512, max_time_s=540.0, lr_schedule="cosine"), **overrides)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "DynamicsConfig":
        return cls(**d)


# ---- latent maps (eq. 3) -----------------------------------------------------------------------
class WeightedKeypoints(nn.Module):
    """Eq. 3: ỹ_k = Σ_i softmax(α_k)_i y_i, a learnable convex combination of keypoints.

    `y [...,K,3] -> ỹ [...,K',3]`. α `[K',K]` starts near the identity (row k puts `init_weight`
    on keypoint k), so WDS starts as DS.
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
    """z = (flattened keypoints, pusher): `[...,K,3]`, `[...,2]` -> `[...,3K+2]`."""
    return torch.cat([keypoints.flatten(-2), pusher], dim=-1)


def split_latent(z: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse of make_latent: `[...,dz]` -> keypoints `[...,K,3]`, pusher `[...,2]`."""
    kp = z[..., :-PUSHER_DIM]
    return kp.unflatten(-1, (kp.shape[-1] // 3, 3)), z[..., -PUSHER_DIM:]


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
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _block_stats(x: Tensor, n_keypoints: int, floor: float) -> tuple[Tensor, Tensor]:
    """Mean and std `[dz]` of latents `x [M,dz]`, pooled per axis over keypoints (so that they do
    not depend on which keypoint is which) and per axis for the pusher; std floored."""
    kp, pu = split_latent(x)
    kp_mean, kp_std = kp.mean((0, 1)), kp.std((0, 1))  # [3]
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
    buffers (saved with the weights); set them with `fit_normalization`.
    """

    def __init__(self, n_keypoints: int, hidden: tuple[int, ...] = (500, 500), history: int = 1,
                 action_dim: int = ACTION_DIM, relative: bool = False) -> None:
        super().__init__()
        self.n_keypoints, self.history, self.action_dim, self.relative = n_keypoints, history, action_dim, relative
        self.latent_dim = 3 * n_keypoints + PUSHER_DIM
        dz = self.latent_dim
        self.net = _mlp([dz * (history + 1) + action_dim, *hidden, dz])
        for name, size in (("z_mean", dz), ("z_std", dz), ("delta_std", dz), ("action_mean", action_dim),
                           ("action_std", action_dim)):
            self.register_buffer(name, torch.zeros(size) if "mean" in name else torch.ones(size))

    @torch.no_grad()
    def fit_normalization(self, z: Tensor, actions: Tensor, floor: float = 1e-3) -> None:
        """Statistics from latent windows `z [W,T,dz]` and their actions `[W,T-1,A]`."""
        z = z.float()
        mean, std = _block_stats(self.centre(z).flatten(0, 1), self.n_keypoints, floor)
        _, dstd = _block_stats((z[:, 1:] - z[:, :-1]).flatten(0, 1), self.n_keypoints, floor)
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
    """Mean squared distance of keypoints `[...,K,3]` from their per-frame centroid (a scalar)."""
    return (keypoints - keypoints.mean(-2, keepdim=True)).pow(2).sum(-1).mean()


def spread_factor(latent_map: nn.Module, keypoints: Tensor, z: Tensor, config: DynamicsConfig) -> Tensor | float:
    """max(1, spread(y) / spread(ỹ)) for a WeightedKeypoints map, else 1; `keypoints [B,T,K,3]`,
    z `[B,T,dz]` its latents. Eq. 3's convexity alone lets W drift to the keypoints' centroid,
    which is smoother to predict but carries no orientation; scaling eq. 1 by this factor makes
    shrinking the object cost as much as it saves, while W can still drop unreliable keypoints."""
    if not (config.keep_spread and isinstance(latent_map, WeightedKeypoints)):
        return 1.0
    return (keypoint_spread(keypoints) / keypoint_spread(split_latent(z)[0]).clamp_min(1e-12)).clamp_min(1.0)


def multi_step_loss(model: KeypointDynamics, z: Tensor, actions: Tensor, unit: float = 1.0) -> Tensor:
    """Eq. 1: Σ_{h=1}^H ||ẑ_{t+h} - z_{t+h}||² / dz with ẑ_t = z_t, rolled out on the model's own
    predictions; z `[B,l+1+H,dz]` (latent-map outputs), actions `[B,H,A]` (a_t..a_{t+H-1}),
    errors in units of `unit`. Mean over the batch."""
    ctx = model.history + 1
    pred = model.rollout(z[:, :ctx], actions)
    err = (pred - z[:, ctx:]) / unit
    return err.pow(2).mean(-1).sum(-1).mean()


# ---- windows ------------------------------------------------------------------------------------
def window_starts(episode_ends: np.ndarray, length: int, episodes: np.ndarray | None = None) -> np.ndarray:
    """First frames `[W]` of every window of `length` frames inside one episode.

    A window s..s+length-1 uses the actions at frames < s+length-1, so the last frame of an
    episode (a zero action that was never executed) is at most a target, never an input action.
    `episodes` restricts to those episode indices.
    """
    ends = np.asarray(episode_ends, dtype=np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    keep = np.arange(len(ends)) if episodes is None else np.asarray(episodes, dtype=np.int64)
    out = [np.arange(starts[e], ends[e] - length + 1) for e in keep]
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


def gather_windows(keypoints: Tensor, pusher: Tensor, actions: Tensor, starts: np.ndarray,
                   length: int) -> tuple[Tensor, Tensor, Tensor]:
    """Windows `[W,T,K,3]`, `[W,T,2]`, `[W,T,A]` (T = length) from per-frame arrays."""
    idx = torch.as_tensor(starts, dtype=torch.long)[:, None] + torch.arange(length)
    return keypoints[idx], pusher[idx], actions[idx]


# ---- training -----------------------------------------------------------------------------------
@dataclass
class _Windows:
    keypoints: Tensor  # [W,T,K,3]
    pusher: Tensor  # [W,T,2]
    actions: Tensor  # [W,T,A]

    def __len__(self) -> int:
        return self.keypoints.shape[0]

    def batch(self, idx: Tensor) -> "_Windows":
        return _Windows(self.keypoints[idx], self.pusher[idx], self.actions[idx])

    def to(self, device: torch.device) -> "_Windows":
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


def _check_inputs(keypoints: Tensor, pusher: Tensor, actions: Tensor, episode_ends: np.ndarray) -> None:
    n = keypoints.shape[0]
    if keypoints.dim() != 3 or keypoints.shape[-1] != 3:
        raise DatasetError(f"keypoints must be [N,K,3], got {list(keypoints.shape)}")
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
    """Validation loss (eq. 1) and mean one-step / H-step latent errors in cm."""
    if len(data) == 0:
        return {"loss": float("nan"), "err1_cm": float("nan"), "errH_cm": float("nan")}
    total, err1, errh = 0.0, 0.0, 0.0
    with torch.no_grad():
        for i in range(0, len(data), 4096):
            w = data.batch(slice(i, i + 4096))
            z, a = _latents_and_actions(w, latent_map, config.history)
            ctx = config.history + 1
            pred = model.rollout(z[:, :ctx], a)
            err = ((pred - z[:, ctx:]) / config.loss_unit).pow(2)
            total += float(err.mean(-1).sum(-1).sum() * spread_factor(latent_map, w.keypoints, z, config))
            dist = torch.linalg.vector_norm(split_latent(pred - z[:, ctx:])[0], dim=-1).mean(-1) * 100  # [B,H]
            err1 += float(dist[:, 0].sum())
            errh += float(dist[:, -1].sum())
    n = len(data)
    return {"loss": total / n, "err1_cm": err1 / n, "errH_cm": errh / n}


def train_dynamics(keypoints, pusher, actions, episode_ends, latent_map: nn.Module | None = None,
                   config: DynamicsConfig | None = None, progress: bool = True,
                   log_dir: str | Path | None = None) -> tuple[KeypointDynamics, nn.Module, dict]:
    """Trains the dynamics (and the latent map's α, if it has parameters) with eq. 1.

    keypoints `[N,K,3]` world-frame points, pusher `[N,2]`, actions `[N,A]` (action t is taken
    after frame t), episode_ends `[E]`. latent_map: `[...,K,3] -> [...,K',3]` (default identity).
    Returns the best-on-validation model and latent map (eval mode, on the config's device) and
    metrics {best_val_loss, best_epoch, epochs_run, train_s, history: [...]}.
    """
    config = config or DynamicsConfig()
    device = resolve_device(config.device)
    kp, pu, act = (torch.as_tensor(np.asarray(x), dtype=torch.float32) for x in (keypoints, pusher, actions))
    ends = np.asarray(episode_ends, dtype=np.int64)
    _check_inputs(kp, pu, act, ends)
    torch.manual_seed(config.seed)
    latent_map = (latent_map or IdentityKeypoints(kp.shape[1])).to(device)
    length = config.history + config.horizon + 1
    train_ep, val_ep = split_episodes(len(ends), config.val_fraction, config.seed)
    train, val = (_Windows(*gather_windows(kp, pu, act, window_starts(ends, length, eps), length)).to(device)
                  for eps in (train_ep, val_ep))
    if len(train) == 0:
        raise DatasetError(f"no training window of {length} frames (history {config.history} + horizon "
                           f"{config.horizon} + 1) fits in the episodes; shorten the horizon")
    generator = torch.Generator(device="cpu").manual_seed(config.seed)
    n_out = latent_map(kp[:1].to(device)).shape[-2]
    model = KeypointDynamics(n_out, config.hidden, config.history, act.shape[1], config.relative).to(device)
    with torch.no_grad():
        model.fit_normalization(*_normalization_sample(train, latent_map, config, generator))
    params = list(model.parameters()) + list(latent_map.parameters())
    opt = torch.optim.Adam(params, lr=config.lr, weight_decay=config.weight_decay)
    writer = _writer(log_dir)
    best = {"loss": float("inf"), "epoch": -1, "state": None}
    history, start = [], time.perf_counter()
    val_data = val if len(val) else train  # no held-out episodes: select on the training windows
    bar = tqdm(range(config.epochs), desc="dynamics", unit="ep", disable=not progress, dynamic_ncols=True)
    for epoch in bar:
        _set_lr(opt, config, epoch, time.perf_counter() - start)
        model.train(), latent_map.train()
        train_loss = _train_epoch(model, latent_map, train, opt, config, generator)
        model.eval(), latent_map.eval()
        scores = _evaluate(model, latent_map, val_data, config)
        metrics = {"train_loss": train_loss, **{f"val_{k}": v for k, v in scores.items()}}
        history.append({"epoch": epoch, **metrics})
        _log(writer, metrics, epoch)
        if metrics["val_loss"] < best["loss"]:
            best = {"loss": metrics["val_loss"], "epoch": epoch, "state": _snapshot(model, latent_map)}
        bar.set_postfix(train=f"{train_loss:.3f}", val=f"{metrics['val_loss']:.3f}", best=f"{best['loss']:.3f}")
        if config.max_time_s is not None and time.perf_counter() - start > config.max_time_s:
            break
    if writer is not None:
        writer.close()
    _restore(model, latent_map, best["state"])
    model.eval(), latent_map.eval()
    return model, latent_map, {"best_val_loss": best["loss"], "best_epoch": best["epoch"],
                               "epochs_run": len(history), "train_s": time.perf_counter() - start,
                               "train_windows": len(train), "val_windows": len(val_data), "history": history}


def _set_lr(opt: torch.optim.Optimizer, config: DynamicsConfig, epoch: int, elapsed_s: float) -> None:
    """Cosine decay over the run's progress: the larger of the epoch and the wall-clock fraction."""
    if config.lr_schedule == "constant":
        return
    progress = epoch / config.epochs
    if config.max_time_s:
        progress = max(progress, elapsed_s / config.max_time_s)
    for group in opt.param_groups:
        group["lr"] = config.lr * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


def _normalization_sample(train: _Windows, latent_map: nn.Module, config: DynamicsConfig,
                          generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Latent windows and actions of the (augmented) training data, for the statistics."""
    w = _augmented(train, config, generator)
    return make_latent(latent_map(w.keypoints), w.pusher), w.actions[:, :-1]


def _train_epoch(model: KeypointDynamics, latent_map: nn.Module, train: _Windows, opt: torch.optim.Optimizer,
                 config: DynamicsConfig, generator: torch.Generator) -> float:
    perm = torch.randperm(len(train), generator=generator).to(train.keypoints.device)
    total = 0.0
    for i in range(0, len(train), config.batch_size):
        idx = perm[i:i + config.batch_size]
        w = _augmented(train.batch(idx), config, generator)
        z, a = _latents_and_actions(w, latent_map, config.history)
        loss = multi_step_loss(model, z, a, config.loss_unit) * spread_factor(latent_map, w.keypoints, z, config)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        total += float(loss.detach()) * len(idx)
    return total / len(train)


def _snapshot(model: nn.Module, latent_map: nn.Module) -> dict:
    return {"model": {k: v.detach().clone() for k, v in model.state_dict().items()},
            "latent_map": {k: v.detach().clone() for k, v in latent_map.state_dict().items()}}


def _restore(model: nn.Module, latent_map: nn.Module, state: dict | None) -> None:
    if state is not None:
        model.load_state_dict(state["model"])
        latent_map.load_state_dict(state["latent_map"])


def _writer(log_dir: str | Path | None):
    if log_dir is None:
        return None
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(log_dir))


def _log(writer, metrics: dict, step: int) -> None:
    if writer is not None:
        for k, v in metrics.items():
            writer.add_scalar(f"dynamics/{k}", v, step)


# ---- checkpoints --------------------------------------------------------------------------------
class DynamicsBundle(nn.Module):
    """The dynamics and its latent map in one module, so one checkpoint holds both
    (keys `dynamics.*`, `latent_map.*`)."""

    def __init__(self, dynamics: KeypointDynamics, latent_map: nn.Module) -> None:
        super().__init__()
        self.dynamics, self.latent_map = dynamics, latent_map


def _bundle_config(model: KeypointDynamics, latent_map: nn.Module, config: DynamicsConfig) -> dict:
    return {"training": config.to_dict(), "n_keypoints_in": latent_map.n_in, "n_keypoints": model.n_keypoints,
            "latent_map": latent_map_kind(latent_map), "hidden": list(config.hidden), "history": model.history,
            "action_dim": model.action_dim, "relative": model.relative}


def _build_bundle(cfg: dict) -> DynamicsBundle:
    try:
        dyn = KeypointDynamics(cfg["n_keypoints"], tuple(cfg["hidden"]), cfg["history"], cfg["action_dim"],
                               cfg["relative"])
        return DynamicsBundle(dyn, make_latent_map(cfg["latent_map"], cfg["n_keypoints_in"], cfg["n_keypoints"]))
    except KeyError as exc:
        raise ConfigError(f"dynamics checkpoint config lacks {exc.args[0]!r}") from exc


def save_dynamics(path: str | Path, model: KeypointDynamics, latent_map: nn.Module, config: DynamicsConfig,
                  meta: dict | None = None) -> Path:
    """One checkpoint folder for the dynamics and its latent map (kind 'dynamics')."""
    return save_checkpoint(path, DynamicsBundle(model, latent_map), _bundle_config(model, latent_map, config),
                           kind="dynamics", meta=meta)


def load_dynamics(path: str | Path, device: str | torch.device = "cpu"
                  ) -> tuple[KeypointDynamics, nn.Module, dict, dict]:
    """(dynamics, latent map, config, meta) from a `save_dynamics` folder, in eval mode."""
    bundle, cfg, meta = load_module(path, _build_bundle, kind="dynamics", device=device)
    bundle.eval()
    return bundle.dynamics, bundle.latent_map, cfg, meta


# ---- datasets -----------------------------------------------------------------------------------
@dataclass
class TrajectoryArrays:
    """Per-frame training arrays: keypoints `[N,K,3]`, pusher `[N,2]`, actions `[N,A]`, ends `[E]`."""

    keypoints: np.ndarray
    pusher: np.ndarray
    actions: np.ndarray
    episode_ends: np.ndarray
    fingerprint: str = ""
    extra: dict = field(default_factory=dict)


def gt3d_arrays(store, obj: int = 0) -> TrajectoryArrays:
    """The GT-3D baseline's data from an EpisodeStore: the simulator's 4 fixed points of object
    `obj` (`object_points [N,O,4,3]`), the pusher x-y (`robot[:, :2]`) and the actions."""
    points = store.array("object_points")
    if not 0 <= obj < points.shape[1]:
        raise DatasetError(f"{store.path}: object {obj} out of range (dataset has {points.shape[1]})")
    return TrajectoryArrays(points[:, obj].astype(np.float32), store.array("robot")[:, :PUSHER_DIM].astype(np.float32),
                            store.array("action").astype(np.float32), np.asarray(store.episode_ends),
                            store.fingerprint())
