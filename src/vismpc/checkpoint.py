"""Checkpoints: a folder with `model.safetensors`, `config.json` and `meta.json`. Never unpickles.

meta.json holds the schema version, the checkpoint kind (e.g. "descriptors", "dynamics"), the
vismpc version, the dataset fingerprint, metrics, how it was trained (`training`, see vismpc.train)
and the SHA-256 of the other two files; it is written last, so loading detects a folder whose files
come from two different writes. Loading checks schema, kind and hashes and fails with a
CheckpointError naming the file.

A config's `dataset` path is as the trainer was given it (relative to the folder it ran in); meta.json
also records where that is (`dataset_location`: absolute, and relative to the checkpoint folder),
so `checkpoint_dataset` finds the dataset from any working directory, and after the checkpoint and
its dataset moved together.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path

import torch
from safetensors.torch import load_file
from safetensors.torch import save as save_tensors

from vismpc import __version__
from vismpc.atomic import atomic_path
from vismpc.errors import CheckpointError, DatasetError

SCHEMA_VERSION = 2  # 2: config.json is {'model': ..., ...} with strict keys; meta.json holds file hashes


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def save_checkpoint(path: str | Path, tensors: dict[str, torch.Tensor] | torch.nn.Module, config: dict,
                    kind: str, meta: dict | None = None) -> Path:
    """Writes tensors (or a module's state_dict), its JSON config and meta (`vismpc.atomic`): all three
    are written to temporary files first and renamed into place only once all are complete, meta last,
    so a full disk is one WriteError naming the file and leaves the folder's old checkpoint whole."""
    path = Path(path)
    if isinstance(tensors, torch.nn.Module):
        tensors = tensors.state_dict()
    weights = save_tensors({k: v.detach().to("cpu").contiguous() for k, v in tensors.items()})  # in memory
    config_text = json.dumps(json.loads(json.dumps(config)), indent=2).encode()
    files = {"model.safetensors": hashlib.sha256(weights).hexdigest(),
             "config.json": hashlib.sha256(config_text).hexdigest()}
    meta = {**(meta or {}), **dataset_location(config.get("dataset"), path)}
    meta_text = json.dumps({"schema_version": SCHEMA_VERSION, "kind": kind, "vismpc_version": __version__,
                            **json.loads(json.dumps(meta)), "files_sha256": files}, indent=2).encode()
    # renamed in the reverse order of entry: the weights, the config, then meta.json (the commit)
    with (atomic_path(path / "meta.json") as meta_tmp, atomic_path(path / "config.json") as config_tmp,
          atomic_path(path / "model.safetensors") as weights_tmp):
        weights_tmp.write_bytes(weights)
        config_tmp.write_bytes(config_text)
        meta_tmp.write_bytes(meta_text)
    return path


def dataset_location(dataset, folder: Path) -> dict:
    """meta.json's `dataset_location` for a config's `dataset` path (none for no path): the absolute
    path and the path relative to the checkpoint `folder` (where one exists)."""
    if not isinstance(dataset, (str, Path)) or not str(dataset):
        return {}
    absolute = Path(dataset).resolve()
    try:
        relative = os.path.relpath(absolute, Path(folder).resolve())
    except ValueError:  # another drive
        relative = None
    return {"dataset_location": {"absolute": str(absolute), "from_checkpoint": relative}}


def checkpoint_dataset(path: str | Path) -> Path | None:
    """The dataset a checkpoint was trained on, wherever this process runs: beside the checkpoint as
    recorded, at its absolute path, as given to the trainer (from here), or, for checkpoints recorded
    before `dataset_location`, relative to a folder above the checkpoint (the same fingerprint). None
    if the config records no dataset; a one-line DatasetError naming the cause if it is not found."""
    path = Path(path)
    recorded = _read_json(path / "config.json").get("dataset")
    if not isinstance(recorded, str) or not recorded:
        return None
    meta = load_checkpoint_meta(path)
    where = meta.get("dataset_location") or {}
    located = [path / where["from_checkpoint"]] if where.get("from_checkpoint") else []
    located += [Path(where["absolute"])] if where.get("absolute") else []
    for candidate in [*located, Path(recorded)]:
        if candidate.exists():
            return candidate
    if not where and not Path(recorded).is_absolute():
        for folder in path.resolve().parents:
            if (folder / recorded).exists() and _fingerprint(folder / recorded) == meta.get("dataset_fingerprint"):
                return folder / recorded
    said = where.get("absolute") or f"{recorded} (relative to the folder it was trained from, not recorded)"
    raise DatasetError(f"{path}: its dataset {said} is not found from {Path.cwd()} (moved or deleted?)")


def _fingerprint(dataset: Path) -> str | None:
    from vismpc.data.store import EpisodeStore
    from vismpc.errors import VismpcError

    try:
        return EpisodeStore.open(dataset).fingerprint()
    except (OSError, ValueError, VismpcError):
        return None


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise CheckpointError(f"{path}: missing; not a vismpc checkpoint") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: corrupt JSON ({exc})") from exc


def load_checkpoint_meta(path: str | Path, kind: str | None = None) -> dict:
    """meta.json of a checkpoint folder, its schema version and (if given) kind checked."""
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: no such checkpoint folder")
    meta = _read_json(path / "meta.json")
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise CheckpointError(f"{path}/meta.json: schema version {meta.get('schema_version')!r}, "
                              f"this vismpc reads {SCHEMA_VERSION}")
    if kind is not None and meta.get("kind") != kind:
        raise CheckpointError(f"{path}: a {meta.get('kind')!r} checkpoint, expected {kind!r}")
    return meta


def weights_digest(path: str | Path) -> str | None:
    """The SHA-256 of a checkpoint's weights, from its meta.json (None if it records none)."""
    return load_checkpoint_meta(path).get("files_sha256", {}).get("model.safetensors")


def module_digest(module: torch.nn.Module) -> str:
    """A SHA-256 of a module's parameters and buffers (names, shapes, values): keys caches on a network."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()


def load_checkpoint(path: str | Path, kind: str | None = None,
                    device: str | torch.device = "cpu") -> tuple[dict[str, torch.Tensor], dict, dict]:
    """Returns (tensors, config, meta); checks schema version, the kind (if given) and file hashes."""
    path = Path(path)
    meta = load_checkpoint_meta(path, kind)
    config = _read_json(path / "config.json")
    weights = path / "model.safetensors"
    if not weights.is_file():
        raise CheckpointError(f"{weights}: missing")
    for name, digest in meta.get("files_sha256", {}).items():
        if _sha256(path / name) != digest:
            raise CheckpointError(f"{path / name}: does not match meta.json (an interrupted or mixed write); "
                                  f"retrain or restore this checkpoint")
    try:
        tensors = load_file(str(weights), device=str(device))
    except Exception as exc:  # safetensors raises its own error types on bad headers/truncation
        raise CheckpointError(f"{weights}: corrupt or truncated ({type(exc).__name__}: {exc})") from exc
    return tensors, config, meta


def load_module(path: str | Path, build: Callable[[dict], torch.nn.Module], kind: str | None = None,
                device: str | torch.device = "cpu") -> tuple[torch.nn.Module, dict, dict]:
    """Builds a module from the checkpoint's config with `build(config)` and loads its weights
    strictly. The config is first built on the meta device (no memory) and its parameter shapes
    checked against the weights, so a config that does not fit them (e.g. huge widths) fails
    before anything is allocated."""
    tensors, config, meta = load_checkpoint(path, kind, device)
    with torch.device("meta"):
        shapes = {k: tuple(v.shape) for k, v in build(config).state_dict().items()}
    stored = {k: tuple(v.shape) for k, v in tensors.items()}
    if shapes != stored:
        diff = sorted(set(shapes) ^ set(stored)) or [k for k in shapes if shapes[k] != stored[k]]
        k = diff[0]
        raise CheckpointError(f"{path}: the weights in model.safetensors do not fit config.json ({k}: model "
                              f"{shapes.get(k, 'absent')}, weights {stored.get(k, 'absent')})")
    module = build(config).to(device)
    try:
        module.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}/model.safetensors: weights do not fit the model in config.json "
                              f"({str(exc).splitlines()[0]})") from exc
    return module, config, meta


def load_model(path: str | Path, model_cls: type, config_cls: type, kind: str,
               device: str | torch.device = "cpu") -> torch.nn.Module:
    """`model_cls(config)` from a checkpoint whose config.json holds `{"model": config_cls fields}`,
    weights loaded strictly, in eval mode, the checkpoint's meta as `.meta`."""
    from vismpc.config import from_dict

    model, _, meta = load_module(path, lambda d: model_cls(from_dict(config_cls, d.get("model", {}),
                                                                     f"{path}/config.json model")),
                                 kind=kind, device=device)
    model.meta = meta
    return model.eval()
