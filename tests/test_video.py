"""DNA/SNA video predictors: shapes, eq. 4 wiring, overfitting a few sequences, train/load round trip."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from vismpc.errors import ConfigError
from vismpc.methods.video.model import (
    PRESETS,
    VideoConfig,
    VideoPredictor,
    VideoTraining,
    load_video_model,
    teacher_probability,
    train_video,
    video_loss,
)
from vismpc.metrics import psnr, ssim
from vismpc.nn.convlstm import ConvLSTMCell
from vismpc.nn.warp import point_distribution
from vismpc.train import TrainConfig


def tiny(model, **kw):
    return VideoConfig(model=model, height=16, width=16, channels=(4, 8), horizon=3, context=2, **kw)


def inputs(b=3, c=2, h=4, size=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    ctx = torch.rand(b, c, 3, size, size, generator=g)
    robot = torch.rand(b, c, 4, generator=g) * 0.1
    actions = (torch.rand(b, c - 1 + h, 2, generator=g) - 0.5) * 0.5
    dists = point_distribution(torch.tensor([[5.0, 6.0], [10.0, 3.0]]), size, size).expand(b, -1, -1, -1)
    return ctx, robot, actions, dists


@pytest.mark.parametrize("model", ["dna", "sna", "sna_all"])
def test_rollout_shapes_and_normalised_dists(model):
    torch.manual_seed(0)
    net = VideoPredictor(tiny(model, max_sources=3))
    out = net(*inputs(h=5))  # 5 steps > max_sources: sna_all keeps I_0 and the latest images
    assert out.images.shape == (3, 5, 3, 16, 16) and out.robot.shape == (3, 5, 4)
    assert out.pixel_dists.shape == (3, 5, 2, 16, 16)
    assert torch.allclose(out.pixel_dists.sum((-2, -1)), torch.ones(3, 5, 2), atol=1e-4)
    assert (out.masks is None) == (model == "dna")
    assert out.images.min() >= 0 and out.images.max() <= 1


@pytest.mark.parametrize("model", ["dna", "sna", "sna_all"])
def test_one_shared_context_rolls_out_as_its_copies_do(model):
    """Planning passes one context for every action sequence: its first c-1 steps run once, the same
    predictions as B copies; differing actions between context frames are copied up front."""
    torch.manual_seed(0)
    net = VideoPredictor(replace(tiny(model, max_sources=3), context=3)).eval()
    ctx, robot, actions, dists = inputs(b=4, c=3, h=4)
    actions[:, :2] = actions[:1, :2]  # the same past actions: the planning case
    with torch.no_grad():
        for acts in (actions, actions + torch.tensor([[[0.0, 0.0]], [[0.0, 0.1]], [[0.0, 0.0]], [[0.0, 0.0]]])):
            copies = net(ctx[:1].expand(4, -1, -1, -1, -1), robot[:1].expand(4, -1, -1), acts, dists=dists)
            shared = net(ctx[:1], robot[:1], acts, dists=dists[:1])
            assert torch.allclose(shared.images, copies.images, atol=1e-5)
            assert torch.allclose(shared.pixel_dists, copies.pixel_dists, atol=1e-6)
            assert torch.equal(shared.robot, copies.robot)
    with pytest.raises(ConfigError, match="one sequence"):
        net(ctx[:2], robot[:2], actions[:3])


@pytest.mark.parametrize("channels_last", [False, True])
def test_convlstm_gates_are_the_lstm_equations(channels_last):
    """One sigmoid over all gates (tanh as 2 sigmoid(2x) - 1) is Shi et al.'s cell to float precision."""
    torch.manual_seed(0)
    cell = ConvLSTMCell(3, 5).eval()
    x, h, c = torch.randn(2, 3, 6, 6), torch.randn(2, 5, 6, 6), torch.randn(2, 5, 6, 6)
    if channels_last:
        cell = cell.to(memory_format=torch.channels_last)
        x, h, c = (t.contiguous(memory_format=torch.channels_last) for t in (x, h, c))
    with torch.no_grad():
        i, f, g, o = cell.gates(torch.cat([x, h], 1)).chunk(4, 1)
        c_ref = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h_ref = torch.sigmoid(o) * torch.tanh(cell.norm(c_ref))
        h_new, (_, c_new) = cell(x, (h, c))
    assert torch.allclose(c_new, c_ref, atol=1e-6) and torch.allclose(h_new, h_ref, atol=1e-6)


