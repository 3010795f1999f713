"""Keypoints without depth: descriptors from synthetic warps of one camera (descriptors2d), 2-D
image-plane keypoints (SDS-2D) and the same dynamics + MPPI through the registry (sds2d)."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from vismpc.data.collect import collect
from vismpc.data.correspondence import colour_foreground_mask, sample_warp_pairs
from vismpc.errors import ConfigError
from vismpc.nn.homography import (
    WarpConfig,
    crop_homography,
    homography,
    jitter_colours,
    sample_homography,
    warp_image,
    warp_points,
)
from vismpc.ops import pixel_grid
from vismpc.registry import get_method

NO_WARP = WarpConfig(rotation=0.0, scale=(1.0, 1.0), translation=0.0, perspective=0.0, crop=1.0)


def dot_image(h, w, centre, sigma=1.0):
    """[1,1,h,w] a Gaussian dot at (row, col) `centre`."""
    d = (pixel_grid(h, w, dtype=torch.float64) - torch.tensor(centre, dtype=torch.float64)).square().sum(-1)
    return torch.exp(-d / (2 * sigma ** 2))[None, None]


def centroid(img):
    """Intensity-weighted (row, col) of `[h,w]`."""
    return (pixel_grid(*img.shape, dtype=img.dtype) * img[..., None]).sum((0, 1)) / img.sum()


# ---- warp math ---------------------------------------------------------------------------------
def test_identity_homography_maps_pixels_and_images_to_themselves():
    H = sample_homography(np.random.default_rng(0), 12, 16, NO_WARP)
    assert np.allclose(H, np.eye(3)) and np.allclose(homography(size=(12, 16)), np.eye(3))
    pts = torch.tensor([[0.0, 0.0], [3.5, 7.25], [11.0, 15.0]], dtype=torch.float64)
    assert torch.allclose(warp_points(torch.from_numpy(H), pts), pts)
    img = torch.rand(2, 3, 12, 16, generator=torch.Generator().manual_seed(0))
    out, valid = warp_image(img, torch.from_numpy(np.stack([H, H])))
    assert valid.all() and torch.allclose(out, img, atol=1e-5)


def test_pure_translation_moves_pixels_by_the_translation():
    H = torch.from_numpy(homography(translation=(2.0, -3.0), size=(10, 12)))
    pts = torch.tensor([[1.0, 5.0], [4.5, 8.0]], dtype=torch.float64)
    assert torch.allclose(warp_points(H, pts), pts + torch.tensor([2.0, -3.0], dtype=torch.float64))
    img = torch.rand(1, 1, 10, 12, generator=torch.Generator().manual_seed(1))
    out, valid = warp_image(img, H[None])
    assert torch.allclose(out[0, 0, 2:, :9], img[0, 0, :8, 3:], atol=1e-5)  # b(q) = a(q - t)
    assert not valid[0, :2].any() and not valid[0, :, 9:].any() and valid[0, 2:, :9].all()


def test_quarter_turn_about_the_centre_and_crop_known_answers():
    H = torch.from_numpy(homography(rotation=math.pi / 2, size=(11, 11)))  # centre (5, 5)
    pts = torch.tensor([[5.0, 5.0], [6.0, 5.0], [5.0, 8.0]], dtype=torch.float64)
    assert torch.allclose(warp_points(H, pts), torch.tensor([[5.0, 5.0], [5.0, 6.0], [2.0, 5.0]],
                                                            dtype=torch.float64), atol=1e-9)
    C = torch.from_numpy(crop_homography((2.0, 4.0), 0.5))  # the crop's origin -> 0, twice the size
    assert torch.allclose(warp_points(C, torch.tensor([[2.0, 4.0], [3.0, 4.5]], dtype=torch.float64)),
                          torch.tensor([[0.0, 0.0], [2.0, 1.0]], dtype=torch.float64))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_image_warp_and_coordinate_warp_agree_on_a_rendered_dot(seed):
    h, w, p = 40, 48, (18.3, 22.6)
    H = sample_homography(np.random.default_rng(seed), h, w, WarpConfig(crop=0.9))
    q = warp_points(torch.from_numpy(H), torch.tensor([p], dtype=torch.float64))[0]
    assert 4 < q[0] < h - 5 and 4 < q[1] < w - 5  # (these seeds keep the dot well inside)
    out, _ = warp_image(dot_image(h, w, p), torch.from_numpy(H)[None])
    assert torch.linalg.vector_norm(centroid(out[0, 0]) - q) < 0.3


def test_colour_jitter_known_values():
    img = torch.rand(2, 3, 4, 5, generator=torch.Generator().manual_seed(0)) * 0.5 + 0.25
    ones = torch.ones(2)
    assert torch.allclose(jitter_colours(img, torch.ones(2, 3), ones, torch.zeros(2)), img)
    gain = torch.tensor([[1.2, 1.0, 0.8], [1.0, 1.0, 1.0]])
    out = jitter_colours(img, gain, ones, torch.tensor([0.0, 0.1]))
    assert torch.allclose(out[0], img[0] * gain[0, :, None, None]) and torch.allclose(out[1], img[1] + 0.1)
    flat = jitter_colours(img, torch.ones(2, 3), torch.zeros(2), torch.zeros(2))  # no contrast: the mean
    assert torch.allclose(flat, img.mean((1, 2, 3), keepdim=True).expand_as(img))
    with pytest.raises(ConfigError, match="crop"):
        WarpConfig(crop=0.0)


def test_warp_labels_follow_the_homography_and_drop_pixels_that_leave_the_image():
    h, w = 20, 24
    region = np.zeros((h, w), dtype=bool)
    region[5:12, 6:14] = True
    H = homography(rotation=0.3, scale=1.1, translation=(1.0, -2.0), size=(h, w))
    lab = sample_warp_pairs(H, (h, w), np.random.default_rng(0), 32, 16, region)
    assert lab.match_valid.all() and region[tuple(lab.match_a.astype(int).T)].all()
    assert np.allclose(lab.match_b, warp_points(torch.from_numpy(H), torch.from_numpy(lab.match_a)).numpy())
    true_b = lab.match_b[np.argmax((lab.nonmatch_a[:, None] == lab.match_a[None]).all(-1), axis=1)]
    assert (np.linalg.norm(lab.nonmatch_b - true_b, axis=-1)[lab.nonmatch_valid] >= 3).all()
    gone = sample_warp_pairs(homography(translation=(100.0, 0.0), size=(h, w)), (h, w), np.random.default_rng(0),
                             8, 8, region)
    assert not gone.match_valid.any() and not gone.nonmatch_valid.any()
    partial = sample_warp_pairs(homography(translation=(0.0, 12.0), size=(h, w)), (h, w), np.random.default_rng(0),
                                64, 8)  # half the image leaves: only matches from its left half stay
    assert partial.match_valid.all() and (partial.match_a[:, 1] <= w - 1 - 12).all()


# ---- descriptors from warps, 2-D keypoints, sds2d --------------------------------------------------
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("kp2d") / "d.zarr"
    collect("top-down", path, episodes=3, length=8, seed=0, env_overrides={"height": 32, "width": 32}, progress=False)
    return path


@pytest.fixture(scope="module")
def descriptors(dataset, tmp_path_factory):
    """`vismpc train descriptors2d` through the registry, tiny: 40 steps on warps of camera 'top'."""
    out = tmp_path_factory.mktemp("kp2d") / "desc"
    sets = {"net.stem_width": 8, "net.widths": [16, 16], "net.blocks": [1, 1], "net.dilations": [1, 2],
            "loss.n_matches": 16, "loss.n_nonmatches": 8, "loss.val_fraction": 0.34, "loss.val_pairs": 8,
            "train.steps": 40, "train.batch_size": 4, "train.lr": 3e-3, "train.eval_every": 20, "train.log_every": 5,
            "train.device": "cpu", "camera": "top"}
    return get_method("descriptors2d").train(dataset, out, overrides=sets, progress=False)


@pytest.mark.slow
def test_descriptors_train_from_warps_of_one_camera_and_lower_the_loss(descriptors):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from vismpc.methods.keypoints.descriptors import load_descriptor_net

    acc = EventAccumulator(str(descriptors.path / "tensorboard"))
    acc.Reload()
    losses = [e.value for e in acc.Scalars("train/loss")]
    assert np.mean(losses[-2:]) < 0.7 * np.mean(losses[:2]), losses
    net, config = load_descriptor_net(descriptors.path)
    assert config["camera"] == "top" and config["loss"]["depth_weight"] == 0.0 and "warp" in config
    assert descriptors.meta["kind"] == "descriptors" and np.isfinite(descriptors.metrics["val_median_px"])
    assert net(torch.rand(1, 3, 32, 32)).shape == (1, 3, 32, 32)


class PositionNet(nn.Module):
    """A 'descriptor network' whose descriptor is the pixel position: references are found exactly
    where they were sampled."""

    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(1.0))

    def forward(self, images):
        b, _, h, w = images.shape
        return pixel_grid(h, w).permute(2, 0, 1)[None].expand(b, -1, -1, -1) * self.scale


def test_2d_keypoints_are_normalised_image_points_found_without_depth(dataset):
    from vismpc.data.store import EpisodeStore
    from vismpc.envs import make_env
    from vismpc.methods.keypoints.keypoint_sets import (
        DescriptorKeypointEncoder,
        KeypointSetConfig,
        build_reference_descriptors,
        dataset_keypoints,
        reference_frame,
    )

    store = EpisodeStore.open(dataset)
    cfg = KeypointSetConfig(n_candidates=20, n_spatial=3, min_separation_px=2.0, confidence_images=12)
    ref = build_reference_descriptors(PositionNet(), store, "top", "SDS-2D", 0.3, cfg)
    assert ref.dims == 2 and ref.descriptors.shape == (3, 2)
    kp, conf = dataset_keypoints(PositionNet(), store, ref, progress=False)
    assert kp.shape == (store.n_steps, 3, 2) and conf.shape == (store.n_steps, 3)
    assert (kp >= 0).all() and (kp <= 1).all()
    index, mask = reference_frame(store, "top", dims=2)
    assert np.array_equal(mask, colour_foreground_mask(store.array("rgb/top")[index]))
    assert mask[tuple(ref.pixels.long().T)].all()  # candidates on the colour foreground
    assert np.allclose(kp[index], ref.pixels.numpy() / 31, atol=1e-3)  # found where sampled, normalised by h-1
    env = make_env("top-down", height=32, width=32)
    obs, _ = env.reset(seed=0)
    enc = DescriptorKeypointEncoder(PositionNet(), ref, env.camera_params())
    y = enc({"rgb": obs["rgb"], "robot": obs["robot"]})  # no depth in the observation
    assert y.shape == (3, 2) and ((y >= 0) & (y <= 1)).all()
    env.close()


@pytest.mark.slow
def test_sds2d_trains_through_the_registry_and_plans_with_mppi(dataset, descriptors, tmp_path):
    from vismpc.actions import ActionSpec
    from vismpc.control import MPCController, run_episode
    from vismpc.envs import make_env
    from vismpc.methods.keypoints.dynamics import DynamicsConfig, DynamicsRecipe, TrajectoryArrays
    from vismpc.planning import MPPIConfig, MPPIPlanner

    method = get_method("sds2d")
    assert method.config().model.augment is False and method.inputs == ("descriptors",)
    with pytest.raises(ConfigError, match="fixed by the method"):
        method.config(overrides={"model.augment": True})
    data = TrajectoryArrays(np.zeros((8, 2, 2), np.float32), np.zeros((8, 2), np.float32), np.zeros((8, 2), np.float32),
                            np.array([4, 8]))
    with pytest.raises(ConfigError, match="augment"):
        DynamicsRecipe(data, DynamicsConfig(horizon=1), dims=2)

    sets = {"train.epochs": 2, "train.batch_size": 8, "model.hidden": [32, 32], "model.horizon": 2,
            "model.val_fraction": 0.34, "train.device": "cpu"}
    result = method.train(dataset, tmp_path / "sds2d", overrides=sets, inputs={"descriptors": descriptors.path},
                          progress=False)
    assert np.isfinite(result.metrics["val_loss"]) and "val_err1_pct" in result.metrics

    env = make_env("top-down", height=32, width=32)
    model = method.world_model(tmp_path / "sds2d", env)
    assert model.dynamics.dims == 2 and model.encoder.ref.dims == 2
    goal_obs, _ = env.reset(seed=5)
    goal = model.encode_goal(goal_obs)
    assert goal.shape == (model.dynamics.latent_dim,) == (2 * model.dynamics.n_keypoints + 2,)
    spec = ActionSpec.from_space(env.action_space)
    planner = MPPIPlanner(spec, MPPIConfig(samples=16, iterations=1, horizon=2), seed=0)
    ctl = MPCController(model, method.default_cost(), planner, context=model.context)
    rec = run_episode(env, ctl, goal, 3, seed=0)
    assert len(rec.steps) == 3 and np.isfinite(rec.predicted_costs).all()
    pred = model.rollout(model.observe([goal_obs]), torch.zeros(4, 2, 2))
    assert pred.keypoints.shape[-1] == 2 and pred.pusher.shape == (4, 2, 2)
    env.close()
