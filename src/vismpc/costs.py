"""Planning costs: pure tensor functions of predictions and goals, `[B]` per sequence, lower is better.

Pixel coordinates are (row, col), i.e. (y, x), in pixels, with pixel centres at integers.
Shapes: `B` sequences, `H` horizon, `P` designated pixels, `h,w` image size, `D` latent size.
The small dataclasses at the end adapt the functions to the `Cost` protocol
`cost(pred, goal) -> [B]` by reading a named field of the model's prediction.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor


# ---- pixel-distance costs (Visual Foresight §5.1) ----------------------------------------------
def _pixel_weights(weights: Tensor | None, p: int, like: Tensor) -> Tensor:
    if weights is None:
        return torch.ones(p, device=like.device, dtype=like.dtype)
    return torch.as_tensor(weights, device=like.device, dtype=like.dtype)


def goal_distance_maps(goals: Tensor, size: tuple[int, int]) -> Tensor:
    """Euclidean distance `[P,h,w]` of every pixel (row, col) to each goal pixel `goals [P,2]`."""
    h, w = size
    rows = torch.arange(h, device=goals.device, dtype=goals.dtype)
    cols = torch.arange(w, device=goals.device, dtype=goals.dtype)
    dr = rows[None, :, None] - goals[:, 0, None, None]
    dc = cols[None, None, :] - goals[:, 1, None, None]
    return torch.sqrt(dr**2 + dc**2)


def expected_pixel_distance(pixel_dists: Tensor, goals: Tensor, weights: Tensor | None = None) -> Tensor:
    """Eq. 5: Σ_t Σ_p w_p E_{d ~ P_{t,p}} ||d - g_p||_2, costs `[B]`.

    pixel_dists `[B,H,P,h,w]`: per-step distributions of designated pixels (each sums to 1 over h,w);
    goals `[P,2]` (row, col); weights `[P]` (default all 1).
    """
    dist = goal_distance_maps(goals.to(pixel_dists.dtype), pixel_dists.shape[-2:])  # [P,h,w]
    per = torch.einsum("bhpyx,pyx->bhp", pixel_dists, dist)
    return per.sum(1) @ _pixel_weights(weights, goals.shape[0], per)


def bilinear_at(maps: Tensor, points: Tensor) -> Tensor:
    """Values of `maps [...,P,h,w]` at float (row, col) `points [P,2]`, bilinear, zero outside: `[...,P]`."""
    from vismpc.ops import sample_per_channel

    lead, (p, h, w) = maps.shape[:-3], maps.shape[-3:]
    flat = maps.reshape(-1, p, h, w)
    pts = points.to(maps.dtype).expand(flat.shape[0], -1, -1)
    return sample_per_channel(flat, pts, padding="zeros").reshape(*lead, p)


def goal_point_cost(pixel_dists: Tensor, goals: Tensor, weights: Tensor | None = None) -> Tensor:
    """Eq. 6 as a cost: -Σ_t Σ_p w_p P_{t,p}(g_p), `[B]` (the paper's Σ P_t(g) is a score to
    maximise, so it is negated here). pixel_dists `[B,H,P,h,w]`, goals `[P,2]` (row, col)."""
    at_goal = bilinear_at(pixel_dists, goals.to(pixel_dists.dtype))  # [B,H,P]
    return -(at_goal.sum(1) @ _pixel_weights(weights, goals.shape[0], at_goal))


def reach_cost(pixel_dists: Tensor, robot: Tensor, goals: Tensor, weights: Tensor | None, offset: float) -> Tensor:
    """Ours (not in the papers): Σ_t ||r_t - c_t||_2, how far the robot's predicted pixel r_t is from
    the pushing spot c_t = μ_t - offset · (g - μ_t) / ||g - μ_t||, `offset` pixels behind the
    designated pixels' predicted mean μ_t on the side away from their goal g, both averaged with
    weights w_p · ||μ_{1,p} - g_p|| (the pixels that still have a way to go: a tracker's sources of
    one pixel alike, an obstacle whose goal is where it is not at all); costs `[B]`.

    The spot moves with the object's prediction, so a push towards the goal with the robot behind
    the object costs nothing here, while a sequence that leaves the object alone is still ranked by
    how near it brings the robot to where a push would start: the gradient eq. 5 lacks until a
    sample touches the object. pixel_dists `[B,H,P,h,w]`, robot `[B,H,2]` and goals `[P,2]` (row,
    col, one image's coordinates), weights `[P]` (default all 1)."""
    from vismpc.nn.warp import expected_position

    means = expected_position(pixel_dists.float())  # [B,H,P,2]
    w = _pixel_weights(weights, goals.shape[0], means).clamp_min(0)
    w = w * torch.linalg.vector_norm(means[:, 0].mean(0) - goals.to(means), dim=-1)  # [P]
    w = w / w.sum().clamp_min(1e-12)
    mean = torch.einsum("bhpk,p->bhk", means, w)  # [B,H,2]
    away = (goals.float() * w[:, None]).sum(0).to(mean) - mean
    spot = mean - offset * away / torch.linalg.vector_norm(away, dim=-1, keepdim=True).clamp_min(1e-6)
    return torch.linalg.vector_norm(robot.float() - spot, dim=-1).sum(1)


# ---- registration weighting (Visual Foresight §5.2.2) ------------------------------------------
def registration_weights(photometric_errors: Tensor, eps: float = 1e-6) -> Tensor:
    """Eq. 10: λ_i = e_i^{-1} / Σ_j e_j^{-1} over the last dim of `photometric_errors [...,N]`,
    where e_i = ||I_i(d_i) - Î_i(d_i)||_2 >= 0 (eps keeps zero errors finite)."""
    inv = 1.0 / (photometric_errors + eps)
    return inv / inv.sum(-1, keepdim=True)


def registration_weighted_cost(costs: Tensor, photometric_errors: Tensor, eps: float = 1e-6) -> Tensor:
    """c = Σ_i λ_i c_i for per-source costs `costs [B,N]` and errors `[N]` or `[B,N]`: `[B]`."""
    return (registration_weights(photometric_errors, eps) * costs).sum(-1)


# ---- latent costs (Keypoints into the Future §9.2, eq. 19) -------------------------------------
def latent_l2(latents: Tensor, goal: Tensor, squared: bool = False, final_only: bool = False) -> Tensor:
    """Σ_t ||z_t - z*||_2 (or squared) of predicted latents `[B,H,D]` to a goal `[D]` or `[B,D]`;
    `final_only` keeps only the last step. Returns `[B]` in float32."""
    goal = goal.to(latents.dtype)
    diff = latents - (goal[:, None] if goal.dim() == 2 else goal)
    if final_only:
        diff = diff[:, -1:]
    if squared:
        return (diff.float() ** 2).sum((1, 2))
    return torch.linalg.vector_norm(diff.float(), dim=-1).sum(1)


def trajectory_tracking(latents: Tensor, reference: Tensor) -> Tensor:
    """Eq. 19 as a cost: Σ_t ||z_t - z_t*||_2^2 for latents `[B,H,D]` and a reference `[H,D]`: `[B]`."""
    return ((latents.float() - reference.float()) ** 2).sum((-1, -2))


def reference_window(reference: Tensor, start: int, horizon: int) -> Tensor:
    """Steps `start+1 .. start+horizon` of a demonstration `[T,D]` (the states the next H actions
    should reach), padded with its last state: `[H,D]`."""
    idx = torch.arange(start + 1, start + 1 + horizon, device=reference.device).clamp_max(reference.shape[0] - 1)
    return reference[idx]


def classifier_cost(success_prob: Tensor) -> Tensor:
    """Visual Foresight §5.4.2: the negative predicted success probability; `[B]` or `[B,H]`
    (summed over steps) -> `[B]`."""
    p = success_prob.float()
    return -(p.sum(1) if p.dim() == 2 else p)


# ---- interaction-seeking exploration (ours, `vismpc.seeking`) ----------------------------------
def interaction_cost(images: Tensor, robot_masks: Tensor, image: Tensor, robot_mask: Tensor, attraction: Tensor,
                     change: float = 1.0, contact: float = 1.0, tol: float = 0.05) -> Tensor:
    """Interaction-seeking collection's cost (ours), `[B]`, lower is better:

        -(change · mean_{t,p} relu(|Î_t(p) - I(p)|_∞ - tol) (1 - m(p)) (1 - m̂_t(p))
          + contact · mean_{t,p} m̂_t(p) F(p))

    The first term is the predicted change of the pixels that are the robot's neither now (m) nor at
    step t (m̂_t), i.e. what the plan moves other than the robot; the second the predicted robot's
    overlap with the attraction map F (the objects now, blurred), i.e. reaching them, which comes
    before every push and which a model trained on random data predicts well (the robot's own motion
    is most of what it saw). images `[B,H,3,h,w]` predicted, in [0,1]; robot_masks `[B,H,h,w]`;
    image `[3,h,w]` now; robot_mask `[h,w]` now; attraction `[h,w]`; tol: changes below it (of 1)
    are the model's blur."""
    moved = ((images - image).abs().amax(2) - tol).clamp_min(0) * (1 - robot_mask) * (1 - robot_masks)
    return -(change * moved.mean((1, 2, 3)) + contact * (robot_masks * attraction).mean((1, 2, 3)))

# ---- Cost-protocol adapters ---------------------------------------------------------------------
@dataclass
class PixelDistanceCost:
    """Eq. 5 (kind='expected') or eq. 6 (kind='goal_point') on `pred.<field> [B,H,P,h,w]`;
    goal: goal pixels `[P,2]` (row, col). `final_only`: the last predicted step alone instead of the
    paper's sum over all H (a plan is then judged by where it leaves the pixels, not how soon they move)."""

    weights: Sequence[float] | None = None
    kind: str = "expected"
    field: str = "pixel_dists"
    final_only: bool = False

    def weight_tensor(self) -> Tensor | None:
        """The per-pixel weights `[P]` (None: all 1)."""
        return None if self.weights is None else torch.tensor(self.weights)

    def __call__(self, pred, goal: Tensor) -> Tensor:
        fn = {"expected": expected_pixel_distance, "goal_point": goal_point_cost}[self.kind]
        w = self.weight_tensor()
        dists = getattr(pred, self.field)
        return fn(dists[:, -1:] if self.final_only else dists, goal, w)


@dataclass
class ReachingPixelCost(PixelDistanceCost):
    """`PixelDistanceCost` + `reach` x `reach_cost` (ours) with the robot's pixels `robot(pred) ->
    [B,H,2]` (e.g. its predicted position projected into the image) and the designated pixels'
    `weights`; `offset`: the pushing spot's distance behind them, pixels. Trackers that re-weight the
    designated pixels (`weights`) re-weight both terms."""

    reach: float = 1.0
    robot: Callable | None = None
    offset: float = 3.0

    def __call__(self, pred, goal: Tensor) -> Tensor:
        reach = reach_cost(getattr(pred, self.field), self.robot(pred), goal, self.weight_tensor(), self.offset)
        return super().__call__(pred, goal) + self.reach * reach


@dataclass
class LatentL2Cost:
    """`latent_l2` on `pred.<field> [B,H,D]`; goal: a latent `[D]`."""

    squared: bool = False
    final_only: bool = False
    field: str = "latents"

    def __call__(self, pred, goal: Tensor) -> Tensor:
        return latent_l2(getattr(pred, self.field), goal, self.squared, self.final_only)


@dataclass
class TrackingCost:
    """Eq. 19 on `pred.<field> [B,H,D]`; goal: the reference window `[H,D]`."""

    field: str = "latents"

    def __call__(self, pred, goal: Tensor) -> Tensor:
        return trajectory_tracking(getattr(pred, self.field), goal)


@dataclass
class ClassifierCost:
    """Hook for a goal classifier: `classifier(pred, goal) -> success probability [B] or [B,H]`."""

    classifier: Callable

    def __call__(self, pred, goal) -> Tensor:
        return classifier_cost(self.classifier(pred, goal))


@dataclass
class InteractionGoal:
    """What `InteractionCost` compares a plan's predictions with: the image now `[3,h,w]`, the robot's
    mask now `[h,w]` and the attraction map `[h,w]` (`interaction_cost`)."""

    image: Tensor
    robot_mask: Tensor
    attraction: Tensor


@dataclass
class InteractionCost:
    """`interaction_cost` on `pred.images [B,H,3,h,w]`, with the robot's masks `region(pred.robot)`
    (`region`: robot vectors `[...,R]` -> masks `[...,h,w]`, e.g. `vismpc.data.robot_region.RobotRegion`);
    goal: an `InteractionGoal`. With `novelty` > 0, minus `novelty · mean_t min(ν(r̂_t), cap)`: ν the
    predicted robot state's distance from the states the data visited (`RobotRegion.novelty`), for what
    a single image cannot show, e.g. a fingertip above an object under a top-down camera looks like one
    touching it."""

    region: Callable
    change: float = 1.0
    contact: float = 1.0
    tol: float = 0.05
    novelty: float = 0.0        # weight of exploring the robot's own state (`region.novelty`), 0: off
    novelty_cap: float = 3.0    # novelty counts up to this many `spread`s (beyond, the model has not seen it)

    def __call__(self, pred, goal: InteractionGoal) -> Tensor:
        masks = self.region(pred.robot).to(pred.images)
        cost = interaction_cost(pred.images, masks, goal.image.to(pred.images), goal.robot_mask.to(pred.images),
                                goal.attraction.to(pred.images), self.change, self.contact, self.tol)
        if self.novelty:
            cost = cost - self.novelty * self.region.novelty(pred.robot).clamp(max=self.novelty_cap).mean(1).to(cost)
        return cost


@dataclass
class SumCost:
    """Σ_k weight_k · cost_k(pred, goal) over `terms` of (weight, cost)."""

    terms: Sequence[tuple[float, Callable]]

    def __call__(self, pred, goal) -> Tensor:
        return sum(w * c(pred, goal) for w, c in self.terms)
