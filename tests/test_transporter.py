"""The Transporter keypoint autoencoder (the keypoint paper's baseline): keypoints follow what moves."""

import json

import numpy as np
import pytest
import torch

from vismpc.errors import ConfigError
from vismpc.methods.transporter.model import Transporter, TransporterConfig, gaussian_maps, transporter_loss


def blob_video(n: int, rng: np.random.Generator, size: int = 32) -> tuple[torch.Tensor, np.ndarray]:
    """n frames `[n,3,size,size]`: a bright 5x5 blob at random positions on a fixed textured background."""
    bg = np.random.default_rng(0).uniform(0.1, 0.3, (3, size, size)).astype(np.float32)
    centres = rng.integers(4, size - 4, (n, 2))
    frames = np.repeat(bg[None], n, 0)
    for i, (r, c) in enumerate(centres):
        frames[i, :, r - 2:r + 3, c - 2:c + 3] = [[[0.95]], [[0.9]], [[0.2]]]
    return torch.from_numpy(frames), centres


def test_gaussian_maps_peak_at_the_keypoint():
    maps = gaussian_maps(torch.tensor([[[2.0, 5.0]]]), 8, 8, 0.1)
    assert maps.shape == (1, 1, 8, 8) and maps[0, 0, 2, 5] == 1.0 and maps[0, 0].argmax() == 2 * 8 + 5