def test_sna_with_all_first_image_mask_reproduces_i0():
    net = VideoPredictor(tiny("sna"))
    with torch.no_grad():
        net.head.weight.zero_()
        net.head.bias.copy_(torch.tensor([0.0, 0.0, 30.0, -30.0]))  # masks all on I_0
    ctx, robot, actions, dists = inputs()
    out = net(ctx, robot, actions, dists=dists)
    i0 = ctx[:, -1]
    assert torch.allclose(out.images, i0[:, None].expand_as(out.images), atol=1e-5)
    assert torch.allclose(out.pixel_dists, dists[:, None].expand_as(out.pixel_dists), atol=1e-5)


def moving_square_sequences(n=4, t=5, size=16):
    """A bright square on a dark background that moves by 4 * action pixels per step."""
    g = np.random.default_rng(0)
    images = np.zeros((n, t, 3, size, size), np.float32)
    actions = g.uniform(-0.25, 0.25, (n, t - 1, 2)).astype(np.float32)
    for i in range(n):
        pos = g.uniform(5, 10, 2)
        for k in range(t):
            r, c = np.clip(pos.round().astype(int), 2, size - 3)
            images[i, k, :, r - 2:r + 2, c - 2:c + 2] = np.array([0.9, 0.6, 0.2])[:, None, None]
            if k < t - 1:
                pos = pos + 4 * actions[i, k]
    return torch.from_numpy(images), torch.from_numpy(actions)


