"""The method registry: every built-in method is reachable by name, and a new method is one recipe
plus one `register` call (the README's contributor recipe, followed here for a toy method)."""

from dataclasses import dataclass, field

import numpy as np
import pytest
import torch
from torch import nn

from vismpc.config import Presets
from vismpc.errors import ConfigError
from vismpc.registry import METHODS, Method, get_method, method_names, register
from vismpc.train import TrainConfig, train


def test_builtin_methods_and_their_presets():
    names = method_names()
    assert {"dna", "sna", "sna_all", "descriptors", "gt3d", "ds", "sds", "wds", "wsds"} <= set(names)
    assert get_method("GT-3D") is get_method("gt3d")
    sna = get_method("sna").config("cpu", {"train.steps": 7})
    assert sna.model.model == "sna" and sna.train.steps == 7 and sna.train.precision == "auto"
    assert get_method("sds").config().train.epochs == 120 and get_method("sds").inputs == ("descriptors",)
    with pytest.raises(ConfigError, match="fixed by the method"):
        get_method("dna").config(None, {"model.model": "sna"})
    with pytest.raises(ConfigError, match="vismpc train dna"):
        get_method("video")


# ---- a new method, as the README says: a config, a recipe, one registration ------------------------
@dataclass(frozen=True)
class LineConfig:
    slope: float = 2.0
    points: int = 64


@dataclass(frozen=True)
class LineTraining:
    model: LineConfig = field(default_factory=LineConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(steps=200, batch_size=16, lr=0.05))


class LineRecipe:
    """Fits y = slope * x with one linear layer."""

    kind, select, fingerprint = "line", "val_mse", "synthetic"

    def __init__(self, config: LineConfig):
        self.config = config
        self.x = torch.linspace(-1, 1, config.points)[:, None]

    def build(self):
        return nn.Linear(1, 1)

    def steps_per_epoch(self, batch_size):
        return self.config.points // batch_size

    def batch(self, ctx):
        return self.x[torch.as_tensor(ctx.shard(ctx.epoch_batch(self.config.points)))]

    def loss(self, model, x, ctx):
        loss = ((model(x) - self.config.slope * x) ** 2).mean()
        return loss, {}

    def evaluate(self, model, log, step):
        return {"val_mse": float(((model(self.x) - self.config.slope * self.x) ** 2).mean())}

    def checkpoint_config(self):
        return {"model": {"slope": self.config.slope}}


def test_a_new_method_is_one_recipe_and_one_registration(tmp_path):
    def train_line(data, out, cfg, inputs, progress, overwrite):
        return train(LineRecipe(cfg.model), out, cfg.train, progress=progress, overwrite=overwrite)

    register(Method("line", "toy", "fits a line", Presets(LineTraining(), {"quick": {"train.steps": 150}}),
                    "quick", train_line))
    try:
        result = get_method("line").train(tmp_path / "unused", tmp_path / "line", overrides={"model.slope": -3.0},
                                          progress=False)
        assert result.metrics["val_mse"] < 1e-3 and result.meta["training"]["steps"] == 150
        weight = __import__("safetensors.torch", fromlist=["load_file"]).load_file(
            str(result.path / "model.safetensors"))["weight"]
        assert np.isclose(float(weight), -3.0, atol=0.05)
        with pytest.raises(ConfigError, match="registered twice"):
            register(METHODS["line"])
    finally:
        METHODS.pop("line", None)


@pytest.mark.slow
def test_a_keypoint_method_trains_from_the_cli_and_becomes_a_world_model(tmp_path):
    """`vismpc train descriptors`, then `vismpc train sds --descriptors`, then the registry's world model."""
    import os
    import subprocess
    import sys

    from vismpc.data.collect import collect
    from vismpc.envs import make_env
    from vismpc.envs.wrappers import current_observation

    collect("top-down", tmp_path / "d.zarr", episodes=4, length=12, seed=0, progress=False,
            env_overrides={"height": 32, "width": 32})
    env_vars = {**os.environ, "OMP_NUM_THREADS": "1"}
    base = [sys.executable, "-m", "vismpc", "train"]
    subprocess.run([*base, "descriptors", "--data", str(tmp_path / "d.zarr"), "--out", str(tmp_path / "desc"),
                    "--steps", "20", "--set", "loss.val_pairs=8", "--device", "cpu"], env=env_vars, check=True,
                   capture_output=True)
    done = subprocess.run([*base, "sds", "--data", str(tmp_path / "d.zarr"), "--out", str(tmp_path / "sds"),
                           "--descriptors", str(tmp_path / "desc"), "--epochs", "2", "--set", "model.horizon=3",
                           "--device", "cpu"], env=env_vars, check=True, capture_output=True, text=True)
    assert "wrote" in done.stdout and "2 epochs" in done.stdout
    env = make_env("top-down", height=32, width=32)
    env.reset(seed=0)
    model = get_method("sds").world_model(tmp_path / "sds", env)
    state = model.observe([current_observation(env)])
    pred = model.rollout(state, torch.zeros(3, 4, 2))
    assert pred.latents.shape[:2] == (3, 4) and torch.isfinite(pred.latents).all()
