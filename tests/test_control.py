"""MPC controller in closed loop with the analytic world models through the Gymnasium API."""

import gymnasium
import numpy as np
import pytest
import torch

from vismpc.actions import ActionSpec
from vismpc.control import EpisodeRecord, MPCController
from vismpc.costs import LatentL2Cost, TrackingCost, reference_window
from vismpc.errors import ConfigError, PlanningError
from vismpc.methods.analytic import (
    PointMassEnv,
    PointMassModel,
    PusherDiscCost,
    PusherDiscEnv,
    PusherDiscModel,
    pusher_step,
    PusherParams,
)
from vismpc.planning import (
    CEMConfig,
    CEMPlanner,
    GradientShootingConfig,
    GradientShootingPlanner,
    MPPIConfig,
    MPPIPlanner,
    RandomShootingConfig,
    RandomShootingPlanner,
    shift_plan,
)

SPEC = ActionSpec.box([-1.0, -1.0], [1.0, 1.0])


def small_planner(name, horizon=10, seed=0):
    if name == "mppi":
        return MPPIPlanner(SPEC, MPPIConfig(samples=100, iterations=2, horizon=horizon), seed=seed)
    if name == "cem":
        return CEMPlanner(SPEC, CEMConfig(horizon=horizon, population=100, elites=10, iterations=2), seed=seed)
    if name == "random":
        return RandomShootingPlanner(SPEC, RandomShootingConfig(horizon=horizon, samples=1000), seed=seed)
    return GradientShootingPlanner(SPEC, GradientShootingConfig(horizon=horizon, restarts=4, steps=10), seed=seed)


def point_mass_goal(env):
    return torch.cat([torch.as_tensor(env.goal), torch.zeros(2)])  # at the goal, at rest


@pytest.mark.parametrize("name", ["mppi", "cem", "random", "gradient"])
def test_point_mass_reaches_goal_within_budget(name):
    env = PointMassEnv()
    options = {"start": [-0.8, -0.6], "goal": [0.7, 0.5]}
    env.reset(options=options)
    ctl = MPCController(PointMassModel(), LatentL2Cost(), small_planner(name))
    rec = ctl.run_episode(env, point_mass_goal(env), max_steps=60, options=options)
    assert rec.success, rec.final_info
    assert len(rec.steps) < 60
    assert rec.final_info["distance"] < env.tolerance


def test_a_random_policy_does_not_reach_the_goal():
    """The closed-loop tests can fail: random actions do not solve the same task."""
    env = PointMassEnv()
    env.action_space.seed(0)
    env.reset(options={"start": [-0.8, -0.6], "goal": [0.7, 0.5]})
    info = {"success": False}
    for _ in range(60):
        _, _, terminated, _, info = env.step(env.action_space.sample())
        if terminated:
            break
    assert not info["success"]


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_pusher_pushes_disc_to_goal(precision):
    successes = []
    for seed in range(3):
        env = PusherDiscEnv()
        env.reset(seed=seed)
        model = PusherDiscModel(precision=precision)
        planner = MPPIPlanner(model.spec, MPPIConfig(samples=200, iterations=2, horizon=10), seed=seed)
        rec = MPCController(model, PusherDiscCost(), planner).run_episode(env, env.goal, max_steps=100, seed=seed)
        successes.append(rec.success)
    assert all(successes)


def test_pusher_contact_moves_disc_only_on_contact():
    p = PusherParams()
    far = torch.tensor([-0.5, 0.0, 0.0, 0.0])
    assert torch.equal(pusher_step(far, torch.tensor([1.0, 0.0]), p)[2:], torch.zeros(2))
    # pusher ends at x=-0.1, disc at 0 with reach 0.15 -> disc pushed to x=0.05
    near = torch.tensor([-0.2, 0.0, 0.0, 0.0])
    out = pusher_step(near, torch.tensor([1.0, 0.0]), p)
    assert torch.allclose(out, torch.tensor([-0.1, 0.0, 0.05, 0.0]))


