"""Training one keypoint method (GT-3D, DS, SDS, WDS, WSDS, SDS-2D, Transporter 2D / 3D) from an
episode store.

GT-3D: the simulator's 4 fixed object points -> dynamics. The descriptor methods: reference
descriptors chosen by the method (keypoint_sets.py), localised in every frame with the descriptor
network, then the dynamics (with eq. 3's latent map for WDS/WSDS). SDS-2D localises them in the
image plane only (`[K,2]`, no depth) and trains the same dynamics with dims 2, without SE(2)
augmentation. Transporter 2D / 3D (the paper's baseline, Appendix 9.3): a frozen, trained
Transporter's 6 keypoints in every frame, image points `[6,2]` (as SDS-2D) or lifted to world
points `[6,3]` with depth (as DS), then the same dynamics. Everything trains through the shared
trainer.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vismpc.atomic import atomic_path, write_atomic
from vismpc.checkpoint import module_digest, weights_digest
from vismpc.config import Presets
from vismpc.data.store import EpisodeStore
from vismpc.data.windows import original_episodes
from vismpc.errors import ConfigError
from vismpc.methods.keypoints.dynamics import (
    PRESETS,
    DynamicsTraining,
    TrajectoryArrays,
    gt3d_arrays,
    train_dynamics,
)
from vismpc.methods.keypoints.keypoint_sets import (
    METHODS,
    KeypointSetConfig,
    ReferenceDescriptors,
    build_reference_descriptors,
    dataset_keypoints,
    dataset_transporter_keypoints,
    keypoint_dims,
)

TRANSPORTER_METHODS = {"Transporter 2D": 2, "Transporter 3D": 3}  # method -> keypoint dims
KEYPOINT_METHODS = ("GT-3D", "DS", "SDS", "WDS", "WSDS", "SDS-2D", *TRANSPORTER_METHODS)


@dataclass(frozen=True)
class TransporterDynamicsTraining(DynamicsTraining):
    """What `vismpc train transporter2d|transporter3d` runs: the dynamics and trainer settings of the
    keypoint methods plus the frozen Transporter's checkpoint folder (`vismpc train transporter`;
    `--set transporter=PATH`)."""

    transporter: str = ""


TRANSPORTER_PRESETS = Presets(TransporterDynamicsTraining(), PRESETS.presets)


def selected_keypoints(store: EpisodeStore, net, method: str, eta: float, config: KeypointSetConfig,
                       camera: str | None, cache_dir: Path, progress: bool = True
                       ) -> tuple[ReferenceDescriptors, np.ndarray]:
    """Reference descriptors and dataset keypoints `[N,K,3]` (`[N,K,2]` for SDS-2D) of a method's
    selection. DS/WDS and SDS/WSDS share a selection (same seed), so each is computed once and
    cached in cache_dir."""
    folder = Path(cache_dir) / f"keypoints-{METHODS[method][0]}{'' if keypoint_dims(method) == 3 else '-2d'}"
    # everything the selection depends on: another dataset, descriptor network, eta, selection
    # config or camera is a cache miss (the cache is rebuilt), never a stale hit
    chosen = {k: v for k, v in asdict(config).items() if not (k == "selection" and v == "confidence")}
    key = {"dataset": store.fingerprint(), "descriptors": module_digest(net), "eta": float(eta),
           "config": json.loads(json.dumps(chosen)), "camera": camera}  # (the default selection: keys as before)
    if (folder / "model.safetensors").exists() and (folder / "keypoints.npy").exists():
        meta = json.loads((folder / "meta.json").read_text())
        if meta.get("cache_key") == key:
            return ReferenceDescriptors.load(folder), np.load(folder / "keypoints.npy", allow_pickle=False)
    ref = build_reference_descriptors(net, store, camera or store.camera_names[0], method, eta, config,
                                      progress=progress)
    kp, _ = dataset_keypoints(net, store, ref, progress=progress)
    with atomic_path(folder / "keypoints.npy") as tmp:
        np.save(tmp, kp.astype(np.float32), allow_pickle=False)
    ref.save(folder, meta={"dataset": store.fingerprint(), "cache_key": key})  # the meta last: the commit
    return ref, kp


def transporter_arrays(store: EpisodeStore, transporter: str | Path, dims: int, progress: bool = True,
                       cache_dir: Path | None = None) -> TrajectoryArrays:
    """The Transporter baselines' data: the frozen Transporter at `transporter` localises its
    keypoints in every frame (`[N,K,2]` image points for dims 2, `[N,K,3]` world points for dims 3),
    with the pusher x-y and the actions. With `cache_dir` they are kept there, keyed on the dataset,
    the Transporter's weights and dims, so a rerun with a finished dynamics does not localise again."""
    from vismpc.methods.transporter.model import load_transporter

    if not (Path(transporter) / "model.safetensors").exists():
        raise ConfigError(f"{transporter}: no trained Transporter there (`vismpc train transporter --data ... "
                          f"--out {transporter}`)")
    key = {"dataset": store.fingerprint(), "transporter_sha256": weights_digest(transporter), "dims": dims}
    folder = None if cache_dir is None else Path(cache_dir) / f"keypoints-transporter-{dims}d"
    if folder is not None and (folder / "meta.json").exists():
        try:
            if json.loads((folder / "meta.json").read_text()).get("cache_key") == key:
                return keypoint_arrays(store, np.load(folder / "keypoints.npy", allow_pickle=False))
        except (OSError, ValueError):  # a damaged cache is rebuilt
            pass
    kp = dataset_transporter_keypoints(load_transporter(transporter), store, dims, progress)
    if folder is not None:
        with atomic_path(folder / "keypoints.npy") as tmp:
            np.save(tmp, kp.astype(np.float32), allow_pickle=False)
        write_atomic(folder / "meta.json", json.dumps({"cache_key": key}) + "\n")  # the meta last: the commit
    return keypoint_arrays(store, kp)


