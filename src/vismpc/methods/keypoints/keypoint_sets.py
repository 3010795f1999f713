"""Keypoint latent states from a dense-correspondence network (Keypoints into the Future §3.2).

- **DS**: K = 50 reference descriptors sampled from the object region of a reference image.
- **SDS**: 100 candidates; keep the K* with the highest average confidence (eq. 15) over training
  images that are also at least `min_separation_px` apart in the reference image. Ours: only the
  most rigid `rigid_fraction` of the candidates compete (`rigidity`), because confidence alone
  favoured descriptors that flip between the flat box's symmetric corners (median tracking error
  on `top-down` 1.13 cm against 0.34 cm: `benchmarks/paper/keypoint_tracking.py`).
- **WDS / WSDS**: DS / SDS keypoints through the learnable convex combination of eq. 3
  (`vismpc.methods.keypoints.dynamics.WeightedKeypoints`), trained jointly with the dynamics.

The object region comes from depth (above the table, pusher removed by its recorded position),
never from ground-truth poses or segmentation. Keypoints are localised in the world frame with
depth and the camera's extrinsics.

- **Transporter 2D / 3D** (the paper's baseline, Appendix 9.3): the 6 keypoints of a frozen
  Transporter (`vismpc.methods.transporter`), normalised image points `[6,2]`, or lifted to world
  points `[6,3]` with depth and the camera exactly as the descriptor keypoints are (eqs. 10-11 and
  the unprojection of `ops.localize`: `world_keypoints`).

- **SDS-2D** (a variant, not the paper's): SDS in the image plane only. Keypoints are the spatial
  expectations of eq. 10, `[K,2]` (row, col) normalised to [0, 1] by (h-1, w-1) (`image_keypoints`),
  without depth or camera matrices; the object region is the colour foreground
  (`colour_foreground_mask`, which keeps the pusher: the rigidity filter drops its candidates,
  which move against the box's), and rigidity is measured in the image plane.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from vismpc.checkpoint import load_checkpoint, save_checkpoint
from vismpc.data.correspondence import colour_foreground_mask, object_mask_from_depth
from vismpc.data.store import EpisodeStore
from vismpc.data.windows import resize_images
from vismpc.errors import ConfigError, DatasetError
from vismpc.ops import expected_depth, localize, spatial_expectation, to_float_images, unproject_points

KIND = "keypoints"
SPATIAL_SELECTIONS = ("confidence", "spread")
METHODS = {"DS": ("random", "identity"), "SDS": ("spatial", "identity"),
           "WDS": ("random", "weighted"), "WSDS": ("spatial", "weighted"),
           "SDS-2D": ("spatial", "identity")}  # method -> (selection, latent map)
DIMS = {"SDS-2D": 2}  # methods with image-plane keypoints [K,2]; the others are world points [K,3]


def keypoint_dims(method: str) -> int:
    """2 for image-plane keypoints (SDS-2D), 3 for world keypoints."""
    return DIMS.get(method, 3)


def image_keypoints(pixels: Tensor, h: int, w: int) -> Tensor:
    """(row, col) pixels `[...,2]` of an h x w image -> normalised (row/(h-1), col/(w-1)) in [0, 1]."""
    return pixels / pixels.new_tensor([max(h - 1, 1), max(w - 1, 1)])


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
    selection: str = "confidence"  # SDS / WSDS: "confidence" (the paper's: most confident first, min_separation_px
    #                                apart) | "spread" (ours: farthest point among the more confident half)

    def __post_init__(self) -> None:
        if self.selection not in SPATIAL_SELECTIONS:
            raise ConfigError(f"unknown keypoint selection {self.selection!r}: choose from "
                              f"{', '.join(SPATIAL_SELECTIONS)}")


@dataclass
class ReferenceDescriptors:
    """Reference descriptors `[K,D]`, their pixels `[K,2]` (row, col) in the reference image, the
    camera they are localised in, the heatmap temperature, (SDS) the mean confidences `[K]` and
    `dims`: 3 (world keypoints, with depth) or 2 (normalised image keypoints, no depth)."""

    descriptors: Tensor
    pixels: Tensor
    camera: str
    eta: float
    method: str
    confidence: Tensor | None = None
    dims: int = 3

    def save(self, path: str | Path, meta: dict | None = None) -> Path:
        tensors = {"descriptors": self.descriptors, "pixels": self.pixels}
        if self.confidence is not None:
            tensors["confidence"] = self.confidence
        config = {"camera": self.camera, "eta": self.eta, "method": self.method}
        return save_checkpoint(path, tensors, config if self.dims == 3 else {**config, "dims": self.dims},
                               kind=KIND, meta=meta)

    @staticmethod
    def load(path: str | Path) -> ReferenceDescriptors:
        t, cfg, _ = load_checkpoint(path, kind=KIND)
        return ReferenceDescriptors(t["descriptors"], t["pixels"], cfg["camera"], cfg["eta"], cfg["method"],
                                    t.get("confidence"), int(cfg.get("dims", 3)))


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


def _locate(desc: Tensor, ref: ReferenceDescriptors, depth: Tensor | None, cam: dict | None):
    """(keypoints `[B,K,dims]`, confidences `[B,K]`, pixels `[B,K,2]`) of descriptor images `[B,D,h,w]`:
    world points from depth `[B,h,w]` and `cam` (dims 3), or normalised image points (dims 2)."""
    refs = ref.descriptors.to(desc.device)[None]
    if ref.dims == 2:
        loc = localize(desc, refs, ref.eta)
        return image_keypoints(loc.pixels, *desc.shape[-2:]), loc.confidence, loc.pixels
    K, T = _cam_tensors(cam, desc.device)
    loc = localize(desc, refs, ref.eta, depth=depth, K=K, world_from_camera=T)
    return loc.world, loc.confidence, loc.pixels


def world_keypoints(prob: Tensor, depth: Tensor, cam: dict) -> Tensor:
    """World points `[B,K,3]` of pixel distributions `prob [B,K,h,w]` with depth `[B,h,w]` and a
    camera dict: the spatial expectation (eq. 10), the expected depth over valid pixels (eq. 11)
    and the unprojection, the ops `ops.localize` lifts descriptor keypoints with."""
    if depth.shape[-2:] != prob.shape[-2:]:
        raise ConfigError(f"depth images are {list(depth.shape[-2:])}, the keypoint maps {list(prob.shape[-2:])}: "
                          f"they must have the same size")
    K, T = _cam_tensors(cam, prob.device)
    return unproject_points(spatial_expectation(prob), expected_depth(prob, depth), K, T)


@torch.inference_mode()
def localize_frames(net: nn.Module, ref: ReferenceDescriptors, rgb: np.ndarray, depth: np.ndarray | None,
                    cam: dict | None, batch_size: int = 256, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints `[N,K,3]` (world, from depth `[N,h,w]` and cam) or, for `ref.dims == 2`, `[N,K,2]`
    (normalised image coordinates; depth and cam unused), and confidences `[N,K]`, of frames rgb `[N,h,w,3]`."""
    device = next(net.parameters()).device
    points, conf = [], []
    for start in tqdm(range(0, len(rgb), batch_size), desc="keypoints", disable=not progress, unit="batch"):
        desc = net(_images(rgb[start:start + batch_size], device))
        d = None if ref.dims == 2 else torch.from_numpy(np.asarray(depth[start:start + batch_size],
                                                                   dtype=np.float32)).to(device)
        kp, c, _ = _locate(desc, ref, d, cam)
        points.append(kp.cpu().numpy())
        conf.append(c.cpu().numpy())
    return np.concatenate(points), np.concatenate(conf)


