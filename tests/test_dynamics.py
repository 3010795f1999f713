import math

import numpy as np
import pytest
import torch

from vismpc.errors import CheckpointError, ConfigError, DatasetError
from vismpc.methods.keypoints.dynamics import (
    DynamicsConfig,
    DynamicsTraining,
    IdentityKeypoints,
    KeypointDynamics,
    TrajectoryArrays,
    WeightedKeypoints,
    load_dynamics,
    make_latent,
    multi_step_loss,
    se2_augment,
    se2_transform,
    split_latent,
    train_dynamics,
    window_starts,
)
from vismpc.train import TrainConfig

DT = 0.1


def box_trajectory(b=3, t=6, k=4, seed=0):
    """Rigid keypoints that translate with a pusher moving at constant commanded velocity."""
    g = torch.Generator().manual_seed(seed)
    vel = (torch.rand(b, 1, 2, generator=g) - 0.5) * 0.5
    actions = vel.expand(b, t, 2).clone()
    pusher = torch.rand(b, 1, 2, generator=g) * 0.1 + DT * torch.arange(t)[None, :, None] * vel
    shape = torch.rand(1, 1, k, 3, generator=g) * 0.05
    keypoints = shape + torch.cat([pusher + 0.03, torch.zeros(b, t, 1)], -1)[:, :, None]
    return keypoints, pusher, actions


def test_se2_identity_and_rigidity():
    kp, pu, act = box_trajectory()
    b = kp.shape[0]
    same = se2_transform(kp, pu, act, torch.zeros(b), torch.zeros(b, 2))
    for x, y in zip(same, (kp, pu, act), strict=False):
        assert torch.allclose(x, y)
    kp2, pu2, act2 = se2_augment(kp, pu, act, torch.Generator().manual_seed(1), translation=0.2)
    assert not torch.allclose(kp2, kp)
    pair = lambda x: torch.cdist(x.flatten(0, 1), x.flatten(0, 1))  # noqa: E731
    assert torch.allclose(pair(kp2), pair(kp), atol=1e-6)  # rigid distances between keypoints
    rel = lambda k, p: torch.linalg.vector_norm(k[..., :2] - p[:, :, None], dim=-1)  # noqa: E731
    assert torch.allclose(rel(kp2, pu2), rel(kp, pu), atol=1e-6)  # pusher-to-keypoint distances
    assert torch.allclose(kp2[..., 2], kp[..., 2])  # heights untouched
    assert torch.allclose(torch.linalg.vector_norm(act2, dim=-1), torch.linalg.vector_norm(act, dim=-1))
    # the kinematic relation pusher_{t+1} - pusher_t = dt * a_t holds before and after
    assert torch.allclose(pu[:, 1:] - pu[:, :-1], DT * act[:, :-1], atol=1e-6)
    assert torch.allclose(pu2[:, 1:] - pu2[:, :-1], DT * act2[:, :-1], atol=1e-6)


def test_se2_quarter_turn_known_answer():
    kp = torch.tensor([[[[1.0, 0.0, 0.5]]]])
    pu, act = torch.tensor([[[0.0, 2.0]]]), torch.tensor([[[1.0, 0.0]]])
    kp2, pu2, act2 = se2_transform(kp, pu, act, torch.tensor([math.pi / 2]), torch.tensor([[1.0, 1.0]]))
    assert torch.allclose(kp2, torch.tensor([[[[1.0, 2.0, 0.5]]]]), atol=1e-6)
    assert torch.allclose(pu2, torch.tensor([[[-1.0, 1.0]]]), atol=1e-6)
    assert torch.allclose(act2, torch.tensor([[[0.0, 1.0]]]), atol=1e-6)  # rotated, not translated


def test_weighted_keypoints_are_convex_combinations():
    wk = WeightedKeypoints(5, 3)
    with torch.no_grad():
        wk.alpha.normal_(0, 3)
    w = wk.weights
    assert w.shape == (3, 5) and (w >= 0).all() and torch.allclose(w.sum(-1), torch.ones(3))
    y = torch.randn(2, 7, 5, 3)
    out = wk(y)
    assert out.shape == (2, 7, 3, 3)
    assert torch.allclose(out, torch.einsum("ki,btid->btkd", w, y), atol=1e-6)
    lo, hi = y.min(-2, keepdim=True).values, y.max(-2, keepdim=True).values  # inside the bounding box
    assert (out >= lo - 1e-6).all() and (out <= hi + 1e-6).all()
    init = WeightedKeypoints(4).weights
    assert torch.allclose(init.diagonal(), torch.full((4,), 0.9)) and torch.equal(IdentityKeypoints(4)(y), y)
    with pytest.raises(ConfigError, match="n_out"):
        WeightedKeypoints(3, 4)


