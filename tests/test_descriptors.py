import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from vismpc.config import from_dict
from vismpc.data.collect import collect
from vismpc.data.windows import split_episodes
from vismpc.errors import CheckpointError, ConfigError, DatasetError
from vismpc.methods.keypoints.descriptors import (
    PRESETS,
    DescriptorLossConfig,
    DescriptorNet,
    DescriptorNetConfig,
    DescriptorRecipe,
    DescriptorTraining,
    PairBatch,
    descriptor_rgb,
    heatmap_loss,
    load_descriptor_net,
    match_pixel_errors,
    pixelwise_contrastive_loss,
    spatial_losses,
    spatial_pixel_loss,
    target_heatmap,
    train_descriptors,
)
from vismpc.ops import pixel_grid
from vismpc.train import TrainConfig


def coordinate_descriptors(h, w, scale=0.6):
    """[1,2,h,w] descriptors equal to the scaled pixel coordinates: a perfect, unique descriptor image."""
    return (pixel_grid(h, w) * scale).permute(2, 0, 1).unsqueeze(0)


def make_batch(match_a, match_b, valid, h=20, w=24, depth=0.7, nonmatch_a=None, nonmatch_b=None):
    m = torch.tensor(match_a, dtype=torch.float32)[None]
    n_a = m if nonmatch_a is None else torch.tensor(nonmatch_a, dtype=torch.float32)[None]
    n_b = m if nonmatch_b is None else torch.tensor(nonmatch_b, dtype=torch.float32)[None]
    return PairBatch(rgb_a=torch.zeros(1, 3, h, w), rgb_b=torch.zeros(1, 3, h, w), depth_b=torch.full((1, h, w), depth),
                     match_a=m, match_b=torch.tensor(match_b, dtype=torch.float32)[None],
                     match_depth_b=torch.full((1, len(match_a)), depth), match_valid=torch.tensor(valid)[None],
                     nonmatch_a=n_a, nonmatch_b=n_b, nonmatch_valid=torch.ones(n_a.shape[:2], dtype=torch.bool))


def test_heatmap_loss_known_values():
    target = torch.tensor([[[3.0, 4.0]]])
    gt = target_heatmap(target, 10, 12, sigma=1.5)
    assert gt[0, 0, 3, 4] == 1.0 and math.isclose(gt[0, 0, 3, 5].item(), math.exp(-1 / 2.25), rel_tol=1e-6)
    valid = torch.ones(1, 1, dtype=torch.bool)
    assert heatmap_loss(gt, target, valid, sigma=1.5).item() == 0.0
    zero = heatmap_loss(torch.zeros_like(gt), target, valid, sigma=1.5).item()
    assert math.isclose(zero, gt.square().mean().item(), rel_tol=1e-6)


def test_spatial_pixel_loss_is_l1_over_valid_matches():
    pred = torch.tensor([[[1.0, 2.0], [5.0, 5.0]]])
    target = torch.tensor([[[2.0, 0.0], [0.0, 0.0]]])
    assert spatial_pixel_loss(pred, target, torch.tensor([[True, False]])).item() == 3.0
    assert spatial_pixel_loss(pred, target, torch.tensor([[True, True]])).item() == 6.5
    assert spatial_pixel_loss(pred, target, torch.tensor([[False, False]])).item() == 0.0


def test_perfect_descriptors_give_zero_spatial_losses():
    desc = coordinate_descriptors(20, 24)
    cfg = DescriptorLossConfig(eta=0.5, sigma=1.0)
    batch = make_batch([[5.0, 6.0], [10.0, 12.0], [0.0, 0.0]], [[5.0, 6.0], [10.0, 12.0], [9.0, 9.0]],
                       [True, True, False])  # the invalid third match is wrong on purpose
    losses = spatial_losses(desc, desc, batch, cfg)
    assert losses["pixel"].item() < 1e-3 and losses["depth"].item() < 1e-6
    assert torch.allclose(match_pixel_errors(desc, desc, batch, cfg.eta), torch.zeros(2), atol=1e-3)
    shifted = spatial_losses(desc, desc, make_batch([[5.0, 6.0]], [[7.0, 6.0]], [True]), cfg)
    assert math.isclose(shifted["pixel"].item(), 2.0, abs_tol=1e-3) and shifted["heatmap"] > losses["heatmap"]
    expected_total = (cfg.heatmap_weight * shifted["heatmap"] + cfg.spatial_weight * shifted["pixel"]
                      + cfg.depth_weight * shifted["depth"])
    assert torch.allclose(shifted["total"], expected_total)


