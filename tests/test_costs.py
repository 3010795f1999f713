"""Cost functions against hand-computed values. Pixel coordinates are (row, col)."""

import math

import pytest
import torch

from vismpc import costs
from vismpc.costs import (
    ClassifierCost,
    LatentL2Cost,
    PixelDistanceCost,
    SumCost,
    TrackingCost,
    classifier_cost,
    expected_pixel_distance,
    goal_point_cost,
    latent_l2,
    reference_window,
    registration_weighted_cost,
    registration_weights,
    trajectory_tracking,
)
from vismpc.errors import ConfigError


def delta(h, w, r, c):
    d = torch.zeros(h, w)
    d[r, c] = 1.0
    return d


def test_expected_distance_of_a_point_mass_is_its_euclidean_distance():
    # one sequence, one step, one pixel at (row 1, col 1); goal (row 4, col 5): distance 5
    dist = delta(6, 6, 1, 1)[None, None, None]
    assert expected_pixel_distance(dist, torch.tensor([[4.0, 5.0]])).item() == pytest.approx(5.0)


def test_expected_distance_hand_computed_mixture_steps_and_weights():
    # step 1: half at (0,0), half at (0,2); goal (0,0) -> 0.5*0 + 0.5*2 = 1
    # step 2: all at (3,4) -> distance 5
    # second designated pixel, goal (3,0): step 1 at (3,0) -> 0, step 2 at (0,0) -> 3
    p1 = torch.stack([0.5 * delta(4, 5, 0, 0) + 0.5 * delta(4, 5, 0, 2), delta(4, 5, 3, 4)])
    p2 = torch.stack([delta(4, 5, 3, 0), delta(4, 5, 0, 0)])
    dists = torch.stack([p1, p2], dim=1)[None]  # [B=1,H=2,P=2,4,5]
    goals = torch.tensor([[0.0, 0.0], [3.0, 0.0]])
    assert expected_pixel_distance(dists, goals).item() == pytest.approx((1 + 5) + (0 + 3))
    w = torch.tensor([2.0, 0.5])
    assert expected_pixel_distance(dists, goals, w).item() == pytest.approx(2 * 6 + 0.5 * 3)


def test_row_col_convention():
    # a pixel at row 0, col 3; goal at row 3, col 0 is distance sqrt(18), goal (0,3) is 0
    dist = delta(4, 4, 0, 3)[None, None, None]
    assert expected_pixel_distance(dist, torch.tensor([[0.0, 3.0]])).item() == pytest.approx(0.0)
    assert expected_pixel_distance(dist, torch.tensor([[3.0, 0.0]])).item() == pytest.approx(math.sqrt(18))


def test_goal_point_evaluation_hand_computed():
    # eq. 6: sum over steps of P_t(g), negated as a cost
    p = torch.stack([0.25 * delta(3, 3, 1, 2) + 0.75 * delta(3, 3, 0, 0), delta(3, 3, 1, 2)])
    dists = p[None, :, None]  # [1,2,1,3,3]
    assert goal_point_cost(dists, torch.tensor([[1.0, 2.0]])).item() == pytest.approx(-1.25)
    # off-grid goal: bilinear between (1,1) [0] and (1,2): halfway -> 0.5 * value at (1,2)
    assert goal_point_cost(dists, torch.tensor([[1.0, 1.5]])).item() == pytest.approx(-0.625)
    # outside the image counts as zero probability
    assert goal_point_cost(dists, torch.tensor([[7.0, 7.0]])).item() == pytest.approx(0.0)


def test_pixel_costs_are_batched():
    b = torch.stack([delta(5, 5, 0, 0), delta(5, 5, 3, 4)])[:, None, None]  # two sequences
    out = expected_pixel_distance(b, torch.tensor([[0.0, 0.0]]))
    assert torch.allclose(out, torch.tensor([0.0, 5.0]))


def test_registration_weights_eq_10():
    # errors 1 and 3: inverse 1 and 1/3, normalised -> 0.75, 0.25
    lam = registration_weights(torch.tensor([1.0, 3.0]), eps=0.0)
    assert torch.allclose(lam, torch.tensor([0.75, 0.25]))
    assert lam.sum().item() == pytest.approx(1.0)
    c = registration_weighted_cost(torch.tensor([[4.0, 8.0], [0.0, 4.0]]), torch.tensor([1.0, 3.0]), eps=0.0)
    assert torch.allclose(c, torch.tensor([0.75 * 4 + 0.25 * 8, 0.25 * 4]))
    # a perfect registration (zero error) takes (almost) all the weight and stays finite
    lam0 = registration_weights(torch.tensor([0.0, 2.0]))
    assert torch.isfinite(lam0).all() and lam0[0] > 0.999


def test_latent_l2_and_variants():
    z = torch.tensor([[[3.0, 4.0], [0.0, 1.0]]])  # [B=1,H=2,D=2]
    goal = torch.zeros(2)
    assert latent_l2(z, goal).item() == pytest.approx(5.0 + 1.0)
    assert latent_l2(z, goal, squared=True).item() == pytest.approx(25.0 + 1.0)
    assert latent_l2(z, goal, final_only=True).item() == pytest.approx(1.0)
    assert latent_l2(z, torch.tensor([[3.0, 4.0]])).item() == pytest.approx(0.0 + math.sqrt(18))  # per-batch goal
    assert latent_l2(z.bfloat16(), goal).dtype == torch.float32


