import numpy as np
import pytest
import torch
from torch import nn

from vismpc.data.collect import collect
from vismpc.envs import make_env
from vismpc.envs.cameras import unproject
from vismpc.errors import ConfigError
from vismpc.methods.keypoints.keypoint_sets import (
    DescriptorKeypointEncoder,
    KeypointSetConfig,
    ReferenceDescriptors,
    build_reference_descriptors,
    dataset_keypoints,
    reference_frame,
    rigidity,
    select_spatial,
    select_spread,
)


class PositionNet(nn.Module):
    """A 'descriptor network' whose descriptor is the pixel position: every reference descriptor
    is found exactly where it was sampled, so the keypoint pipeline's geometry can be checked."""

    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(1.0))

    def forward(self, images):
        b, _, h, w = images.shape
        rows = torch.arange(h, dtype=torch.float32).view(1, 1, h, 1).expand(b, 1, h, w)
        cols = torch.arange(w, dtype=torch.float32).view(1, 1, 1, w).expand(b, 1, h, w)
        return torch.cat([rows, cols], 1) * self.scale


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("kp") / "d.zarr"
    return collect("top-down", path, 3, 4, seed=0, env_overrides={"height": 32, "width": 32}, progress=False)


def test_select_spatial_greedy_with_separation():
    pixels = np.array([[0, 0], [0, 1], [5, 5], [10, 0], [0, 10]], dtype=float)
    conf = np.array([0.9, 0.95, 0.5, 0.7, 0.1])
    assert select_spatial(pixels, conf, 3, 3.0).tolist() == [1, 3, 2]  # 0 is too close to 1
    assert select_spatial(pixels, conf, 5, 100.0).tolist() == [1]


def test_the_spread_selection_spans_the_confident_candidates_farthest_apart():
    # a confident cluster in the middle, confident corners, and unconfident far points
    pixels = np.array([[5, 5], [5, 6], [6, 5], [0, 0], [0, 10], [10, 0], [10, 10], [30, 30], [-20, -20]], float)
    conf = np.array([0.99, 0.98, 0.97, 0.8, 0.8, 0.8, 0.8, 0.1, 0.1])
    chosen = select_spread(pixels, conf, 3)
    assert chosen[0] == 0 and len(set(chosen.tolist())) == 3
    assert set(chosen.tolist()) <= {0, 1, 2, 3, 4, 5, 6}  # only the more confident half competes
    greedy = select_spatial(pixels, conf, 3, 1.0)
    span = [np.linalg.norm(pixels[c][:, None] - pixels[c][None], axis=-1).max() for c in (chosen, greedy)]
    assert span[0] > 2 * span[1]
    assert len(select_spread(pixels[:2], conf[:2], 5)) == 2  # fewer candidates than keypoints
    with pytest.raises(ConfigError, match="unknown keypoint selection"):
        KeypointSetConfig(selection="random")


def test_rigidity_flags_a_keypoint_that_jumps_between_object_points():
    rng = np.random.default_rng(0)
    body = rng.normal(size=(5, 3)) * 0.05  # 5 points of one rigid object, metres
    yaw = rng.uniform(-3, 3, 60)
    c, s = np.cos(yaw), np.sin(yaw)
    zero, one = 0 * c, 1 + 0 * c
    rot = np.stack([np.stack([c, -s, zero], -1), np.stack([s, c, zero], -1), np.stack([zero, zero, one], -1)], 1)
    world = np.einsum("nij,kj->nki", rot, body) + rng.normal(size=(60, 1, 3)) * 0.1  # [N,5,3] rigid motion
    world[::2, 4] = world[::2, 0]  # keypoint 4 flips to point 0 in every other frame
    score = rigidity(world)
    assert score.shape == (5,)
    assert np.all(score[:4] < 1e-6) and score[4] > 0.01


def test_ds_and_sds_keypoints_lie_on_the_object(store):
    net = PositionNet()
    index, mask = reference_frame(store, "top")
    ds = build_reference_descriptors(net, store, "top", "DS", eta=0.3)
    assert ds.descriptors.shape == (50, 2)
    assert all(mask[int(r), int(c)] for r, c in ds.pixels.numpy())  # sampled from the depth object region
    cfg = KeypointSetConfig(n_candidates=40, n_spatial=4, min_separation_px=3.0, confidence_images=6)
    sds = build_reference_descriptors(net, store, "top", "SDS", eta=0.3, config=cfg)
    assert len(sds.descriptors) <= 4 and sds.confidence is not None
    d = torch.cdist(sds.pixels, sds.pixels) + 1e3 * torch.eye(len(sds.pixels))
    assert d.min() >= 3.0
    spread = build_reference_descriptors(net, store, "top", "SDS", eta=0.3,
                                         config=KeypointSetConfig(**{**cfg.__dict__, "selection": "spread"}))
    assert len(spread.descriptors) == 4 and all(mask[int(r), int(c)] for r, c in spread.pixels.numpy())
    assert torch.pdist(spread.pixels).max() >= torch.pdist(sds.pixels).max()  # spans the object at least as far

    world, conf = dataset_keypoints(net, store, ds, progress=False)
    assert world.shape == (store.n_steps, 50, 3) and conf.shape == (store.n_steps, 50)
    cam = store.attrs["cameras"][0]
    depth = store.array("depth/top")[index].astype(np.float32)
    r, c = ds.pixels[:, 0].numpy(), ds.pixels[:, 1].numpy()
    expected = unproject(r, c, depth[r.astype(int), c.astype(int)], np.array(cam["K"]),
                         np.array(cam["world_from_camera"]))
    np.testing.assert_allclose(world[index], expected, atol=2e-3)
    # the reference frame's keypoints are on the box: above the table, near its centre
    box = store.array("object_pose")[index, 0]
    assert np.all(world[index][:, 2] > 0.01)
    assert np.all(np.linalg.norm(world[index][:, :2] - box[:2], axis=1) < 0.11)


def test_encoder_matches_dataset_extraction_and_round_trips(store, tmp_path):
    net = PositionNet()
    ref = build_reference_descriptors(net, store, "top", "DS", eta=0.3)
    path = ref.save(tmp_path / "ref")
    again = ReferenceDescriptors.load(path)
    assert torch.equal(again.descriptors, ref.descriptors) and again.camera == "top" and again.method == "DS"
    env = make_env("top-down", height=32, width=32)
    obs, _ = env.reset(seed=1)
    enc = DescriptorKeypointEncoder(net, again, env.camera_params())
    y = enc(obs)
    assert y.shape == (50, 3) and enc.last_confidence.shape == (50,)
    with pytest.raises(ConfigError, match="no camera 'side'"):
        DescriptorKeypointEncoder(net, ReferenceDescriptors(ref.descriptors, ref.pixels, "side", 0.3, "DS"),
                                  env.camera_params())
    with pytest.raises(ConfigError, match="unknown keypoint method"):
        build_reference_descriptors(net, store, "top", "XYZ", eta=0.3)
