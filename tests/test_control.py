"""MPC controller in closed loop with the analytic world models through the Gymnasium API."""

import gymnasium
import numpy as np
import pytest
import torch

from vismpc.actions import ActionSpec
from vismpc.control import EpisodeRecord, Hook, MPCController, run_episode
from vismpc.costs import LatentL2Cost, TrackingCost, reference_window
from vismpc.errors import ConfigError, PlanningError
from vismpc.methods.analytic import (
    PointMassEnv,
    PointMassModel,
    PusherDiscCost,
    PusherDiscEnv,
    PusherDiscModel,
    PusherParams,
    pusher_step,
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


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mppi", "cem", "random", "gradient"])
def test_point_mass_reaches_goal_within_budget(name):
    env = PointMassEnv()
    options = {"start": [-0.8, -0.6], "goal": [0.7, 0.5]}
    env.reset(options=options)
    ctl = MPCController(PointMassModel(), LatentL2Cost(), small_planner(name))
    rec = run_episode(env, ctl, point_mass_goal(env), 60, options=options)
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
        rec = run_episode(env, MPCController(model, PusherDiscCost(), planner), env.goal, 100, seed=seed)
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
    rec = run_episode(env, MPCController(PointMassModel(), LatentL2Cost(), spy), point_mass_goal(env), 3, seed=0)
    assert isinstance(rec, EpisodeRecord)
    assert spy.warm_starts[0] is None
    for k in (1, 2):
        assert torch.equal(spy.warm_starts[k], shift_plan(rec.plan_sequences[k - 1], SPEC))
        assert torch.equal(spy.warm_starts[k][-1], torch.zeros(2))
    assert rec.plan_sequences.shape == (3, 4, 2)
    assert np.allclose(rec.actions, rec.plan_sequences[:, 0].numpy())
    assert np.isfinite(rec.predicted_costs).all() and (rec.plan_times_s > 0).all()
    assert rec.total_reward < 0


def test_controller_warm_start_can_be_disabled():
    env = PointMassEnv()
    spy = SpyPlanner()
    env.reset(seed=0)
    ctl = MPCController(PointMassModel(), LatentL2Cost(), spy, warm_start=False)
    run_episode(env, ctl, point_mass_goal(env), 3, seed=0)
    assert spy.warm_starts == [None, None, None]


def test_predicted_cost_is_the_plans_cost():
    env = PointMassEnv()
    obs, _ = env.reset(seed=1)
    model, goal = PointMassModel(), point_mass_goal(env)
    ctl = MPCController(model, LatentL2Cost(), small_planner("mppi"))
    ctl.observe(obs)
    record, state = ctl.plan(goal)
    expect = LatentL2Cost()(model.rollout(model.observe([obs]), record.plan[None]), goal).item()
    assert record.predicted_cost == pytest.approx(expect, rel=1e-5)
    assert torch.equal(state, model.observe([obs]))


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
    rec = run_episode(env, ctl, steps=30, options=options, goal_fn=lambda t: reference_window(reference, t, 10))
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


class EventLog(Hook):
    """Records the order of hook calls and what each saw."""

    def __init__(self):
        self.events, self.plans, self.steps = [], [], []

    def on_reset(self, obs, info, goal):
        self.events.append("reset")

    def on_plan(self, event):
        self.events.append("plan")
        self.plans.append((event.record.step, event.record.plan.clone(), np.array(event.obs)))

    def on_step(self, event):
        self.events.append("step")
        self.steps.append((event.index, event.record.action.copy()))

    def on_executed(self, event):
        self.events.append(f"executed {len(event.record.executed)}")

    def on_end(self, record):
        self.events.append("end")


def test_hooks_see_every_plan_and_every_real_step_in_order():
    env = PointMassEnv()
    log = EventLog()
    ctl = MPCController(PointMassModel(), LatentL2Cost(), SpyPlanner())
    rec = run_episode(env, ctl, torch.tensor([9.0, 9.0, 0.0, 0.0]), 5, repeat=2, seed=0, hooks=[log])
    assert log.events == ["reset", "plan", "step", "step", "executed 2", "plan", "step", "step", "executed 2",
                          "plan", "step", "executed 1", "end"]
    assert len(rec.plans) == 3 and len(rec.steps) == 5
    assert [p[0] for p in log.plans] == [0, 2, 4] == [p.step for p in rec.plans]
    assert [i for i, _ in log.steps] == list(range(5))
    for plan, (_, planned, _) in zip(rec.plans, log.plans, strict=True):  # the first action, held `repeat` steps
        assert np.allclose(plan.executed, planned[0].numpy()) and torch.equal(plan.plan, planned)
    assert np.allclose(rec.actions, np.concatenate([p.executed for p in rec.plans]))


class ContextSpy(PointMassModel):
    """Records the observation histories observe() is given."""

    def __init__(self):
        super().__init__()
        self.seen = []

    def observe(self, obs):
        self.seen.append([np.array(o) for o in obs])
        return super().observe(obs)


class Observations(Hook):
    def on_reset(self, obs, info, goal):
        self.all = [np.array(obs)]

    def on_step(self, event):
        self.all.append(np.array(event.obs))


def test_action_repeat_puts_every_real_observation_in_the_context():
    env = PointMassEnv()
    spy, seen = ContextSpy(), Observations()
    ctl = MPCController(spy, LatentL2Cost(), SpyPlanner(), context=3)
    run_episode(env, ctl, torch.zeros(4), 6, repeat=3, seed=0, hooks=[seen])
    o = seen.all  # o0 (reset) .. o6
    assert len(spy.seen) == 2
    assert len(spy.seen[0]) == 1 and np.allclose(spy.seen[0][0], o[0])
    assert len(spy.seen[1]) == 3 and all(np.allclose(a, b) for a, b in zip(spy.seen[1], o[1:4], strict=True))


class InfoEnv(PusherDiscEnv):
    """Puts a ground-truth secret in every info."""

    def reset(self, **kw):
        obs, info = super().reset(**kw)
        return obs, {**info, "secret": 1}

    def step(self, action):
        obs, r, term, trunc, info = super().step(action)
        return obs, r, term, trunc, {**info, "secret": 1}


class ObservationSpy(PusherDiscModel):
    def __init__(self):
        super().__init__()
        self.keys = set()

    def observe(self, obs):
        for o in obs:
            self.keys |= set(o)
        return super().observe(obs)


def test_world_models_get_observations_and_evaluation_gets_the_info():
    env, spy, log = InfoEnv(), ObservationSpy(), EventLog()
    rec = run_episode(env, MPCController(spy, PusherDiscCost(), small_planner("cem")), torch.zeros(2), 4, seed=0,
                      hooks=[log])
    assert spy.keys == {"pusher", "disc"}
    assert rec.initial_info["secret"] == 1 and rec.final_info["secret"] == 1
    assert all(s.info["secret"] == 1 for s in rec.steps) and log.events.count("step") == 4


def test_the_episode_stops_when_the_env_terminates():
    env = PointMassEnv()
    options = {"start": [0.0, 0.0], "goal": [0.0, 0.0]}  # at the goal: the first step terminates
    log = EventLog()
    rec = run_episode(env, MPCController(PointMassModel(), LatentL2Cost(), SpyPlanner()), torch.zeros(4), 10,
                      repeat=3, options=options, hooks=[log])
    assert len(rec.steps) == 1 and rec.success and rec.steps[0].terminated
    assert log.events == ["reset", "plan", "step", "executed 1", "end"]