def test_contrastive_loss_known_values():
    desc = coordinate_descriptors(20, 24, scale=0.1)
    batch = make_batch([[5.0, 6.0]], [[5.0, 6.0]], [True], nonmatch_a=[[5.0, 6.0], [5.0, 6.0]],
                       nonmatch_b=[[5.0, 16.0], [5.0, 8.0]])  # 1.0 apart (beyond the margin) and 0.2 apart
    losses = pixelwise_contrastive_loss(desc, desc, batch, margin=0.5)
    assert losses["match"].item() == 0.0
    assert math.isclose(losses["nonmatch"].item(), 0.3 ** 2, rel_tol=1e-4)  # only the hard one counts
    moved = pixelwise_contrastive_loss(desc, desc + 0.1, batch, margin=0.5)
    assert math.isclose(moved["match"].item(), 2 * 0.1 ** 2, rel_tol=1e-4)


@pytest.mark.parametrize("config", [PRESETS.make("small").net, DescriptorNetConfig(stride=1, widths=(16,),
                                                                                    blocks=(1,), dilations=(2,))])
def test_network_outputs_full_resolution_descriptors(config):
    net = DescriptorNet(replace(config, descriptor_dim=5))
    out = net(torch.rand(2, 3, 30, 22))
    assert out.shape == (2, 5, 30, 22) and torch.isfinite(out).all()
    assert descriptor_rgb(out[0]).shape == (3, 30, 22)


def test_bad_configs_raise_config_errors():
    with pytest.raises(ConfigError, match="one entry per stage"):
        DescriptorNet(DescriptorNetConfig(widths=(32, 32), blocks=(1,), dilations=(1, 2)))
    with pytest.raises(ConfigError, match="unknown loss"):
        DescriptorLossConfig(loss="triplet")
    train, val = split_episodes(np.arange(1, 11) * 4, 0.2)  # the one rule (vismpc.data.windows): the last 20%
    assert val.tolist() == [8, 9] and train.tolist() == list(range(8))


def test_descriptor_training_needs_a_held_out_episode(tmp_path):
    collect("top-down", tmp_path / "one.zarr", episodes=1, length=3, seed=0, env_overrides={"height": 32, "width": 32},
            progress=False)
    with pytest.raises(DatasetError, match="at least 2 episodes"):
        DescriptorRecipe(tmp_path / "one.zarr", DescriptorNetConfig(), DescriptorLossConfig())


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "d.zarr"
    collect("top-down", path, episodes=3, length=5, seed=0, env_overrides={"height": 32, "width": 32}, progress=False)
    return path


@pytest.fixture
def one_thread():
    """One intra-op thread: on a shared, oversubscribed CPU, OpenMP spinning makes tiny nets 10x slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def train_losses(tb_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tb_dir))
    acc.Reload()
    return [e.value for e in acc.Scalars("train/loss")], acc.Tags()["images"]


@pytest.mark.slow
def test_tiny_training_lowers_the_loss_and_writes_a_loadable_checkpoint(tiny_dataset, tmp_path, one_thread):
    cfg = DescriptorLossConfig(n_matches=16, n_nonmatches=8, val_fraction=0.34, val_pairs=8)
    net_cfg = DescriptorNetConfig(stem_width=8, widths=(16, 16), blocks=(1, 1), dilations=(1, 2), stride=2)
    run = TrainConfig(steps=50, batch_size=4, lr=3e-3, eval_every=25, log_every=5, device="cpu")
    out = train_descriptors(tiny_dataset, tmp_path / "ck", DescriptorTraining(net_cfg, cfg, run), progress=False).path
    losses, images = train_losses(out / "tensorboard")
    assert np.mean(losses[-2:]) < 0.5 * np.mean(losses[:2])
    assert {"val/descriptors_a", "val/descriptors_b", "val/heatmap_b"} <= set(images)
    net, config = load_descriptor_net(out, "cpu")
    assert config["loss"]["eta"] == cfg.eta and from_dict(DescriptorNetConfig, config["net"]) == net_cfg
    assert net(torch.rand(1, 3, 32, 32)).shape == (1, 3, 32, 32)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["kind"] == "descriptors" and meta["metrics"]["val_median_px"] < 10
    short = DescriptorTraining(net_cfg, cfg, replace(run, steps=3, eval_every=3))
    again = train_descriptors(tiny_dataset, tmp_path / "ck2", short, progress=False).path
    first = train_descriptors(tiny_dataset, tmp_path / "ck3", short, progress=False).path
    a, b = load_descriptor_net(again)[0].state_dict(), load_descriptor_net(first)[0].state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)  # same seed, same weights
    with pytest.raises(CheckpointError):
        load_descriptor_net(tmp_path / "missing")
