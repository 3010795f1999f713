"""Rewrites schema-1 checkpoint folders (vismpc before the shared trainer) as schema 2, in place.

Schema 2 splits the model config from the training settings (`config.json` is `{"model": ...}`
for video and dynamics, `{"net": ..., "loss": ...}` for descriptors) and records file hashes in
meta.json. Weights are not touched. Usage:

    .venv/bin/python scripts/migrate_checkpoints.py assets/demo/sna-angled assets/demo/top-down-sds/*
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from vismpc.checkpoint import SCHEMA_VERSION, _sha256, _write_json
from vismpc.methods.keypoints.descriptors import DescriptorLossConfig
from vismpc.methods.keypoints.dynamics import DynamicsConfig
from vismpc.methods.video.model import VideoConfig


def _keep(cls, d: dict) -> dict:
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in d.items() if k in names}


def migrate(folder: Path) -> str:
    meta = json.loads((folder / "meta.json").read_text())
    if meta.get("schema_version") == SCHEMA_VERSION:
        return "already schema 2"
    config = json.loads((folder / "config.json").read_text())
    kind = meta.get("kind")
    if kind == "video":
        config = {"model": _keep(VideoConfig, config), "dataset": meta.get("dataset", "")}
    elif kind == "descriptors":
        config = {"net": config["net"], "loss": _keep(DescriptorLossConfig, config["train"])}
    elif kind == "dynamics":
        model = _keep(DynamicsConfig, {**config["training"], "hidden": config["hidden"],
                                       "history": config["history"], "relative": config["relative"]})
        config = {"model": model, **{k: config[k] for k in ("n_keypoints_in", "n_keypoints", "latent_map",
                                                           "action_dim")}, "method": meta.get("method", "")}
    elif kind != "keypoints":
        raise SystemExit(f"{folder}: unknown checkpoint kind {kind!r}")
    _write_json(folder / "config.json", config)
    meta = {**meta, "schema_version": SCHEMA_VERSION,
            "files_sha256": {n: _sha256(folder / n) for n in ("model.safetensors", "config.json")}}
    _write_json(folder / "meta.json", meta)
    return f"{kind}: migrated"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+", type=Path)
    for folder in p.parse_args().folders:
        print(f"{folder}: {migrate(folder)}")


if __name__ == "__main__":
    main()
