import math

import numpy as np
import torch

from vismpc.envs.cameras import CameraSpec, camera_params, project, unproject
from vismpc.ops import (
    bilinear_sample,
    descriptor_distribution,
    descriptor_heatmap,
    expected_depth,
    localize,
    normalize_heatmap,
    pixel_grid,
    project_points,
    spatial_expectation,
    unproject_points,
)


def gaussian_descriptor_image(h, w, centre, scale):
    """[1,2,h,w] descriptor image whose descriptor is the pixel's offset from `centre`, times scale."""
    grid = pixel_grid(h, w, dtype=torch.float64)
    return ((grid - torch.tensor(centre, dtype=torch.float64)) * scale).permute(2, 0, 1).unsqueeze(0)


def test_pixel_grid_is_row_col_of_pixel_centres():
    g = pixel_grid(3, 4)
    assert g.shape == (3, 4, 2)
    assert g[2, 1].tolist() == [2.0, 1.0] and g[0, 3].tolist() == [0.0, 3.0]


def test_heatmap_values_and_normalisation():
    desc = torch.zeros(1, 2, 2, 2)
    desc[0, :, 1, 1] = torch.tensor([1.0, 1.0])
    ref = torch.tensor([[[1.0, 1.0]]])
    heat = descriptor_heatmap(desc, ref, eta=2.0)
    assert heat.shape == (1, 1, 2, 2)
    assert math.isclose(heat[0, 0, 1, 1].item(), 1.0)
    assert math.isclose(heat[0, 0, 0, 0].item(), math.exp(-2.0 / 4.0), rel_tol=1e-6)
    prob = normalize_heatmap(heat)
    assert torch.allclose(prob.sum(dim=(-2, -1)), torch.ones(1, 1))
    assert torch.allclose(prob, descriptor_distribution(desc, ref, eta=2.0), atol=1e-6)


def test_distribution_survives_underflow_of_the_heatmap():
    desc = torch.full((1, 1, 4, 4), 100.0)
    desc[0, 0, 2, 3] = 99.0
    prob = descriptor_distribution(desc, torch.zeros(1, 1, 1), eta=0.1)
    assert torch.isfinite(prob).all()
    assert torch.allclose(spatial_expectation(prob), torch.tensor([[[2.0, 3.0]]]), atol=1e-4)


def test_spatial_expectation_is_the_mean_pixel():
    prob = torch.zeros(1, 2, 5, 6)
    prob[0, 0, 1, 2] = 1.0
    prob[0, 1, 0, 0] = prob[0, 1, 4, 5] = 0.5
    assert torch.allclose(spatial_expectation(prob), torch.tensor([[[1.0, 2.0], [2.0, 2.5]]]))


def test_expected_depth_ignores_invalid_pixels():
    prob = torch.zeros(1, 1, 2, 2)
    prob[0, 0, 0, 0] = prob[0, 0, 1, 1] = 0.5
    depth = torch.tensor([[[2.0, 9.0], [9.0, 0.0]]])  # the 0 is missing depth
    assert torch.allclose(expected_depth(prob, depth), torch.tensor([[2.0]]))
    valid = torch.ones(1, 2, 2, dtype=torch.bool)
    assert torch.allclose(expected_depth(prob, depth, valid), torch.tensor([[1.0]]))


def test_bilinear_sample_interpolates_between_pixel_centres():
    img = torch.arange(12, dtype=torch.float32).reshape(1, 1, 3, 4)  # value = 4 * row + col
    pts = torch.tensor([[[1.0, 2.0], [0.5, 0.25], [2.0, 3.0], [-5.0, 1.0]]])
    out = bilinear_sample(img, pts)
    assert out.shape == (1, 4, 1)
    assert torch.allclose(out[0, :, 0], torch.tensor([6.0, 2.25, 11.0, 1.0]))


def test_project_unproject_agree_with_numpy_cameras():
    cam = camera_params(CameraSpec("angled", (0.1, -0.4, 0.45), lookat=(0.02, 0.01, 0.0)), 48, 64)
    K, T = np.asarray(cam["K"]), np.asarray(cam["world_from_camera"])
    rng = np.random.default_rng(0)
    world = rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.1], size=(7, 3))
    expected = project(world, K, T)
    Kt, Tt = torch.tensor(K)[None], torch.tensor(T)[None]
    pix, depth = project_points(torch.tensor(world)[None], Kt, Tt)
    assert np.allclose(pix[0].numpy(), expected[:, :2]) and np.allclose(depth[0].numpy(), expected[:, 2])
    back = unproject_points(pix, depth, Kt, Tt)
    assert np.allclose(back[0].numpy(), world)
    assert np.allclose(back[0].numpy(), unproject(expected[:, 0], expected[:, 1], expected[:, 2], K, T))


def test_localize_finds_sub_pixel_match_world_point_and_confidence():
    h, w = 24, 32
    centre = (10.3, 17.6)
    desc = gaussian_descriptor_image(h, w, centre, scale=0.2)
    cam = camera_params(CameraSpec("top", (0.0, 0.0, 0.7), up=(0.0, 1.0, 0.0)), h, w)
    K = torch.tensor(cam["K"], dtype=torch.float64)[None]
    T = torch.tensor(cam["world_from_camera"], dtype=torch.float64)[None]
    depth = torch.full((1, h, w), 0.7, dtype=torch.float64)
    ref = torch.tensor([[[0.0, 0.0], [40.0, 40.0]]], dtype=torch.float64)  # the match, and no match at all
    loc = localize(desc, ref, eta=0.5, depth=depth, K=K, world_from_camera=T)
    assert loc.pixels.shape == (1, 2, 2) and loc.world.shape == (1, 2, 3)
    assert torch.allclose(loc.pixels[0, 0], torch.tensor(centre, dtype=torch.float64), atol=1e-3)
    expected_world = unproject(np.array(centre[0]), np.array(centre[1]), np.array(0.7), np.asarray(cam["K"]),
                               np.asarray(cam["world_from_camera"]))
    assert np.allclose(loc.world[0, 0].numpy(), expected_world, atol=1e-5)
    assert math.isclose(loc.depth[0, 0].item(), 0.7)
    assert loc.confidence[0, 0].item() > 0.9
    assert loc.confidence[0, 1].item() < 1e-6
