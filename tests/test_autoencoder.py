"""The keypoint paper's Autoencoder baseline: a conv autoencoder trained jointly with the keypoint
dynamics on its latent (eq. 1 + reconstruction), planned with the keypoint world model."""

import json

import numpy as np
import pytest
import torch

from vismpc.data.collect import collect
from vismpc.errors import ConfigError, DatasetError
from vismpc.methods.autoencoder.model import (
    Autoencoder,
    AutoencoderConfig,
    AutoencoderRecipe,
    autoencoder_loss,
    load_autoencoder,
)
from vismpc.methods.keypoints.dynamics import DynamicsConfig
from vismpc.registry import get_method

SIZE = {"height": 16, "width": 16}
TINY = {"model.height": 16, "model.width": 16, "model.filters": [8, 8, 8, 16, 16, 16],
        "model.dynamics.hidden": [64, 64], "model.dynamics.horizon": 3, "model.dynamics.val_fraction": 0.25,
        "model.eval_windows": 16, "train.steps": 150, "train.batch_size": 8, "train.eval_every": 50,
        "train.device": "cpu"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("ae") / "d.zarr"
    collect("top-down", path, episodes=4, length=10, env_overrides=SIZE, progress=False)
    return path


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("ae_model") / "autoencoder"
    return get_method("autoencoder").train(dataset, out, overrides=TINY, progress=False), out


def test_the_paper_architecture_maps_64x64_frames_to_a_64_d_latent_and_back():
    model = Autoencoder(AutoencoderConfig())
    convs = [m for m in model.encoder.convs if isinstance(m, torch.nn.Conv2d)]
    assert [c.kernel_size[0] for c in convs] == [3, 4, 3, 4, 4, 4]
    assert [c.stride[0] for c in convs] == [1, 2, 1, 2, 2, 2]
    assert [c.out_channels for c in convs] == [64, 64, 64, 128, 256, 256]
    deconvs = [m for m in model.decoder.deconvs if isinstance(m, torch.nn.ConvTranspose2d)]
    assert len(deconvs) == 4 and all(d.kernel_size == (4, 4) and d.stride == (2, 2) for d in deconvs)
    with torch.no_grad():
        z = model.encode(torch.rand(2, 5, 3, 64, 64))
        assert z.shape == (2, 5, 64)
        assert model.decoder(z[0]).shape == (5, 3, 64, 64)
        assert model.latents(torch.rand(3, 3, 64, 64), torch.zeros(3, 2)).shape == (3, 66)
    assert model.dynamics.dims == 1 and model.dynamics.latent_dim == 66


def test_the_initial_encoder_keeps_different_frames_apart():
    """A small object on a shared background must change the code at init, or the decoder learns the
    mean image first and the encoder never separates the frames (torch's default init: ~1%)."""
    torch.manual_seed(0)
    frames = torch.full((8, 3, 64, 64), 0.7)
    for k in range(8):  # one white 12x12 "box" per frame, at another place each time
        frames[k, :, 6 + 6 * k:18 + 6 * k, 10 + 4 * k:22 + 4 * k] = 1.0
    spread = {}
    for init in ("kaiming", "torch"):
        with torch.no_grad():
            z = Autoencoder(AutoencoderConfig(filters=(16, 16, 16, 32, 64, 64), init=init)).encode(frames)
        spread[init] = float((z - z.mean(0)).norm(dim=1).mean() / z.mean(0).norm())
    assert spread["kaiming"] > 0.05 and spread["kaiming"] > 4 * spread["torch"], spread


@pytest.mark.slow
def test_config_checks_give_one_line_errors(dataset):
    with pytest.raises(ConfigError, match="multiples of 16"):
        AutoencoderConfig(height=24, width=32)
    with pytest.raises(ConfigError, match="init: 'kaiming' or 'torch'"):
        AutoencoderConfig(init="xavier")
    with pytest.raises(ConfigError, match="six positive"):
        AutoencoderConfig(filters=(8, 8, 8))
    with pytest.raises(ConfigError, match="augment=false"):
        AutoencoderConfig(dynamics=DynamicsConfig(augment=True))
    with pytest.raises(DatasetError, match="no camera 'nope'"):
        AutoencoderRecipe(dataset, AutoencoderConfig(camera="nope", height=16, width=16))
    with pytest.raises(DatasetError, match="no training window"):
        AutoencoderRecipe(dataset, AutoencoderConfig(height=16, width=16, dynamics=DynamicsConfig(augment=False,
                                                                                                  horizon=20)))
    assert get_method("autoencoder").config("cpu").model.filters == (16, 16, 16, 32, 64, 64)
    assert get_method("autoencoder").config("paper").model.filters == (64, 64, 64, 128, 256, 256)


@pytest.mark.slow
def test_joint_training_lowers_the_held_out_loss(dataset, trained):
    """eq. 1 + reconstruction, trained jointly through the shared trainer: the held-out joint loss of
    the trained model is well below that of the model as built (same seed, same windows)."""
    result, out = trained
    cfg = get_method("autoencoder").config(overrides=TINY)
    recipe = AutoencoderRecipe(dataset, cfg.model, cfg.train.seed)
    with torch.random.fork_rng():
        torch.manual_seed(cfg.train.seed)
        before = recipe.build().eval()
    after = load_autoencoder(out)
    with torch.no_grad():
        batch = recipe.windows(recipe.val_starts, torch.device("cpu"))
        (t0, e0, r0), (t1, e1, r1) = autoencoder_loss(before, *batch), autoencoder_loss(after, *batch)
    assert torch.isfinite(torch.stack([t0, t1, e0, e1])).all()
    assert float(t1) < 0.6 * float(t0) and float(r1) < float(r0), (t0, t1, e0, e1, r0, r1)
    history = [h["val_loss"] for h in result.meta["training"]["history"]]
    assert history[-1] < history[0] and set(result.metrics) >= {"val_loss", "val_eq1", "val_reconstruction"}
    assert after.config.camera == "top" and json.loads((out / "meta.json").read_text())["kind"] == "autoencoder"


@pytest.mark.slow
def test_the_autoencoder_world_model_plans_with_mppi_on_the_latent_l2(trained):
    from vismpc.actions import ActionSpec
    from vismpc.control import MPCController, run_episode
    from vismpc.envs import make_env
    from vismpc.methods.keypoints.world import KeypointLatentCost, KeypointWorldModel
    from vismpc.planning import MPPIConfig, MPPIPlanner

    _, out = trained
    method = get_method("autoencoder")
    env = make_env("top-down", **SIZE)
    model = method.world_model(out, env)
    assert isinstance(model, KeypointWorldModel) and isinstance(method.default_cost(), KeypointLatentCost)
    goal_obs, _ = env.reset(seed=5)
    goal = model.encode_goal(goal_obs)
    assert goal.shape == (66,) and torch.isfinite(goal).all()
    pred = model.rollout(model.observe([goal_obs]), torch.zeros(4, 3, 2))
    assert pred.latents.shape == (4, 3, 66) and pred.keypoints.shape == (4, 3, 64, 1)
    cost = method.default_cost()(pred, goal)
    assert cost.shape == (4,) and torch.isfinite(cost).all()
    planner = MPPIPlanner(ActionSpec.from_space(env.action_space), MPPIConfig(samples=16, iterations=1, horizon=3),
                          seed=0)
    from vismpc.methods.keypoints.viz import episode_overlay

    overlay = episode_overlay(model, env.camera_params()[0])  # its GIF: image | decoded now | plan's end | goal
    rec = run_episode(env, MPCController(model, method.default_cost(), planner, context=model.context), goal, 2,
                      seed=0, hooks=[overlay])
    assert len(rec.steps) == 2 and np.isfinite(rec.predicted_costs).all()
    frames = overlay.frames
    assert frames.shape == (3, 64, 4 * 64 + 6, 3) and frames.dtype == np.uint8  # 2 plans + the end, 4x upscaled
    decoded = frames[0, :, 66:130]
    assert decoded.std() > 0 and not np.array_equal(decoded, frames[0, :, :64])  # a decoding, not the image
    env.close()


def test_ridge_probe_r2_is_one_for_a_linear_target_and_near_zero_for_noise():
    from vismpc.metrics import ridge_r2

    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 8))
    y = x @ rng.normal(size=(8, 2)) + 0.3
    assert ridge_r2(x[:200], y[:200], x[200:], y[200:], alpha=1e-6).min() > 0.999
    noise = rng.normal(size=(400, 2))
    assert ridge_r2(x[:200], noise[:200], x[200:], noise[200:]).max() < 0.1


def test_evaluation_reports_linear_probes_of_the_object_from_the_latent(tmp_path):
    path = tmp_path / "d.zarr"
    collect("top-down", path, episodes=8, length=10, env_overrides=SIZE, progress=False)
    cfg = AutoencoderConfig(height=16, width=16, filters=(8, 8, 8, 16, 16, 16), eval_windows=8,
                            dynamics=DynamicsConfig(hidden=(32, 32), horizon=3, val_fraction=0.25, augment=False))
    recipe = AutoencoderRecipe(path, cfg)
    frames, test, targets = recipe.probe
    assert len(frames) == 20 and test.sum() == 10 and set(targets) == {"x", "y", "yaw"}
    with torch.no_grad():
        metrics = recipe.evaluate(recipe.build().eval(), None, 0)
    assert {"val_probe_x_r2", "val_probe_y_r2", "val_probe_yaw_r2"} <= set(metrics)
    assert all(np.isfinite(v) for v in metrics.values())
