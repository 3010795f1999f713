import numpy as np
import pytest
import torch

from vismpc.errors import ConfigError
from vismpc.models.dynamics import KeypointDynamics, WeightedKeypoints, make_latent
from vismpc.models.keypoint_world import (
    GroundTruthPointsEncoder,
    KeypointLatentCost,
    KeypointPrediction,
    KeypointWorldModel,
)


def gt_obs(points, pusher):
    """A minimal observation: the robot state and the env info the GT-3D encoder reads."""
    return {"robot": np.array([*pusher, 0.0, 0.0], np.float32), "info": {"object_points": np.asarray(points)[None]}}


def small_model(precision="fp32", seed=0):
    torch.manual_seed(seed)
    dyn = KeypointDynamics(4, hidden=(32, 32), history=1)
    return KeypointWorldModel(dyn, WeightedKeypoints(4), GroundTruthPointsEncoder(), precision=precision)


def test_gt_encoder_reads_info_and_fails_clearly():
    pts = np.arange(12, dtype=np.float32).reshape(4, 3)
    assert torch.equal(GroundTruthPointsEncoder()(gt_obs(pts, (0, 0))), torch.as_tensor(pts))
    with pytest.raises(ConfigError, match="obs\\['info'\\]"):
        GroundTruthPointsEncoder()({"robot": np.zeros(4)})


def test_observe_pads_history_and_rollout_is_batched():
    model = small_model()
    pts = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32) * 0.05
    o1, o2 = gt_obs(pts, (0.1, 0.0)), gt_obs(pts + 0.01, (0.12, 0.0))
    z1 = model.encode(o1)
    assert z1.shape == (14,) and torch.allclose(z1[-2:], torch.tensor([0.1, 0.0]))
    assert torch.allclose(z1[:12], model.latent_map(torch.as_tensor(pts)).flatten())
    one = model.observe([o1])
    assert torch.equal(one.history, torch.stack([z1, z1]))  # the oldest repeated
    state = model.observe([o1, o1, o2])  # only the last l+1 = 2 are used
    assert torch.equal(state.history, torch.stack([z1, model.encode(o2)]))
    actions = torch.randn(7, 5, 2) * 0.2
    pred = model.rollout(state, actions)
    assert pred.latents.shape == (7, 5, 14) and pred.keypoints.shape == (7, 5, 4, 3) and pred.pusher.shape == (7, 5, 2)
    with torch.no_grad():
        direct = model.dynamics.rollout(state.history.expand(7, -1, -1), actions)
    assert torch.allclose(pred.latents, direct)
    single = model.rollout(state, actions[2:3])  # no cross-talk between samples
    assert torch.allclose(single.latents[0], pred.latents[2], atol=1e-6)


def test_bf16_rollout_close_to_fp32():
    fp32, bf16 = small_model("fp32"), small_model("bf16")
    obs = gt_obs(np.full((4, 3), 0.05, np.float32), (0.0, 0.1))
    actions = torch.randn(16, 10, 2) * 0.2
    a = fp32.rollout(fp32.observe([obs]), actions).latents
    b = bf16.rollout(bf16.observe([obs]), actions).latents
    assert b.dtype == torch.float32
    delta = (a - fp32.observe([obs]).history[-1]).abs().max()
    assert (a - b).abs().max() < 0.05 * delta + 1e-4
    with pytest.raises(ConfigError, match="precision"):
        small_model("fp8")


def test_latent_cost_weights_pusher():
    goal = make_latent(torch.zeros(4, 3), torch.zeros(2))
    kp = torch.zeros(2, 3, 4, 3)
    kp[1, :, 0, 0] = 0.03  # sample 1: one keypoint 3 cm off at every step
    pusher = torch.zeros(2, 3, 2)
    pusher[0] = 0.5  # sample 0: only the pusher is off
    pred = KeypointPrediction(make_latent(kp, pusher))
    obj_only = KeypointLatentCost(pusher_weight=0.0)(pred, goal)
    assert torch.allclose(obj_only, torch.tensor([0.0, 9.0]), atol=1e-5)  # Σ_t 3 cm
    both = KeypointLatentCost(pusher_weight=1.0, scale=1.0)(pred, goal)
    assert torch.allclose(both, torch.tensor([3 * 0.5 * 2**0.5, 0.09]), atol=1e-5)