def reference_frame(store: EpisodeStore, camera: str, min_pixels: int = 20, dims: int = 3) -> tuple[int, np.ndarray]:
    """The first frame (of an episode) showing at least `min_pixels` object pixels: (index, mask [h,w]).
    The object region comes from depth (dims 3) or the colour foreground (dims 2)."""
    cam = camera_dict(store, camera)
    K, T = np.array(cam["K"]), np.array(cam["world_from_camera"])
    robot = store.array("robot")
    for k in range(store.n_episodes):
        i = store.episode_slice(k).start
        if dims == 2:
            mask = colour_foreground_mask(store.episode(k, [f"rgb/{camera}"])[f"rgb/{camera}"][0])
        else:
            depth = store.episode(k, [f"depth/{camera}"])[f"depth/{camera}"][0].astype(np.float32)
            mask = object_mask_from_depth(depth, K, T, pusher_xy=robot[i, :2])
        if mask.sum() >= min_pixels:
            return i, mask
    image = "colour foreground" if dims == 2 else "depth image"
    raise DatasetError(f"{store.path}: no frame of camera {camera!r} shows an object in its {image}")


@torch.inference_mode()
def sample_reference_descriptors(net: nn.Module, store: EpisodeStore, camera: str, k: int, eta: float,
                                 rng: np.random.Generator, dims: int = 3) -> ReferenceDescriptors:
    """k descriptors at distinct random object pixels of the reference frame (DS)."""
    index, mask = reference_frame(store, camera, dims=dims)
    pixels = np.argwhere(mask)
    chosen = pixels[rng.choice(len(pixels), size=k, replace=len(pixels) < k)]
    device = next(net.parameters()).device
    desc = net(_images(store.array(f"rgb/{camera}")[index:index + 1], device))[0]  # [D,h,w]
    rows, cols = torch.from_numpy(chosen[:, 0]), torch.from_numpy(chosen[:, 1])
    return ReferenceDescriptors(desc[:, rows, cols].T.cpu().contiguous(), torch.from_numpy(chosen).float(),
                                camera, eta, "DS", dims=dims)


