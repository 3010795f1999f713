"""Keypoint latent states from a dense-correspondence network (Keypoints into the Future §3.2).

- **DS**: K = 50 reference descriptors sampled from the object region of a reference image.
- **SDS**: 100 candidates; keep the K* with the highest average confidence (eq. 15) over training
  images that are also at least `min_separation_px` apart in the reference image. Ours: only the
  most rigid `rigid_fraction` of the candidates compete (`rigidity`), because confidence alone
  favoured descriptors that flip between the flat box's symmetric corners (median tracking error
  on `top-down` 1.13 cm against 0.34 cm: `benchmarks/keypoint_tracking.py`).
- **WDS / WSDS**: DS / SDS keypoints through the learnable convex combination of eq. 3
  (`vismpc.methods.keypoints.dynamics.WeightedKeypoints`), trained jointly with the dynamics.

The object region comes from depth (above the table, pusher removed by its recorded position),
never from ground-truth poses or segmentation. Keypoints are localised in the world frame with
depth and the camera's extrinsics.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from vismpc.checkpoint import load_checkpoint, save_checkpoint
from vismpc.data.correspondence import object_mask_from_depth
from vismpc.data.store import EpisodeStore
from vismpc.errors import ConfigError, DatasetError
from vismpc.ops import localize, to_float_images

KIND = "keypoints"
METHODS = {"DS": ("random", "identity"), "SDS": ("spatial", "identity"),
           "WDS": ("random", "weighted"), "WSDS": ("spatial", "weighted")}  # method -> (selection, latent map)


@dataclass
class KeypointSetConfig:
    """How reference descriptors are chosen (paper defaults; min separation scaled to 64x64)."""

    n_random: int = 50            # DS / WDS
    n_candidates: int = 100       # SDS / WSDS candidates
    n_spatial: int = 5            # K* of SDS / WSDS
    min_separation_px: float = 4.0
    confidence_images: int = 400  # training frames that score each candidate's confidence
    rigid_fraction: float = 0.5   # SDS / WSDS: the most rigid share of candidates that compete (paper: 1.0)
    seed: int = 0


@dataclass
class ReferenceDescriptors:
    """Reference descriptors `[K,D]`, their pixels `[K,2]` (row, col) in the reference image, the
    camera they are localised in, the heatmap temperature and (SDS) the mean confidences `[K]`."""

    descriptors: Tensor
    pixels: Tensor
    camera: str
    eta: float
    method: str
    confidence: Tensor | None = None

    def save(self, path: str | Path, meta: dict | None = None) -> Path:
        tensors = {"descriptors": self.descriptors, "pixels": self.pixels}
        if self.confidence is not None:
            tensors["confidence"] = self.confidence
        return save_checkpoint(path, tensors, {"camera": self.camera, "eta": self.eta, "method": self.method},
                               kind=KIND, meta=meta)

    @staticmethod
    def load(path: str | Path) -> ReferenceDescriptors:
        t, cfg, _ = load_checkpoint(path, kind=KIND)
        return ReferenceDescriptors(t["descriptors"], t["pixels"], cfg["camera"], cfg["eta"], cfg["method"],
                                    t.get("confidence"))


def camera_dict(store: EpisodeStore, camera: str) -> dict:
    """The dataset's parameters of one camera (name, size, K, world_from_camera)."""
    for cam in store.attrs["cameras"]:
        if cam["name"] == camera:
            return cam
    raise ConfigError(f"{store.path}: no camera {camera!r}; it has {', '.join(store.camera_names)}")


def _images(rgb: np.ndarray, device: torch.device) -> Tensor:
    """uint8 [B,h,w,3] -> float [B,3,h,w] in [0,1]."""
    return to_float_images(np.ascontiguousarray(rgb), device)


