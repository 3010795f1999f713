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
    (path / "config.json").write_text(json.dumps({"n_in": 4, "n_out": 2}))
    with pytest.raises(CheckpointError, match="do not fit"):
        load_module(path, build)
    weights = path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:20])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(path)
    (path / "meta.json").write_text("{bad")
    with pytest.raises(CheckpointError, match="meta.json: corrupt JSON"):
        load_checkpoint(path)