def test_bf16_rollout_runs_in_bf16_and_matches_fp32():
    state = torch.tensor([-0.3, 0.0, 0.0, 0.0])
    actions = torch.rand(8, 10, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    fp32 = PusherDiscModel().rollout(state, actions)
    bf16 = PusherDiscModel(precision="bf16").rollout(state, actions)
    assert bf16.states.dtype == torch.bfloat16
    assert torch.allclose(bf16.states.float(), fp32.states, atol=0.03)
    with pytest.raises(ConfigError):
        PusherDiscModel(precision="fp8")


class SpyPlanner:
    """Records warm starts; returns a fixed increasing plan."""

    def __init__(self, horizon=4):
        self.horizon, self.spec, self.warm_starts, self.calls = horizon, SPEC, [], 0

    def plan(self, objective, warm_start=None):
        self.warm_starts.append(None if warm_start is None else warm_start.clone())
        self.calls += 1
        plan = torch.linspace(-0.5, 0.5, self.horizon * 2).reshape(self.horizon, 2) * self.calls / 4
        self.last_cost = float(objective(plan[None])[0])
        return plan


def test_controller_warm_starts_with_the_shifted_plan_and_records_steps():
    env = PointMassEnv()
    spy = SpyPlanner()
    env.reset(seed=0)
    rec = MPCController(PointMassModel(), LatentL2Cost(), spy).run_episode(env, point_mass_goal(env), max_steps=3, seed=0)
    assert isinstance(rec, EpisodeRecord)
    assert spy.warm_starts[0] is None
    for k in (1, 2):
        assert torch.equal(spy.warm_starts[k], shift_plan(rec.plans[k - 1], SPEC))
        assert torch.equal(spy.warm_starts[k][-1], torch.zeros(2))
    assert rec.plans.shape == (3, 4, 2)
    assert np.allclose(rec.actions, rec.plans[:, 0].numpy())
    assert np.isfinite(rec.predicted_costs).all() and (rec.plan_times_s > 0).all()
    assert rec.total_reward < 0


def test_controller_warm_start_can_be_disabled():
    env = PointMassEnv()
    spy = SpyPlanner()
    env.reset(seed=0)
    ctl = MPCController(PointMassModel(), LatentL2Cost(), spy, warm_start=False)
    ctl.run_episode(env, point_mass_goal(env), max_steps=3, seed=0)
    assert spy.warm_starts == [None, None, None]


def test_predicted_cost_is_the_plans_cost():
    env = PointMassEnv()
    obs, _ = env.reset(seed=1)
    model, goal = PointMassModel(), point_mass_goal(env)
    ctl = MPCController(model, LatentL2Cost(), small_planner("mppi"))
    ctl.act(obs, goal)
    step = ctl.steps[-1]
    expect = LatentL2Cost()(model.rollout(model.observe([obs]), step.plan[None]), goal).item()
    assert step.predicted_cost == pytest.approx(expect, rel=1e-5)


def test_tracking_a_reference_with_goal_fn():
    """Eq. 19 in closed loop: follow a demonstration of the point mass, one window per step."""
    env = PointMassEnv()
    demo_env = PointMassEnv()
    options = {"start": [0.0, 0.0], "goal": [9.0, 9.0]}  # unreachable goal: never terminates
    obs, _ = demo_env.reset(options=options)
    demo = [obs]
    for t in range(30):
        obs, *_ = demo_env.step(np.array([np.cos(t / 5), np.sin(t / 5)], np.float32))
        demo.append(obs)
    reference = torch.as_tensor(np.stack(demo))  # [31,4]
    ctl = MPCController(PointMassModel(), TrackingCost(), small_planner("mppi"))
    rec = ctl.run_episode(env, max_steps=30, options=options,
                          goal_fn=lambda step, info: reference_window(reference, step, 10))
    assert len(rec.steps) == 30
    final = env.state[:2]
    assert torch.linalg.vector_norm(final - reference[30, :2]) < 0.1


def test_controller_runs_any_gymnasium_env_with_dict_observations():
    env = PusherDiscEnv()
    assert isinstance(env.observation_space, gymnasium.spaces.Dict)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains({k: v.astype(np.float32) for k, v in obs.items()})
    ctl = MPCController(PusherDiscModel(), PusherDiscCost(), small_planner("cem"))
    action = ctl.act(obs, env.goal)
    assert env.action_space.contains(action)


def test_planning_error_propagates_from_the_controller():
    env = PointMassEnv()
    obs, _ = env.reset(seed=0)
    nan_cost = lambda pred, goal: pred.latents.sum((1, 2)) * float("nan")
    with pytest.raises(PlanningError):
        MPCController(PointMassModel(), nan_cost, small_planner("mppi")).act(obs, point_mass_goal(env))