def rigidity(world: np.ndarray) -> np.ndarray:
    """How much each keypoint breaks rigidity, `[C]` metres, from world keypoints `[N,C,3]` (or, in
    their units, image keypoints `[N,C,2]` of a top-down view) of one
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


def select_spread(pixels: np.ndarray, confidence: np.ndarray, k: int) -> np.ndarray:
    """Spread SDS choice (ours, not the paper's): among the more confident half of the candidates
    (pixels [C,2], confidence [C]), the most confident, then k-1 times the one farthest from those
    chosen (farthest-point sampling), so the keypoints span the object: a longer lever on its yaw."""
    pool = np.argsort(-confidence, kind="stable")[:max(k, (len(confidence) + 1) // 2)]
    chosen = [int(pool[0])]
    while len(chosen) < min(k, len(pool)):
        gap = np.min(np.linalg.norm(pixels[pool, None] - pixels[chosen][None], axis=-1), axis=1)
        chosen.append(int(pool[np.argmax(gap)]))
    return np.array(chosen)


def build_reference_descriptors(net: nn.Module, store: EpisodeStore, camera: str, method: str, eta: float,
                                config: KeypointSetConfig | None = None, progress: bool = False
                                ) -> ReferenceDescriptors:
    """Reference descriptors of a method (DS, SDS, WDS, WSDS, SDS-2D) from a training dataset."""
    config = config or KeypointSetConfig()
    if method not in METHODS:
        raise ConfigError(f"unknown keypoint method {method!r}: choose one of {', '.join(METHODS)}")
    rng = np.random.default_rng(config.seed)
    selection, _ = METHODS[method]
    dims = keypoint_dims(method)
    if selection == "random":
        ref = sample_reference_descriptors(net, store, camera, config.n_random, eta, rng, dims)
        ref.method = method
        return ref
    cands = sample_reference_descriptors(net, store, camera, config.n_candidates, eta, rng, dims)
    frames = np.sort(rng.choice(store.n_steps, size=min(config.confidence_images, store.n_steps), replace=False))
    rgb = store.array(f"rgb/{camera}")[frames]
    depth = store.array(f"depth/{camera}")[frames] if dims == 3 else None
    world, conf = localize_frames(net, cands, rgb, depth, camera_dict(store, camera), progress=progress)
    mean_conf = conf.mean(axis=0)
    n_rigid = max(config.n_spatial, int(round(config.rigid_fraction * len(mean_conf))))
    rigid = np.sort(np.argsort(rigidity(world), kind="stable")[:n_rigid])
    pixels = cands.pixels.numpy()[rigid]
    keep = rigid[select_spatial(pixels, mean_conf[rigid], config.n_spatial, config.min_separation_px)
                 if config.selection == "confidence" else select_spread(pixels, mean_conf[rigid], config.n_spatial)]
    return ReferenceDescriptors(cands.descriptors[keep].contiguous(), cands.pixels[keep].contiguous(), camera, eta,
                                method, torch.from_numpy(mean_conf[keep]).float(), dims)


def dataset_keypoints(net: nn.Module, store: EpisodeStore, ref: ReferenceDescriptors, progress: bool = True
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints `[N,K,3]` (or `[N,K,2]`, `ref.dims == 2`) and confidences `[N,K]` of every committed frame."""
    cam = camera_dict(store, ref.camera)
    depth = store.array(f"depth/{ref.camera}") if ref.dims == 3 else None
    return localize_frames(net, ref, store.array(f"rgb/{ref.camera}"), depth, cam, progress=progress)


class DescriptorKeypointEncoder:
    """KeypointEncoder: observation -> world keypoints `[K,3]` through the descriptor network,
    using one camera's RGB and depth (`obs["rgb"][cam]`, `obs["depth"][cam]`) and its parameters;
    for 2-D references (`ref.dims == 2`) normalised image keypoints `[K,2]` from the RGB alone."""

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
        depth = None
        if self.ref.dims == 3:
            depth = torch.from_numpy(np.asarray(obs["depth"][self.ref.camera], dtype=np.float32))[None].to(device)
        kp, conf, pixels = _locate(self.net(_images(rgb, device)), self.ref, depth, self.cam)
        self.last_confidence = conf[0].cpu().numpy()
        self.last_pixels = pixels[0].cpu()
        return kp[0].float().cpu()


# ---- Transporter keypoints (the paper's Transporter 2D / 3D baselines) ------------------------------
@torch.inference_mode()
def transporter_keypoints(model: nn.Module, rgb: np.ndarray, depth: np.ndarray | None, cam: dict, dims: int,
                          batch_size: int = 256, progress: bool = False) -> np.ndarray:
    """Keypoints of a frozen Transporter for frames rgb `[N,h,w,3]` uint8 of camera `cam`: normalised
    image points `[N,K,2]` (dims 2) or world points `[N,K,3]` from depth `[N,h,w]` (dims 3,
    `world_keypoints`). The frames are resized to the Transporter's input size for dims 2; world
    points need the camera's own size (the depth pixels must be the keypoint maps' pixels)."""
    if dims not in (2, 3):
        raise ConfigError(f"Transporter keypoints are 2-D or 3-D, not dims={dims}")
    size = (model.config.height, model.config.width)
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise DatasetError(f"Transporter keypoints need RGB frames [N,h,w,3], got {list(rgb.shape)}")
    if dims == 3 and tuple(rgb.shape[1:3]) != size:
        raise ConfigError(f"Transporter 3D: camera {cam['name']!r} gives {rgb.shape[1]}x{rgb.shape[2]} images, the "
                          f"Transporter was trained on {size[0]}x{size[1]}; train it at the camera's size "
                          f"(model.height=0)")
    device = next(model.parameters()).device
    out = []
    for start in tqdm(range(0, len(rgb), batch_size), desc="transporter keypoints", disable=not progress,
                      unit="batch"):
        frames = resize_images(torch.as_tensor(np.ascontiguousarray(rgb[start:start + batch_size])), *size)
        images = to_float_images(frames, device, channels_last=False)
        if dims == 2:
            out.append(model.keypoints(images).float().cpu().numpy())
            continue
        d = torch.from_numpy(np.asarray(depth[start:start + batch_size], dtype=np.float32)).to(device)
        out.append(world_keypoints(model.image_distribution(images), d, cam).cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, model.config.keypoints, dims), np.float32)