@pytest.fixture(autouse=True)
def one_thread():
    """Small models run fastest on one thread (the machine may be busy)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.slow
def test_tiny_model_overfits_a_few_sequences():
    torch.manual_seed(0)
    cfg = tiny("sna", robot_weight=0.0)
    net = VideoPredictor(cfg)
    images, actions = moving_square_sequences()
    robot = torch.zeros(4, 5, 4)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(80):
        out = net(images[:, :2], robot[:, :2], actions)
        loss, _ = video_loss(out, images[:, 2:], robot[:, 2:], cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < np.mean(losses[:5]) / 3


def test_metrics_and_schedule():
    x = torch.rand(2, 3, 16, 16)
    assert torch.all(psnr(x, x) > 90) and torch.allclose(ssim(x, x), torch.ones(2), atol=1e-5)
    assert float(psnr(x, x + 0.1)[0]) == pytest.approx(20.0, abs=0.01)
    assert float(ssim(x, torch.rand(2, 3, 16, 16))[0]) < 0.5
    assert teacher_probability(0, 100.0) == pytest.approx(100 / 101)
    assert teacher_probability(100 * math.log(100), 100.0) == pytest.approx(0.5)


@pytest.mark.parametrize("name, size", [("small", 32), ("cpu", 32), ("cpu64", 64), ("gpu", 64)])
def test_presets_build_models_of_their_size(name, size):
    cfg = PRESETS.make(name, {"model.model": "sna"}).model
    assert (cfg.height, cfg.width) == (size, size)
    out = VideoPredictor(cfg)(*inputs(b=1, h=1, size=size))
    assert out.images.shape == (1, 1, 3, size, size)


def test_bad_config_is_one_clear_error():
    with pytest.raises(ConfigError, match="unknown video model"):
        VideoConfig(model="cdna")
    with pytest.raises(ConfigError, match="divisible by 4"):
        VideoConfig(height=30)


@pytest.mark.slow
def test_train_video_writes_loadable_checkpoint_with_per_step_metrics(tmp_path):
    from vismpc.data.collect import collect

    collect("l-shape", tmp_path / "d.zarr", episodes=3, length=8, seed=0, progress=False,
            env_overrides={"height": 16, "width": 16, "depth": False})
    cfg = VideoConfig(model="sna", camera="top", height=16, width=16, channels=(4, 8), horizon=3, eval_windows=4,
                      val_fraction=0.34)
    result = train_video(tmp_path / "d.zarr", tmp_path / "ckpt", VideoTraining(cfg, TrainConfig(
        steps=6, batch_size=2, eval_every=3, device="cpu")), progress=False)
    out = result.path
    model = load_video_model(out)
    assert model.config == cfg
    metrics = model.meta["metrics"]
    assert len(metrics["psnr_per_step"]) == 3 and len(metrics["ssim_per_step"]) == 3
    assert (out / "samples" / "step000006.gif").is_file() and any((out / "tensorboard").iterdir())


@pytest.mark.slow
def test_fine_tuning_on_other_data_keeps_the_inits_normalisation(tmp_path):
    from vismpc.data.collect import collect

    small = {"height": 16, "width": 16, "depth": False}
    for name, seed in (("a", 0), ("b", 5)):
        collect("l-shape", tmp_path / f"{name}.zarr", episodes=3, length=8, seed=seed, progress=False,
                env_overrides=small)
    cfg = VideoConfig(model="sna", camera="top", height=16, width=16, channels=(4, 8), horizon=3, eval_windows=4,
                      val_fraction=0.34, normalise="data")
    run = TrainConfig(steps=2, batch_size=2, eval_every=2, device="cpu")
    first = train_video(tmp_path / "a.zarr", tmp_path / "a", VideoTraining(cfg, run), progress=False).path
    other = train_video(tmp_path / "b.zarr", tmp_path / "b", VideoTraining(cfg, run), progress=False).path
    tuned = train_video(tmp_path / "b.zarr", tmp_path / "tuned", VideoTraining(cfg, replace(run, init=str(first))),
                        progress=False).path
    # the `external` preset's way: dims 0, read from the data; the init's statistics come with their dims
    from_data = replace(cfg, action_dim=0, robot_dim=0)
    tuned_dims = train_video(tmp_path / "b.zarr", tmp_path / "tuned_dims",
                             VideoTraining(from_data, replace(run, init=str(first))), progress=False).path
    a, b, t, d = (load_video_model(p).config for p in (first, other, tuned, tuned_dims))
    assert a.action_std != b.action_std  # other data, other statistics
    assert (t.action_mean, t.action_std, t.robot_std) == (a.action_mean, a.action_std, a.robot_std)
    assert (d.action_dim, d.robot_dim, d.action_std, d.robot_std) == (a.action_dim, a.robot_dim, a.action_std,
                                                                      a.robot_std)


@pytest.mark.slow
def test_train_episodes_keeps_the_first_training_episodes_and_the_held_out_ones(tmp_path):
    from vismpc.data.collect import collect
    from vismpc.data.windows import window_starts
    from vismpc.errors import DatasetError
    from vismpc.methods.video.model import VideoRecipe, VideoSequences

    collect("l-shape", tmp_path / "d.zarr", episodes=4, length=8, seed=0, progress=False,
            env_overrides={"height": 16, "width": 16, "depth": False})
    cfg = VideoConfig(model="sna", camera="top", height=16, width=16, channels=(4, 8), horizon=3, val_fraction=0.25)
    full, part = VideoSequences(tmp_path / "d.zarr", cfg), VideoSequences(tmp_path / "d.zarr",
                                                                          replace(cfg, train_episodes=2))
    ends = [8, 16, 24, 32]
    assert np.array_equal(full.train, window_starts(ends, 5, np.arange(3)))
    assert np.array_equal(part.train, window_starts(ends, 5, np.arange(2)))  # episodes 0 and 1
    assert np.array_equal(part.val, full.val) and np.array_equal(part.val_bounds, full.val_bounds)  # episode 3
    with pytest.raises(DatasetError, match="train_episodes 4, but the dataset has 3 training episodes"):
        VideoSequences(tmp_path / "d.zarr", replace(cfg, train_episodes=4))
    with pytest.raises(ConfigError, match="train_episodes must be >= 0"):
        replace(cfg, train_episodes=-1)
    # left out of config.json (so of the run key) at its default: runs started before it existed still resume
    assert "train_episodes" not in VideoRecipe(tmp_path / "d.zarr", cfg).checkpoint_config()["model"]
    assert VideoRecipe(tmp_path / "d.zarr", replace(cfg, train_episodes=2)).checkpoint_config()["model"][
        "train_episodes"] == 2
