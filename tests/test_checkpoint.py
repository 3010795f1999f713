import json

import pytest
import torch

from vismpc.checkpoint import load_checkpoint, load_module, save_checkpoint
from vismpc.errors import CheckpointError


def build(config):
    return torch.nn.Sequential(torch.nn.Linear(config["n_in"], config["n_out"]))


def test_round_trip_and_errors(tmp_path):
    torch.manual_seed(0)
    net = build({"n_in": 3, "n_out": 2})
    path = save_checkpoint(tmp_path / "ck", net, {"n_in": 3, "n_out": 2}, kind="toy", meta={"metrics": {"loss": 0.5}})
    loaded, config, meta = load_module(path, build, kind="toy")
    x = torch.randn(4, 3)
    assert torch.equal(loaded(x), net(x)) and meta["metrics"]["loss"] == 0.5
    with pytest.raises(CheckpointError, match="expected 'other'"):
        load_checkpoint(path, kind="other")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing")
    (path / "config.json").write_text(json.dumps({"n_in": 4, "n_out": 2}))  # edited after the write
    with pytest.raises(CheckpointError, match="does not match meta.json"):
        load_module(path, build)
    wrong = save_checkpoint(tmp_path / "wrong", net, {"n_in": 4, "n_out": 2}, kind="toy")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_module(wrong, build)
    weights = wrong / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:20])
    with pytest.raises(CheckpointError, match="does not match meta.json"):
        load_checkpoint(wrong)
    meta = json.loads((wrong / "meta.json").read_text())
    meta.pop("files_sha256")  # a checkpoint without hashes: the weights are still checked when read
    (wrong / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(wrong)
    (path / "meta.json").write_text("{bad")
    with pytest.raises(CheckpointError, match="meta.json: corrupt JSON"):
        load_checkpoint(path)
