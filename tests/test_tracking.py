"""Trajectory tracking of one demonstration (keypoint paper §3.4, eq. 19): the cost, the window, the
scripted references and a short closed-loop tracking run with the ground-truth point model."""

import numpy as np
import pytest
import torch

from vismpc.costs import TrackingCost, reference_window
from vismpc.envs import make_env
from vismpc.envs.tasks import pose_error
from vismpc.errors import ConfigError
from vismpc.evaluate.tracking_tasks import REFERENCES, perturbations, record_demonstration
from vismpc.mpc import wrap_env


def test_the_tracking_cost_of_the_models_own_rollout_is_zero():
    from vismpc.methods.keypoints.dynamics import IdentityKeypoints, KeypointDynamics
    from vismpc.methods.keypoints.world import KeypointState, KeypointWorldModel

    torch.manual_seed(0)
    dyn = KeypointDynamics(2, hidden=(16,), history=1)
    model = KeypointWorldModel(dyn, IdentityKeypoints(2), lambda obs: torch.zeros(2, 3))
    state = KeypointState(torch.randn(dyn.history + 1, 8))
    actions = torch.rand(5, 4, 2) - 0.5
    pred = model.rollout(state, actions)
    own = TrackingCost()(model.rollout(state, actions[:1]), pred.latents[0])
    assert own.item() < 1e-9  # batch 1 vs batch 5: float rounding only
    costs = TrackingCost()(pred, pred.latents[0])
    assert costs[0] == 0 and (costs[1:] > 0).all()
    ref = torch.arange(6.0)[:, None]
    assert reference_window(ref, 3, 4).squeeze(1).tolist() == [4.0, 5.0, 5.0, 5.0]  # padded with the last state


@pytest.fixture(scope="module")
def env():
    e = wrap_env(make_env("top-down", height=32, width=32), ground_truth=True)
    yield e
    e.close()


@pytest.mark.slow
def test_the_references_move_the_box_differently_and_are_deterministic(env):
    moves = {}
    for name in REFERENCES:
        demo = record_demonstration(env, name)
        assert len(demo.observations) == len(demo.actions) + 1 == len(demo.object_poses)
        moves[name] = pose_error(demo.object_poses[0], demo.final_pose)
        assert moves[name][0] > 8.0, (name, moves[name])  # every demonstration pushes the box at least 8 cm
    assert moves["straight"][1] < 5.0 and moves["side"][1] > 30.0  # a push through the centre barely turns it
    again = record_demonstration(env, "arc")
    assert np.allclose(again.final_pose, record_demonstration(env, "arc").final_pose)
    with pytest.raises(ConfigError, match="unknown reference"):
        record_demonstration(env, "loop")
    offsets = perturbations(5, 0)
    assert np.all(offsets[0] == 0) and np.abs(offsets[1:, :2]).max() <= 0.04 and np.abs(offsets[:, 2]).max() <= 0.53


@pytest.mark.slow
def test_sds_tracks_the_straight_demonstration_from_a_perturbed_start():
    from vismpc.api import SHIPPED
    from vismpc.evaluate.keypoints_push import KeypointModelFactory
    from vismpc.evaluate.tracking_tasks import track
    from vismpc.mpc import KEYPOINT

    base = make_env("top-down")
    env = wrap_env(base)
    model = KeypointModelFactory(SHIPPED / "dynamics", SHIPPED / "keypoints", SHIPPED / "descriptors", "bf16")(base)
    demo = record_demonstration(env, "straight")
    offset = np.array([0.015, -0.015, np.radians(10)])
    r = track(env, model, demo, offset, KEYPOINT.with_planner("mppi", {"samples": 200}), extra_steps=4)
    env.close()
    moved_cm, _ = pose_error(demo.object_poses[0], demo.final_pose)
    assert r.offset == pytest.approx([1.5, -1.5, 10.0]) and moved_cm > 15
    assert r.final_cm < 5.0, r  # the box follows the 21 cm demonstration to within a few cm of its end
