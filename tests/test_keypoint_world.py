import numpy as np
import pytest
import torch

from vismpc.errors import ConfigError
from vismpc.methods.keypoints.dynamics import KeypointDynamics, WeightedKeypoints, make_latent
from vismpc.methods.keypoints.world import (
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
    obj_only = KeypointLatentCost(pusher_weight=0.0, final_only=False)(pred, goal)
    assert torch.allclose(obj_only, torch.tensor([0.0, 9.0]), atol=1e-5)  # Σ_t 3 cm
    final = KeypointLatentCost()(pred, goal)  # default: the last step only
    assert torch.allclose(final, torch.tensor([0.0, 3.0]), atol=1e-5)
    both = KeypointLatentCost(pusher_weight=1.0, scale=1.0, final_only=False)(pred, goal)
    assert torch.allclose(both, torch.tensor([3 * 0.5 * 2**0.5, 0.09]), atol=1e-5)


def test_observe_env_matches_the_env_observation():
    from vismpc.envs import make_env
    from vismpc.evaluate.keypoints_push import observe_env

    env = make_env("top-down", height=16, width=16)
    obs, info = env.reset(seed=3)
    mine = observe_env(env)
    assert np.array_equal(mine["robot"], obs["robot"]) and np.array_equal(mine["rgb"]["top"], obs["rgb"]["top"])
    assert np.allclose(mine["info"]["object_points"], info["object_points"])
    env.close()


def test_gt3d_end_to_end_reduces_pose_error(tmp_path):
    """Collect a tiny dataset, train GT-3D dynamics briefly, and push the box towards an easy goal."""
    from vismpc.data.collect import collect
    from vismpc.evaluate.keypoints_push import evaluate_method, gt3d_factory, summarize
    from vismpc.methods.keypoints.dynamics import DynamicsConfig, gt3d_arrays, save_dynamics, train_dynamics
    from vismpc.planning import MPPIConfig

    small = {"height": 16, "width": 16}
    store = collect("top-down", tmp_path / "d.zarr", episodes=30, length=20, env_overrides=small, progress=False)
    data = gt3d_arrays(store)
    assert data.keypoints.shape == (600, 4, 3)
    cfg = DynamicsConfig(hidden=(128, 128), horizon=5, epochs=30, lr=1e-3, batch_size=64, device="cpu", relative=True)
    model, latent_map, metrics = train_dynamics(data.keypoints, data.pusher, data.actions, data.episode_ends,
                                                None, cfg, progress=False)
    assert metrics["best_val_loss"] < metrics["history"][0]["val_loss"] / 3
    path = save_dynamics(tmp_path / "gt3d", model, latent_map, cfg)
    planner = MPPIConfig(samples=200, iterations=2, horizon=5)
    results = evaluate_method("top-down", gt3d_factory(path), [2], 15, planner, seed=0, env_overrides=small,
                              record_frames=True, task_start="reset")  # an easy task: a short push
    (r,) = results
    assert r.final_error[0] < 0.7 * r.init_error[0], (r.init_error, r.final_error)
    assert len(r.step_errors) == 15 and len(r.frames) == 16 and r.frames[0].shape == (16, 16, 3)
    assert summarize(results)["final_cm"] == r.final_error[0]


def test_observe_encodes_each_history_frame_once():
    """The controller passes the same observation objects every step: each is encoded only once."""
    import numpy as np

    from vismpc.methods.keypoints.dynamics import IdentityKeypoints, KeypointDynamics
    from vismpc.methods.keypoints.world import KeypointWorldModel

    calls = []

    def encoder(obs):
        calls.append(obs["t"])
        return torch.full((4, 3), float(obs["t"]))

    model = KeypointWorldModel(KeypointDynamics(4, (8, 8), 1), IdentityKeypoints(4), encoder)
    frames = [{"t": t, "robot": np.zeros(4, np.float32)} for t in range(4)]
    for t in range(1, 5):
        state = model.observe(frames[max(0, t - 2):t])
        assert torch.equal(state.history[-1, :12], torch.full((12,), float(t - 1)))
    assert calls == [0, 1, 2, 3]