def test_trajectory_tracking_eq_19_and_reference_window():
    z = torch.tensor([[[1.0, 1.0], [2.0, 0.0]]])
    ref = torch.tensor([[0.0, 1.0], [2.0, 2.0]])
    assert trajectory_tracking(z, ref).item() == pytest.approx(1.0 + 4.0)
    demo = torch.arange(5.0)[:, None]  # states 0..4
    assert reference_window(demo, 0, 3).flatten().tolist() == [1.0, 2.0, 3.0]
    assert reference_window(demo, 3, 3).flatten().tolist() == [4.0, 4.0, 4.0]  # padded with the last


def test_classifier_cost_is_negative_probability():
    assert torch.allclose(classifier_cost(torch.tensor([0.2, 0.9])), torch.tensor([-0.2, -0.9]))
    assert torch.allclose(classifier_cost(torch.tensor([[0.2, 0.3]])), torch.tensor([-0.5]))


def test_cost_protocol_adapters_and_sum():
    class Pred:
        latents = torch.tensor([[[3.0, 4.0]]])
        pixel_dists = delta(3, 3, 0, 0)[None, None, None]

    goal = torch.zeros(2)
    assert LatentL2Cost()(Pred, goal).item() == pytest.approx(5.0)
    assert TrackingCost()(Pred, torch.zeros(1, 2)).item() == pytest.approx(25.0)
    assert PixelDistanceCost()(Pred, torch.tensor([[0.0, 2.0]])).item() == pytest.approx(2.0)
    assert PixelDistanceCost(kind="goal_point")(Pred, torch.tensor([[0.0, 0.0]])).item() == pytest.approx(-1.0)
    assert ClassifierCost(lambda pred, g: torch.tensor([0.7]))(Pred, None).item() == pytest.approx(-0.7)
    total = SumCost([(1.0, LatentL2Cost()), (0.5, LatentL2Cost(squared=True))])
    assert total(Pred, goal).item() == pytest.approx(5.0 + 12.5)


def test_costs_module_has_no_state():
    # pure functions: same inputs, same outputs, inputs untouched
    z = torch.randn(2, 3, 4)
    before = z.clone()
    assert torch.equal(costs.latent_l2(z, torch.ones(4)), costs.latent_l2(z, torch.ones(4)))
    assert torch.equal(z, before)


def test_the_final_step_pixel_cost_judges_a_plan_by_where_it_leaves_the_pixel():
    """A designated pixel that jumps to the goal at the last of three steps: eq. 5 sums its distance
    over the steps (2 + 2 + 0), `final_only` counts the last step alone (0); one that moves at once
    but stops short (1 + 1 + 1) costs less under eq. 5 and more at the end."""
    from vismpc.mpc import pixel_cost

    class Late:
        pixel_dists = torch.stack([delta(3, 3, 0, c) for c in (0, 0, 2)])[None, :, None]  # [1,3,1,3,3]

    class Early:
        pixel_dists = torch.stack([delta(3, 3, 0, 1)] * 3)[None, :, None]

    goal = torch.tensor([[0.0, 2.0]])
    assert PixelDistanceCost()(Late, goal).item() == pytest.approx(4.0)
    assert PixelDistanceCost(final_only=True)(Late, goal).item() == pytest.approx(0.0)
    assert PixelDistanceCost()(Early, goal).item() == pytest.approx(3.0)
    assert PixelDistanceCost(final_only=True)(Early, goal).item() == pytest.approx(1.0)
    assert pixel_cost("expected_final", [1.0]).final_only and not pixel_cost("expected", [1.0]).final_only
    with pytest.raises(ConfigError, match="unknown pixel cost"):
        pixel_cost("expected_last", [1.0])


def test_reach_cost_by_hand():
    """The pushing spot is `offset` behind the target's predicted mean, away from its goal; the cost
    sums the robot pixel's distance to it over the horizon."""
    from vismpc.costs import ReachingPixelCost, expected_pixel_distance, reach_cost
    from vismpc.nn.warp import point_distribution

    h = w = 16
    target = point_distribution(torch.tensor([[[8.0, 8.0]], [[8.0, 9.0]]]), h, w)  # [H=2,P=1,h,w]
    dists = target[None].expand(2, -1, -1, -1, -1)  # [B=2,H,P,h,w]
    goals = torch.tensor([[8.0, 14.0]])  # to the right: the spot is `offset` to the left of the object
    robot = torch.tensor([[[8.0, 5.0], [8.0, 6.0]], [[2.0, 8.0], [8.0, 6.0]]])  # [B,H,2]
    costs = reach_cost(dists, robot, goals, None, offset=3.0)
    # spots (8, 5) then (8, 6): sequence 0 sits on them; sequence 1 is 6 and then 0 pixels away at first
    torch.testing.assert_close(costs, torch.tensor([0.0, (6.0**2 + 3.0**2) ** 0.5]))
    pred = type("P", (), {"pixel_dists": dists})()
    both = ReachingPixelCost(weights=[1.0], reach=2.0, robot=lambda p: robot, offset=3.0)(pred, goals)
    torch.testing.assert_close(both, expected_pixel_distance(dists, goals) + 2 * costs)
    # two sources of one pixel (a tracker's): the spot is behind their weighted mean
    two = torch.cat([dists, point_distribution(torch.tensor([[14.0, 8.0]]), h, w)[None, None].expand(2, 2, 1, h, w)], 2)
    goals2 = torch.tensor([[8.0, 14.0], [8.0, 14.0]])
    torch.testing.assert_close(reach_cost(two, robot, goals2, torch.tensor([1.0, 0.0]), 3.0), costs)
    # an obstacle whose goal is where it is draws no weight
    goals3 = torch.tensor([[8.0, 14.0], [14.0, 8.0]])
    torch.testing.assert_close(reach_cost(two, robot, goals3, None, 3.0), costs)