def test_windows_never_cross_episode_ends():
    ends = np.array([5, 12, 13, 20])
    starts = window_starts(ends, 4)
    begin = np.concatenate([[0], ends[:-1]])
    for s in starts:
        e = np.searchsorted(ends, s, side="right")
        assert begin[e] <= s and s + 4 <= ends[e]  # all frames inside one episode
    assert sorted(starts) == [0, 1, 5, 6, 7, 8, 13, 14, 15, 16]
    assert window_starts(ends, 4, episodes=np.array([1])).tolist() == [5, 6, 7, 8]


def linear_system(n_episodes=40, length=15, k=2, seed=0):
    """z_{t+1} = z_t + B a_t: every keypoint and the pusher move by dt * a_t (a pusher dragging the object)."""
    g = torch.Generator().manual_seed(seed)
    n = n_episodes * length
    actions = (torch.rand(n, 2, generator=g) - 0.5) * 0.5
    kp, pu = [], []
    for e in range(n_episodes):
        p0 = torch.rand(2, generator=g) * 0.2
        a = actions[e * length:(e + 1) * length]
        p = p0 + DT * torch.cat([torch.zeros(1, 2), a[:-1].cumsum(0)])
        pu.append(p)
        kp.append(torch.cat([p[:, None] + torch.tensor([[0.03, 0.0], [0.0, 0.03]])[:k], torch.zeros(length, k, 1)], -1))
    actions.view(n_episodes, length, 2)[:, -1] = 0  # the unexecuted last action, as in the dataset
    return torch.cat(kp), torch.cat(pu), actions, np.arange(1, n_episodes + 1) * length


class PerfectLinear(KeypointDynamics):
    """The true linear system: every keypoint and the pusher move by dt * a."""

    def forward(self, history, action):
        move = DT * action
        kp = torch.cat([move, torch.zeros_like(move[..., :1])], -1).repeat(*([1] * (move.dim() - 1)), self.n_keypoints)
        return history[..., -1, :] + torch.cat([kp, move], -1)


def test_multi_step_loss_zero_for_perfect_model():
    kp, pu, act, _ = linear_system(n_episodes=1, length=8)
    z = make_latent(kp, pu)[None]  # [1,T,dz]
    model = PerfectLinear(2, hidden=(8,), history=1)
    h = 5
    assert float(multi_step_loss(model, z[:, :h + 2], act[None, 1:1 + h])) < 1e-10
    assert float(multi_step_loss(model, z[:, :h + 2], act[None, 1:1 + h] + 0.1)) > 1e-4


def fit(tmp, kp, pu, act, ends, latent_map="identity", name="ck", model=None, **train):
    """Trains through the shared trainer; returns (dynamics, latent map, config, meta)."""
    data = TrajectoryArrays(*(np.asarray(x) for x in (kp, pu, act)), np.asarray(ends))
    train = {"device": "cpu", **train}
    result = train_dynamics(data, tmp / name, DynamicsTraining(model or DynamicsConfig(), TrainConfig(**train)),
                            latent_map, progress=False)
    return load_dynamics(result.path)


@pytest.mark.slow
def test_tiny_model_learns_linear_dynamics(tmp_path):
    kp, pu, act, ends = linear_system()
    cfg = DynamicsConfig(hidden=(64, 64), horizon=3, augment=True, val_fraction=0.2)
    model, latent_map, _, meta = fit(tmp_path, kp, pu, act, ends, model=cfg, epochs=25, lr=3e-3, batch_size=64)
    history = meta["training"]["history"]
    first, best = history[0]["val_loss"], meta["metrics"]["val_loss"]
    assert best < first / 10, (first, best)
    assert meta["training"]["best_step"] == history[int(np.argmin([h["val_loss"] for h in history]))]["step"]
    assert isinstance(latent_map, IdentityKeypoints) and not model.training


