"""The keypoint world model: an encoder to keypoints, the latent map and the dynamics MLP behind
the `WorldModel` protocol, plus the latent L2 cost of Keypoints into the Future §9.2.

`observe(obs_history)` encodes the last l+1 observations to latents z (keypoints through the
latent map, then the pusher x-y from `obs["robot"]`); `rollout(state, actions [B,H,2])` simulates
all samples at once. The ground-truth 3-D encoder (the GT-3D baseline) reads the simulator's fixed
object points from `obs["ground_truth"]["object_points"]`, which only the
`vismpc.envs.wrappers.GroundTruthPoints` wrapper adds; no other encoder gets that wrapper.
`KeypointWorldModel` is a `vismpc.control.GoalConditionedWorldModel` (goal images, latent L2).
The same classes serve image-plane keypoints (SDS-2D, Transporter 2D: `[K,2]`, the dynamics' `dims`
= 2) and the Autoencoder baseline's learnt latent (`[K,1]`, `dims` = 1; `vismpc.methods.autoencoder`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch import Tensor, nn

from vismpc.costs import latent_l2
from vismpc.device import precision_dtype
from vismpc.errors import ConfigError
from vismpc.methods.keypoints.dynamics import PUSHER_DIM, KeypointDynamics, load_dynamics, make_latent, split_latent


class KeypointEncoder(Protocol):
    def __call__(self, obs: dict) -> Tensor:
        """Raw keypoints y `[K,3]` (world frame), or `[K,2]` (normalised image coordinates), of one observation."""


@dataclass
class GroundTruthPointsEncoder:
    """GT-3D baseline: the simulator's 4 fixed world points of object `obj`,
    `obs["ground_truth"]["object_points"][obj]` -> `[4,3]` (added by the `GroundTruthPoints` env
    wrapper). Ground truth: for this evaluation baseline only."""

    obj: int = 0

    def __call__(self, obs: dict) -> Tensor:
        truth = obs.get("ground_truth", {}) if isinstance(obs, dict) else {}
        if "object_points" not in truth:
            raise ConfigError("the GT-3D encoder needs obs['ground_truth']['object_points']: wrap the env in "
                              "vismpc.envs.wrappers.GroundTruthPoints")
        return torch.as_tensor(np.asarray(truth["object_points"][self.obj]), dtype=torch.float32)


@dataclass
class KeypointState:
    """Latent history `[l+1,dz]`, oldest first."""

    history: Tensor


@dataclass
class KeypointPrediction:
    """Predicted latents `[B,H,dz]` after each action, split into keypoints `[B,H,K',dims]` and the
    pusher `[B,H,2]`."""

    latents: Tensor
    dims: int = 3

    @property
    def keypoints(self) -> Tensor:
        return split_latent(self.latents, self.dims)[0]

    @property
    def pusher(self) -> Tensor:
        return split_latent(self.latents, self.dims)[1]


@dataclass
class KeypointLatentCost:
    """Latent L2 (§9.2) with the pusher dims scaled by `pusher_weight` (0: object keypoints only):
    ||W(z_H - z*)|| of the last predicted latent (`final_only`, the default) or Σ_t ||W(z_t - z*)||,
    on `pred.latents [B,H,dz]`, goal `[dz]`; `[B]`. `scale` multiplies the cost (metres -> e.g. cm),
    which sets the useful MPPI temperature. The paper's "L2 distance between the latent state and
    the goal state" does not say which; summing over the horizon also charges the detour the pusher
    takes to reach the far side of the box and stalls short of the goal (GT-3D on 50 top-down pairs:
    1.81 cm / 5.9° summed, 1.22 cm / 5.4° final)."""

    pusher_weight: float = 0.0
    squared: bool = False
    final_only: bool = True
    scale: float = 100.0

    def weights(self, dz: int, device) -> Tensor:
        w = torch.ones(dz, device=device)
        w[-PUSHER_DIM:] = self.pusher_weight
        return w * self.scale

    def __call__(self, pred: KeypointPrediction, goal: Tensor) -> Tensor:
        w = self.weights(pred.latents.shape[-1], pred.latents.device)
        return latent_l2(pred.latents.float() * w, goal.to(w.device).float() * w, self.squared, self.final_only)


class KeypointWorldModel:
    """WorldModel over z = (latent_map(encoder(obs)), pusher x-y).

    dynamics: a trained KeypointDynamics; latent_map: its `[...,K,B] -> [...,K',B]` map;
    encoder: observation -> keypoints `[K,B]` (B = dynamics.dims); precision: 'fp32' | 'bf16' (the MLP runs in that
    dtype, latents accumulate in fp32).
    """

    def __init__(self, dynamics: KeypointDynamics, latent_map: nn.Module, encoder: KeypointEncoder,
                 precision: str = "fp32", device: str | torch.device = "cpu") -> None:
        self.device = torch.device(device)
        self.dynamics = dynamics.to(self.device).eval()
        self.latent_map = latent_map.to(self.device).eval()
        self.encoder = encoder
        self.dtype = precision_dtype(precision, device)
        self.context = dynamics.history + 1
        self._encoded: list[tuple[dict, Tensor]] = []  # the last `context` observations and their latents

    @classmethod
    def from_checkpoint(cls, path: str | Path, encoder: KeypointEncoder, precision: str = "fp32",
                        device: str | torch.device = "cpu") -> KeypointWorldModel:
        dynamics, latent_map, _, _ = load_dynamics(path, device)
        return cls(dynamics, latent_map, encoder, precision, device)

    @torch.inference_mode()
    def encode(self, obs: dict) -> Tensor:
        """Latent z `[dz]` of one observation."""
        y = self.encoder(obs).to(self.device, torch.float32)
        pusher = torch.as_tensor(np.asarray(obs["robot"])[:PUSHER_DIM], dtype=torch.float32, device=self.device)
        return make_latent(self.latent_map(y), pusher)

    def encode_goal(self, obs: dict) -> Tensor:
        """The goal latent z* `[dz]` of a goal observation (pusher part included; the cost decides its weight)."""
        return self.encode(obs)

    def default_cost(self) -> KeypointLatentCost:
        """Latent L2 to the goal latent, final step, object keypoints only (§9.2)."""
        return KeypointLatentCost()

    def observe(self, obs: Sequence[dict]) -> KeypointState:
        """The last l+1 latents (the oldest repeated when fewer observations exist yet)."""
        if len(obs) == 0:
            raise ConfigError("observe needs at least one observation")
        zs = [self._latent(o) for o in list(obs)[-self.context:]]
        zs = [zs[0]] * (self.context - len(zs)) + zs
        return KeypointState(torch.stack(zs))

    def _latent(self, obs: dict) -> Tensor:
        """encode(obs), reusing the latent of an observation object seen in the last `context` calls
        (the controller passes the same history objects every step, so each frame is encoded once)."""
        for seen, z in self._encoded:
            if seen is obs:
                return z
        z = self.encode(obs)
        self._encoded = (self._encoded + [(obs, z)])[-self.context:]
        return z

    @torch.inference_mode()
    def rollout(self, state: KeypointState, actions: Tensor) -> KeypointPrediction:
        """Latents `[B,H,dz]` after each of `actions [B,H,2]`, all samples at once."""
        b = actions.shape[0]
        hist = state.history.to(self.device).expand(b, -1, -1)
        acts = actions.to(self.device, torch.float32)
        with torch.autocast(self.device.type, dtype=self.dtype, enabled=self.dtype != torch.float32):
            latents = self.dynamics.rollout(hist, acts)
        return KeypointPrediction(latents.float(), self.dynamics.dims)


@dataclass(frozen=True)
class KeypointModelFactory:
    """A keypoint method's `KeypointWorldModel` from checkpoint folders: the dynamics and, for
    learned keypoints, the reference descriptors (`keypoints`) and the descriptor network
    (`descriptors`), or the frozen Transporter (`transporter`, Transporter 2D / 3D: its keypoints'
    dims are the dynamics'). Without either it is GT-3D: the simulator's object points."""

    dynamics: Path
    keypoints: Path | None = None
    descriptors: Path | None = None
    precision: str = "fp32"
    device: str = "cpu"
    transporter: Path | None = None

    @property
    def ground_truth(self) -> bool:
        return self.descriptors is None and self.transporter is None

    def check_pair(self) -> None:
        """The dynamics must have been trained on these keypoints (its config names their weights'
        digest; checkpoints from before this check name none and pass)."""
        import json

        from vismpc.checkpoint import weights_digest
        from vismpc.errors import CheckpointError

        key, source = ("transporter_sha256", self.transporter) if self.transporter else ("keypoints_sha256",
                                                                                          self.keypoints)
        try:
            trained_on = json.loads((Path(self.dynamics) / "config.json").read_text()).get(key)
        except (OSError, ValueError, AttributeError):
            return  # loading the dynamics reports a missing or corrupt config in its own words
        if trained_on is not None and trained_on != weights_digest(source):
            raise CheckpointError(f"{self.dynamics} was trained on other keypoints than {source} (an "
                                  f"interrupted or mixed training); retrain the method into a fresh folder")

    def __call__(self, env) -> KeypointWorldModel:
        if self.ground_truth:
            encoder = GroundTruthPointsEncoder()
        elif self.transporter is not None:
            from vismpc.envs.adapters import find_pixel_env
            from vismpc.methods.keypoints.keypoint_sets import TransporterKeypointEncoder
            from vismpc.methods.transporter.model import load_transporter

            self.check_pair()
            dynamics, latent_map, _, _ = load_dynamics(self.dynamics, self.device)
            pixel = find_pixel_env(env)
            cameras = pixel.camera_params() if pixel is not None else env.unwrapped.camera_params()
            encoder = TransporterKeypointEncoder(load_transporter(self.transporter, self.device), cameras,
                                                 dynamics.dims)
            return KeypointWorldModel(dynamics, latent_map, encoder, self.precision, self.device)
        else:
            from vismpc.methods.keypoints.descriptors import load_descriptor_net
            from vismpc.methods.keypoints.keypoint_sets import DescriptorKeypointEncoder, ReferenceDescriptors

            self.check_pair()
            net, _ = load_descriptor_net(self.descriptors, self.device)
            from vismpc.envs.adapters import find_pixel_env

            pixel = find_pixel_env(env)  # an external env's cameras (after a reset), else the scene's
            cameras = pixel.camera_params() if pixel is not None else env.unwrapped.camera_params()
            encoder = DescriptorKeypointEncoder(net, ReferenceDescriptors.load(self.keypoints), cameras)
        return KeypointWorldModel.from_checkpoint(self.dynamics, encoder, self.precision, self.device)