def _cam_tensors(cam: dict, device: torch.device) -> tuple[Tensor, Tensor]:
    return (torch.tensor(cam["K"], dtype=torch.float32, device=device)[None],
            torch.tensor(cam["world_from_camera"], dtype=torch.float32, device=device)[None])


@torch.inference_mode()
def localize_frames(net: nn.Module, ref: ReferenceDescriptors, rgb: np.ndarray, depth: np.ndarray, cam: dict,
                    batch_size: int = 256, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """World keypoints `[N,K,3]` and confidences `[N,K]` of frames rgb `[N,h,w,3]`, depth `[N,h,w]`."""
    device = next(net.parameters()).device
    K, T = _cam_tensors(cam, device)
    refs = ref.descriptors.to(device)[None]
    world, conf = [], []
    for start in tqdm(range(0, len(rgb), batch_size), desc="keypoints", disable=not progress, unit="batch"):
        desc = net(_images(rgb[start:start + batch_size], device))
        d = torch.from_numpy(np.asarray(depth[start:start + batch_size], dtype=np.float32)).to(device)
        loc = localize(desc, refs, ref.eta, depth=d, K=K, world_from_camera=T)
        world.append(loc.world.cpu().numpy())
        conf.append(loc.confidence.cpu().numpy())
    return np.concatenate(world), np.concatenate(conf)


def reference_frame(store: EpisodeStore, camera: str, min_pixels: int = 20) -> tuple[int, np.ndarray]:
    """The first frame whose depth shows at least `min_pixels` object pixels: (index, mask [h,w])."""
    cam = camera_dict(store, camera)
    K, T = np.array(cam["K"]), np.array(cam["world_from_camera"])
    robot = store.array("robot")
    for k in range(store.n_episodes):
        i = store.episode_slice(k).start
        depth = store.episode(k, [f"depth/{camera}"])[f"depth/{camera}"][0].astype(np.float32)
        mask = object_mask_from_depth(depth, K, T, pusher_xy=robot[i, :2])
        if mask.sum() >= min_pixels:
            return i, mask
    raise DatasetError(f"{store.path}: no frame of camera {camera!r} shows an object in its depth image")


@torch.inference_mode()
def sample_reference_descriptors(net: nn.Module, store: EpisodeStore, camera: str, k: int, eta: float,
                                 rng: np.random.Generator) -> ReferenceDescriptors:
    """k descriptors at distinct random object pixels of the reference frame (DS)."""
    index, mask = reference_frame(store, camera)
    pixels = np.argwhere(mask)
    chosen = pixels[rng.choice(len(pixels), size=k, replace=len(pixels) < k)]
    device = next(net.parameters()).device
    desc = net(_images(store.array(f"rgb/{camera}")[index:index + 1], device))[0]  # [D,h,w]
    rows, cols = torch.from_numpy(chosen[:, 0]), torch.from_numpy(chosen[:, 1])
    return ReferenceDescriptors(desc[:, rows, cols].T.cpu().contiguous(), torch.from_numpy(chosen).float(),
                                camera, eta, "DS")


def rigidity(world: np.ndarray) -> np.ndarray:
    """How much each keypoint breaks rigidity, `[C]` metres, from world keypoints `[N,C,3]` of one
    rigid object over N frames: the median over the other keypoints of the std over frames of the
    distance between the two. A keypoint that tracks a fixed object point scores ~0; one that
    jumps between look-alike points scores high. Self-supervised: no object pose is needed."""
    dist = np.linalg.norm(world[:, :, None] - world[:, None], axis=-1)  # [N,C,C]
    spread = np.nanstd(dist, axis=0)
    np.fill_diagonal(spread, np.nan)
    return np.nanmedian(spread, axis=1)


def select_spatial(pixels: np.ndarray, confidence: np.ndarray, k: int, min_separation: float) -> np.ndarray:
    """Greedy SDS choice: indices of the k most confident candidates at least min_separation apart
    (pixels [C,2], confidence [C]); fewer if the candidates cannot be spread that far."""
    chosen: list[int] = []
    for i in np.argsort(-confidence, kind="stable"):
        if all(np.linalg.norm(pixels[i] - pixels[j]) >= min_separation for j in chosen):
            chosen.append(int(i))
        if len(chosen) == k:
            break
    return np.array(chosen)


def build_reference_descriptors(net: nn.Module, store: EpisodeStore, camera: str, method: str, eta: float,
                                config: KeypointSetConfig | None = None, progress: bool = False
                                ) -> ReferenceDescriptors:
    """Reference descriptors of a method (DS, SDS, WDS, WSDS) from a training dataset."""
    config = config or KeypointSetConfig()
    if method not in METHODS:
        raise ConfigError(f"unknown keypoint method {method!r}: choose one of {', '.join(METHODS)}")
    rng = np.random.default_rng(config.seed)
    selection, _ = METHODS[method]
    if selection == "random":
        ref = sample_reference_descriptors(net, store, camera, config.n_random, eta, rng)
        ref.method = method
        return ref
    cands = sample_reference_descriptors(net, store, camera, config.n_candidates, eta, rng)
    frames = np.sort(rng.choice(store.n_steps, size=min(config.confidence_images, store.n_steps), replace=False))
    rgb, depth = store.array(f"rgb/{camera}")[frames], store.array(f"depth/{camera}")[frames]
    world, conf = localize_frames(net, cands, rgb, depth, camera_dict(store, camera), progress=progress)
    mean_conf = conf.mean(axis=0)
    n_rigid = max(config.n_spatial, int(round(config.rigid_fraction * len(mean_conf))))
    rigid = np.sort(np.argsort(rigidity(world), kind="stable")[:n_rigid])
    keep = rigid[select_spatial(cands.pixels.numpy()[rigid], mean_conf[rigid], config.n_spatial,
                                config.min_separation_px)]
    return ReferenceDescriptors(cands.descriptors[keep].contiguous(), cands.pixels[keep].contiguous(), camera, eta,
                                method, torch.from_numpy(mean_conf[keep]).float())


def dataset_keypoints(net: nn.Module, store: EpisodeStore, ref: ReferenceDescriptors, progress: bool = True
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints `[N,K,3]` and confidences `[N,K]` of every committed frame of the dataset."""
    cam = camera_dict(store, ref.camera)
    return localize_frames(net, ref, store.array(f"rgb/{ref.camera}"), store.array(f"depth/{ref.camera}"), cam,
                           progress=progress)


class DescriptorKeypointEncoder:
    """KeypointEncoder: observation -> world keypoints `[K,3]` through the descriptor network,
    using one camera's RGB and depth (`obs["rgb"][cam]`, `obs["depth"][cam]`) and its parameters."""

    def __init__(self, net: nn.Module, ref: ReferenceDescriptors, camera_params: list[dict]):
        self.net, self.ref = net, ref
        self.cam = next((c for c in camera_params if c["name"] == ref.camera), None)
        if self.cam is None:
            raise ConfigError(f"the env has no camera {ref.camera!r} that these keypoints were made for")
        self.last_confidence: np.ndarray | None = None
        self.last_pixels: Tensor | None = None

    @torch.inference_mode()
    def __call__(self, obs: dict) -> Tensor:
        device = next(self.net.parameters()).device
        rgb = np.asarray(obs["rgb"][self.ref.camera])[None]
        depth = torch.from_numpy(np.asarray(obs["depth"][self.ref.camera], dtype=np.float32))[None].to(device)
        K, T = _cam_tensors(self.cam, device)
        loc = localize(self.net(_images(rgb, device)), self.ref.descriptors.to(device)[None], self.ref.eta,
                       depth=depth, K=K, world_from_camera=T)
        self.last_confidence = loc.confidence[0].cpu().numpy()
        self.last_pixels = loc.pixels[0].cpu()
        return loc.world[0].float().cpu()