@pytest.mark.slow
def test_a_tiny_transporter_puts_its_keypoint_on_the_moving_blob():
    torch.manual_seed(0)
    cfg = TransporterConfig(height=32, width=32, keypoints=1, channels=(8, 16, 16), sigma=0.1)
    net = Transporter(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    first = None
    for _ in range(300):
        source, _ = blob_video(16, rng)
        target, _ = blob_video(16, rng)
        loss = transporter_loss(net, source, target)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first
    net.eval()
    frames, centres = blob_video(64, np.random.default_rng(1))
    with torch.no_grad():
        kp = net.keypoints(frames)[:, 0].numpy() * 31  # [64,2] pixels
    offset = kp - centres  # an unsupervised keypoint sits at some fixed place on the object, not its centre
    assert np.linalg.norm(offset.mean(0)) < 5.0  # on or beside the 5x5 blob
    spread = np.median(np.linalg.norm(offset - offset.mean(0), axis=1))
    assert spread < 2.0, spread  # ... and the same place wherever the blob is
    assert np.corrcoef(kp[:, 0], centres[:, 0])[0, 1] > 0.9 and np.corrcoef(kp[:, 1], centres[:, 1])[0, 1] > 0.9


def test_transporter_config_checks():
    with pytest.raises(ConfigError, match="multiples of 4"):
        TransporterConfig(height=30, width=32)
    with pytest.raises(ConfigError, match="keypoints >= 1"):
        TransporterConfig(keypoints=0)


# ---- Transporter 2D / 3D: the frozen Transporter's keypoints as the dynamics' latent state ----------------
SMALL = {"height": 32, "width": 32}


@pytest.fixture(scope="module")
def tiny_transporter(tmp_path_factory):
    """A tiny dataset and a tiny Transporter trained on it through the shared trainer."""
    from vismpc.data.collect import collect
    from vismpc.methods.transporter.model import PRESETS, train_transporter

    tmp = tmp_path_factory.mktemp("transporter")
    store = collect("top-down", tmp / "d.zarr", episodes=6, length=10, env_overrides=SMALL, progress=False)
    training = PRESETS.make("small", {"train.steps": 40, "train.eval_every": 20, "train.batch_size": 8,
                                      "model.eval_pairs": 8, "train.device": "cpu", "train.precision": "fp32"})
    train_transporter(tmp / "d.zarr", tmp / "transporter", training, progress=False)
    return store, tmp / "transporter", tmp


@pytest.mark.slow
def test_transporter_keypoints_are_image_points_and_world_points_on_the_table(tiny_transporter):
    from vismpc.envs.cameras import project
    from vismpc.methods.keypoints.keypoint_sets import camera_dict, dataset_transporter_keypoints
    from vismpc.methods.transporter.model import load_transporter

    store, path, _ = tiny_transporter
    model = load_transporter(path)
    kp2 = dataset_transporter_keypoints(model, store, 2, progress=False)
    kp3 = dataset_transporter_keypoints(model, store, 3, progress=False)
    assert kp2.shape == (store.n_steps, 6, 2) and kp3.shape == (store.n_steps, 6, 3)
    assert ((kp2 >= 0) & (kp2 <= 1)).all() and np.isfinite(kp3).all()
    # world points: on the table plane (z = 0) or on the box / pusher above it, inside the camera's view
    assert (kp3[..., 2] > -0.01).all() and (kp3[..., 2] < 0.12).all() and (np.abs(kp3[..., :2]) < 0.4).all()
    # ... and they project back onto the 2-D keypoints: one distribution, lifted with depth and the camera
    cam = camera_dict(store, "top")
    pix = project(kp3.reshape(-1, 3).astype(np.float64), np.array(cam["K"]), np.array(cam["world_from_camera"]))
    assert np.abs(pix[:, :2] - kp2.reshape(-1, 2) * 31).max() < 0.05


@pytest.mark.slow
def test_transporter_3d_needs_the_cameras_image_size(tiny_transporter):
    from vismpc.methods.keypoints.keypoint_sets import camera_dict, transporter_keypoints
    from vismpc.methods.transporter.model import load_transporter

    store, path, _ = tiny_transporter
    cam = camera_dict(store, "top")
    with pytest.raises(ConfigError, match="Transporter 3D: camera 'top' gives 16x16 images"):
        transporter_keypoints(load_transporter(path), np.zeros((1, 16, 16, 3), np.uint8), np.ones((1, 16, 16)), cam, 3)
    assert transporter_keypoints(load_transporter(path), np.zeros((1, 16, 16, 3), np.uint8), None, cam, 2).shape == \
        (1, 6, 2)  # 2-D keypoints: frames are resized to the Transporter's size


@pytest.mark.parametrize("name,method,dims", [("transporter2d", "Transporter 2D", 2),
                                              ("transporter3d", "Transporter 3D", 3)])
@pytest.mark.slow
def test_transporter_methods_train_the_dynamics_and_plan_with_mppi(tiny_transporter, name, method, dims):
    from vismpc.actions import ActionSpec
    from vismpc.control import MPCController, run_episode
    from vismpc.envs import make_env
    from vismpc.methods.keypoints.training import train_keypoint_method
    from vismpc.planning import MPPIConfig, MPPIPlanner
    from vismpc.registry import get_method

    store, path, tmp = tiny_transporter
    m = get_method(name)
    assert get_method(method) is m and m.config().transporter == ""
    sets = {"train.epochs": 2, "train.batch_size": 8, "model.hidden": [32, 32], "model.horizon": 2,
            "model.val_fraction": 0.34, "train.device": "cpu"}
    with pytest.raises(ConfigError, match="needs a trained Transporter"):
        m.train(tmp / "d.zarr", tmp / name, overrides=sets, progress=False)
    with pytest.raises(ConfigError, match="no trained Transporter there"):
        train_keypoint_method(store, method, tmp / "none", m.config(overrides=sets), transporter=tmp / "nowhere",
                              progress=False)
    result = m.train(tmp / "d.zarr", tmp / name, overrides={**sets, "transporter": str(path)}, progress=False)
    assert np.isfinite(result.metrics["val_loss"])
    config = json.loads((tmp / name / "dynamics" / "config.json").read_text())
    assert config["method"] == method and config["transporter"] == str(path) and config["n_keypoints"] == 6

    env = make_env("top-down", **SMALL)
    model = m.world_model(tmp / name, env)
    assert model.dynamics.dims == dims and model.encoder.dims == dims
    goal_obs, _ = env.reset(seed=5)
    goal = model.encode_goal(goal_obs)
    assert goal.shape == (dims * 6 + 2,) and torch.isfinite(goal).all()
    planner = MPPIPlanner(ActionSpec.from_space(env.action_space), MPPIConfig(samples=16, iterations=1, horizon=2),
                          seed=0)
    rec = run_episode(env, MPCController(model, m.default_cost(), planner, context=model.context), goal, 1, seed=0)
    assert len(rec.steps) == 1 and np.isfinite(rec.predicted_costs).all()
    pred = model.rollout(model.observe([goal_obs]), torch.zeros(4, 2, 2))
    assert pred.keypoints.shape == (4, 2, 6, dims)
    env.close()


@pytest.mark.slow
def test_transporter_dynamics_refuse_another_transporter(tiny_transporter):
    """The dynamics record the Transporter's weights digest: a retrained one under them is a clear error."""
    from vismpc.checkpoint import load_checkpoint, save_checkpoint
    from vismpc.envs import make_env
    from vismpc.errors import CheckpointError
    from vismpc.methods.keypoints.dynamics import DynamicsConfig, DynamicsTraining
    from vismpc.methods.keypoints.training import train_keypoint_method
    from vismpc.methods.keypoints.world import KeypointModelFactory
    from vismpc.train import TrainConfig

    store, path, tmp = tiny_transporter
    training = DynamicsTraining(DynamicsConfig(hidden=(32, 32), horizon=2, val_fraction=0.34),
                                TrainConfig(epochs=1, batch_size=8, device="cpu"))
    paths = train_keypoint_method(store, "Transporter 3D", tmp / "t3d-pair", training, transporter=path,
                                  progress=False)
    assert paths["transporter"] == path and not (tmp / "t3d-pair" / "keypoints").exists()
    env = make_env("top-down", **SMALL)
    assert not KeypointModelFactory(paths["dynamics"], transporter=path).ground_truth
    KeypointModelFactory(paths["dynamics"], transporter=path)(env)
    tensors, config, _ = load_checkpoint(path)
    other = save_checkpoint(tmp / "other", {k: v + 0.01 if v.is_floating_point() else v for k, v in tensors.items()},
                            config, kind="transporter")
    with pytest.raises(CheckpointError, match="trained on other keypoints"):
        KeypointModelFactory(paths["dynamics"], transporter=other)(env)
    env.close()