@pytest.mark.slow
def test_weighted_latent_map_trains_jointly_and_checkpoint_round_trips(tmp_path):
    kp, pu, act, ends = linear_system(n_episodes=12, length=10, k=2)
    model, latent_map, config, meta = fit(tmp_path, kp, pu, act, ends, "weighted", model=DynamicsConfig(
        hidden=(32, 32), horizon=2), epochs=2, lr=1e-2, batch_size=32, seed=3)
    assert not torch.equal(latent_map.alpha.detach(), WeightedKeypoints(2).alpha)  # α is trained with the dynamics
    assert any((tmp_path / "ck" / "tensorboard").iterdir())
    model2, map2, _, _ = load_dynamics(tmp_path / "ck")
    hist = make_latent(latent_map(kp[:4]), pu[:4])[None].expand(3, -1, -1)[:, :2]
    actions = torch.randn(3, 5, 2) * 0.1
    with torch.no_grad():
        assert torch.equal(model2.rollout(hist, actions), model.rollout(hist, actions))
        assert torch.equal(map2(kp[:4]), latent_map(kp[:4]))
    assert config["latent_map"] == "weighted" and meta["kind"] == "dynamics" and torch.equal(model2.z_std, model.z_std)
    with pytest.raises(CheckpointError):
        load_dynamics(tmp_path / "missing")


@pytest.mark.slow
def test_training_is_deterministic_and_validates_inputs(tmp_path):
    kp, pu, act, ends = linear_system(n_episodes=6, length=8)
    small = DynamicsConfig(hidden=(16,), horizon=2)
    a = fit(tmp_path, kp, pu, act, ends, name="a", model=small, epochs=2, batch_size=16)[3]["training"]["history"]
    b = fit(tmp_path, kp, pu, act, ends, name="b", model=small, epochs=2, batch_size=16)[3]["training"]["history"]
    assert a == b
    with pytest.raises(DatasetError, match="no training window"):
        fit(tmp_path, kp, pu, act, ends, name="c", model=DynamicsConfig(horizon=20), epochs=1)
    with pytest.raises(DatasetError, match="keypoints must be"):
        fit(tmp_path, kp[..., :2], pu, act, ends, name="d", model=small, epochs=1)
    with pytest.raises(DatasetError, match="episode_ends"):
        fit(tmp_path, kp, pu, act, ends[:-1], name="e", model=small, epochs=1)


def test_latent_split_round_trip():
    kp, pu = torch.randn(2, 3, 5, 3), torch.randn(2, 3, 2)
    z = make_latent(kp, pu)
    assert z.shape == (2, 3, 17)
    k2, p2 = split_latent(z)
    assert torch.equal(k2, kp) and torch.equal(p2, pu)


@pytest.mark.slow
@pytest.mark.parametrize("keep_spread", [False, True])
def test_spread_factor_keeps_weighted_keypoints_apart(keep_spread, tmp_path):
    """Independent keypoint noise makes the centroid the easiest latent to predict: without the
    spread factor W drifts toward uniform rows; with it each row stays on its own keypoint."""
    kp, pu, act, ends = linear_system(n_episodes=30, length=10, k=2)
    kp = kp + torch.randn(kp.shape, generator=torch.Generator().manual_seed(5)) * 0.01
    cfg = DynamicsConfig(hidden=(32, 32), horizon=2, keep_spread=keep_spread, augment=False)
    _, latent_map, _, _ = fit(tmp_path, kp, pu, act, ends, "weighted", model=cfg, epochs=15, lr=3e-2, batch_size=32)
    diag = float(latent_map.weights.detach().diagonal().mean())
    assert (diag > 0.85) if keep_spread else (diag < 0.8), diag


def test_presets_are_step_or_epoch_budgets_and_bad_keys_are_one_line_errors():
    from vismpc.methods.keypoints.dynamics import PRESETS

    cpu = PRESETS.make("cpu")
    assert cpu.train.epochs == 120 and cpu.train.schedule == "cosine" and cpu.train.max_time_s is None
    assert PRESETS.make("paper").train.epochs == 1000 and PRESETS.make("paper").train.lr == 1e-4
    with pytest.raises(ConfigError, match="unknown key"):
        PRESETS.make("cpu", {"train.epoch": 3})
    with pytest.raises(ConfigError, match="expected an integer"):
        PRESETS.make("cpu", {"train.epochs": "many"})
    with pytest.raises(ConfigError, match="unknown preset"):
        PRESETS.make("huge")