def keypoint_arrays(store: EpisodeStore, keypoints: np.ndarray) -> TrajectoryArrays:
    """The dynamics' data: per-frame keypoints `[N,K,dims]` of `store` with its pusher x-y and actions."""
    return TrajectoryArrays(keypoints.astype(np.float32), store.array("robot")[:, :2].astype(np.float32),
                            store.array("action").astype(np.float32), np.asarray(store.episode_ends),
                            store.fingerprint(), original_episodes=original_episodes(store))


def train_keypoint_method(store: EpisodeStore, method: str, folder: str | Path, training: DynamicsTraining,
                          net=None, eta: float = 1.0, keypoints: KeypointSetConfig | None = None,
                          camera: str | None = None, progress: bool = True, overwrite: bool = False,
                          descriptors: str | Path | None = None, transporter: str | Path | None = None) -> dict:
    """Picks a method's reference descriptors (not GT-3D), localises them in every frame, trains the
    dynamics and saves both under `folder` (`folder/keypoints`, `folder/dynamics`); returns the paths.
    The keypoints are staged and moved into place only when the dynamics trained on them has
    finished, and the dynamics records their digest (checked at load: `KeypointModelFactory`).
    `descriptors` (the network's checkpoint path) is recorded so the folder rebuilds its world model;
    without a `camera`, the one a warp-trained network (descriptors2d) was trained on, else the first.
    Transporter 2D / 3D need `transporter` (a trained Transporter's folder) instead of a descriptor
    network; the dynamics records its path and weights' digest (no `keypoints` folder)."""
    if method not in KEYPOINT_METHODS:
        raise ConfigError(f"unknown method {method!r}: choose from {', '.join(KEYPOINT_METHODS)}")
    folder = Path(folder)
    paths = {"dynamics": folder / "dynamics", "keypoints": folder / "keypoints"}
    link = {}  # learned keypoints: the dynamics records which keypoints it was trained on
    if method in TRANSPORTER_METHODS:
        if not transporter:
            raise ConfigError(f"method {method} needs a trained Transporter (`vismpc train transporter`, then "
                              f"--set transporter=PATH)")
        dims = TRANSPORTER_METHODS[method]
        data = transporter_arrays(store, transporter, dims, progress, cache_dir=folder.parent)
        train_dynamics(data, paths["dynamics"], training, "identity", progress=progress, overwrite=overwrite,
                       extra_config={"method": method, "transporter": str(transporter),
                                     "transporter_sha256": weights_digest(transporter)}, dims=dims)
        return {"dynamics": paths["dynamics"], "transporter": Path(transporter)}
    if method == "GT-3D":
        data, latent_map = gt3d_arrays(store), "identity"
    else:
        if net is None:
            raise ConfigError(f"method {method} needs a descriptor network (--descriptors)")
        if camera is None and descriptors is not None and (Path(descriptors) / "config.json").exists():
            camera = json.loads((Path(descriptors) / "config.json").read_text()).get("camera")
        ref, kp = selected_keypoints(store, net, method, eta, keypoints or KeypointSetConfig(), camera, folder.parent,
                                     progress)
        staged = folder / ".keypoints.staged"  # moved to keypoints/ once the dynamics has finished on it
        ref.save(staged, meta={"dataset": store.fingerprint()})
        link = {"keypoints_sha256": weights_digest(staged)}
        data = keypoint_arrays(store, kp)
        latent_map = METHODS[method][1]
    train_dynamics(data, paths["dynamics"], training, latent_map, progress=progress, overwrite=overwrite,
                   extra_config={"method": method, **({"descriptors": str(descriptors)} if descriptors else {}),
                                 **link}, dims=keypoint_dims(method))
    if link:  # a stop before this point leaves the old pair (or none) in place: never new keypoints, old dynamics
        _replace_folder(folder / ".keypoints.staged", paths["keypoints"])
    return paths


def _replace_folder(new: Path, dest: Path) -> None:
    """Puts folder `new` at `dest`, replacing what is there (old one moved aside, then removed)."""
    old = dest.with_name(f".{dest.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if dest.exists():
        os.replace(dest, old)
    os.replace(new, dest)
    shutil.rmtree(old, ignore_errors=True)