def dataset_transporter_keypoints(model: nn.Module, store: EpisodeStore, dims: int, progress: bool = True
                                  ) -> np.ndarray:
    """`transporter_keypoints` of every committed frame of the camera the Transporter was trained on."""
    camera = model.config.camera
    cam = camera_dict(store, camera)
    depth = store.array(f"depth/{camera}") if dims == 3 else None
    return transporter_keypoints(model, store.array(f"rgb/{camera}"), depth, cam, dims, progress=progress)


class TransporterKeypointEncoder:
    """KeypointEncoder of the Transporter baselines: observation -> the frozen Transporter's
    keypoints in its camera, normalised image points `[K,2]` (dims 2) or world points `[K,3]` from
    `obs["depth"][cam]` (dims 3)."""

    def __init__(self, model: nn.Module, camera_params: list[dict], dims: int):
        self.model, self.dims = model.eval(), dims
        self.cam = next((c for c in camera_params if c["name"] == model.config.camera), None)
        if self.cam is None:
            raise ConfigError(f"the env has no camera {model.config.camera!r} that the Transporter was trained on")

    def __call__(self, obs: dict) -> Tensor:
        name = self.cam["name"]
        depth = np.asarray(obs["depth"][name])[None] if self.dims == 3 else None
        return torch.from_numpy(transporter_keypoints(self.model, np.asarray(obs["rgb"][name])[None], depth,
                                                      self.cam, self.dims)[0])
