"""Bilinear flow warp, distribution propagation and mask compositing (Visual Foresight eqs. 1-4)."""

import torch

from vismpc.nn.warp import composite, expected_position, normalise, point_distribution, propagate, warp
from vismpc.ops import pixel_grid


def constant_flow(b, h, w, dr, dc):
    return torch.tensor([dr, dc]).view(1, 2, 1, 1).expand(b, 2, h, w).float()


def test_integer_flow_moves_pattern_exactly():
    x = torch.rand(2, 3, 12, 10, generator=torch.Generator().manual_seed(0))
    out = warp(x, constant_flow(2, 12, 10, 2, -3), padding="zeros")
    assert torch.allclose(out[:, :, 2:, :7], x[:, :, :10, 3:], atol=1e-6)
    assert out[:, :, :2].abs().max() == 0 and out[:, :, :, 7:].abs().max() == 0


def test_fractional_flow_on_linear_ramp_is_exact():
    row, col = pixel_grid(16, 16).unbind(-1)  # [h,w] each
    x = (0.3 * row + 0.7 * col)[None, None]  # linear in (row, col): bilinear sampling is exact
    out = warp(x, constant_flow(1, 16, 16, 1.25, -0.5))
    expect = 0.3 * (row - 1.25) + 0.7 * (col + 0.5)
    assert torch.allclose(out[0, 0, 2:, :-1], expect[2:, :-1], atol=1e-4)


def test_identity_flow_and_mask_give_back_input():
    x = torch.rand(2, 3, 8, 8)
    zero = torch.zeros(2, 2, 8, 8)
    assert torch.allclose(warp(x, zero), x, atol=1e-6)
    other = torch.rand(2, 3, 8, 8)
    masks = torch.stack([torch.zeros(2, 8, 8), torch.ones(2, 8, 8)], 1)
    assert torch.allclose(composite(torch.stack([other, warp(x, zero)], 1), masks), x, atol=1e-6)


def test_distribution_moves_mean_by_flow_and_stays_normalised():
    d = point_distribution(torch.tensor([[6.3, 7.6], [9.0, 4.25]]), 20, 20)[None]  # [1,2,20,20]
    mean0 = expected_position(d)
    for _ in range(3):
        d = propagate(d, constant_flow(1, 20, 20, 1.5, -0.75))
        assert torch.allclose(d.sum((-2, -1)), torch.ones(1, 2), atol=1e-5)
    assert torch.allclose(expected_position(d) - mean0, torch.tensor([4.5, -2.25]).expand(1, 2, 2), atol=1e-4)


def test_sna_mask_on_first_image_restores_occluded_object():
    first = torch.zeros(1, 3, 10, 10)
    first[:, 0, 4:6, 4:6] = 1.0  # a red object
    occluded = first.clone()
    occluded[:, :, 3:7, 3:7] = torch.tensor([0.1, 0.8, 0.2]).view(1, 3, 1, 1)  # the pusher in front of it
    masks = torch.stack([torch.ones(1, 10, 10), torch.zeros(1, 10, 10)], 1)
    out = composite(torch.stack([first, warp(occluded, torch.zeros(1, 2, 10, 10))], 1), masks)
    assert torch.equal(out, first)


def test_point_distribution_is_centred_and_normalise_handles_zero():
    pts = torch.tensor([[2.25, 3.5]])
    d = point_distribution(pts, 8, 8)
    assert torch.allclose(expected_position(d), pts, atol=1e-6)
    u = normalise(torch.zeros(1, 4, 4))
    assert torch.allclose(u, torch.full((1, 4, 4), 1 / 16))
