"""Planners: known minimisers, bounds, determinism, NaN handling, warm start, discrete dims, and
MPPI against a plain reference implementation of Keypoints into the Future eqs. 16-18."""

import pytest
import torch

from vismpc.actions import ActionSpec, Continuous, Discrete
from vismpc.errors import ConfigError, PlanningError
from vismpc.planning import (
    CEMConfig,
    CEMPlanner,
    GradientShootingConfig,
    GradientShootingPlanner,
    ICEMConfig,
    ICEMPlanner,
    MPPIConfig,
    MPPIPlanner,
    RandomShootingConfig,
    RandomShootingPlanner,
    shift_plan,
)
from vismpc.planning.mppi import noise_filter_matrix

SPEC = ActionSpec.box([-1.0, -1.0], [1.0, 1.0])
TARGET = torch.tensor([[0.3, -0.5], [0.7, 0.1], [-0.2, 0.9]])  # [H=3, A=2], inside the bounds


def quadratic(target):
    return lambda a: ((a - target) ** 2).sum((1, 2))


def make(name, spec=SPEC, horizon=3, seed=0, **kw):
    """Small, test-sized planners."""
    if name == "cem":
        cfg = dict(horizon=horizon, population=200, elites=20, iterations=10)
        return CEMPlanner(spec, CEMConfig(**{**cfg, **kw}), seed=seed)
    if name == "icem":
        cfg = dict(horizon=horizon, population=200, elites=20, iterations=10)
        return ICEMPlanner(spec, ICEMConfig(**{**cfg, **kw}), seed=seed)
    if name == "mppi":
        cfg = dict(horizon=horizon, samples=500, iterations=10, noise_std=0.2, temperature=50.0)
        return MPPIPlanner(spec, MPPIConfig(**{**cfg, **kw}), seed=seed)
    if name == "random":
        config = RandomShootingConfig(**{**dict(horizon=horizon, samples=5000), **kw})
        return RandomShootingPlanner(spec, config, seed=seed)
    cfg = dict(horizon=horizon, restarts=4, steps=100)
    return GradientShootingPlanner(spec, GradientShootingConfig(**{**cfg, **kw}), seed=seed)


ALL = ["cem", "icem", "mppi", "random", "gradient"]
TOL = {"cem": 0.01, "icem": 0.01, "mppi": 0.03, "random": 0.3, "gradient": 1e-3}  # cost at the returned plan


@pytest.mark.parametrize("name", ALL)
def test_quadratic_known_minimiser(name):
    planner = make(name)
    plan = planner.plan(quadratic(TARGET))
    assert plan.shape == (3, 2)
    cost = quadratic(TARGET)(plan[None]).item()
    assert cost < TOL[name]
    assert planner.last_cost == pytest.approx(cost, rel=1e-5)
    if name != "random":
        assert torch.allclose(plan, TARGET, atol=0.15)


@pytest.mark.parametrize("name", ALL)
def test_bounds_respected_with_minimiser_outside(name):
    spec = ActionSpec.box([-1.0, 0.0], [1.0, 0.5])
    target = torch.tensor([[2.0, -3.0]] * 3)
    seen = []

    def objective(a):
        seen.append(a.detach().clone())
        return quadratic(target)(a)

    plan = make(name, spec).plan(objective)
    assert spec.contains(plan)
    assert all(spec.contains(a) for a in seen)
    # the constrained minimiser is the corner (1, 0)
    assert torch.allclose(plan, torch.tensor([[1.0, 0.0]] * 3), atol=0.35 if name == "random" else 0.1)


@pytest.mark.parametrize("name", ALL)
def test_deterministic_for_a_seed(name):
    a = make(name, seed=3).plan(quadratic(TARGET))
    b = make(name, seed=3).plan(quadratic(TARGET))
    c = make(name, seed=4).plan(quadratic(TARGET))
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


@pytest.mark.parametrize("name", ALL)
def test_explicit_generator_is_used(name):
    planner = make(name)
    g = torch.Generator().manual_seed(7)
    planner.generator = g
    state = g.get_state().clone()
    planner.plan(quadratic(TARGET))
    assert not torch.equal(g.get_state(), state)


@pytest.mark.parametrize("name", ALL)
def test_nan_and_inf_samples_never_win(name):
    """Costs are NaN where a[0,0] > 0 and inf where a[0,1] > 0.5; the true minimiser lies in the NaN
    region, so a planner that let NaN win would return a[0,0] > 0."""
    target = torch.tensor([[0.5, 0.9]] * 3)

    def objective(a):
        c = quadratic(target)(a)
        c = torch.where(a[:, 0, 0] > 0, torch.full_like(c, float("nan")), c)
        return torch.where(a[:, 0, 1] > 0.5, torch.full_like(c, float("inf")), c)

    planner = make(name)
    plan = planner.plan(objective)
    assert plan[0, 0] <= 0 and plan[0, 1] <= 0.5
    assert torch.isfinite(torch.tensor(planner.last_cost))


@pytest.mark.parametrize("name", ALL)
def test_all_invalid_raises_planning_error(name):
    def objective(a):
        return torch.full((a.shape[0],), float("nan")) + a.sum((1, 2)) * 0

    with pytest.raises(PlanningError, match="NaN or infinite"):
        planner = make(name, **({"steps": 2} if name == "gradient" else {}))
        planner.plan(objective)


def test_objective_with_wrong_shape_raises():
    with pytest.raises(PlanningError, match="shape"):
        make("cem").plan(lambda a: a.sum(-1))


def test_gradient_shooting_needs_differentiable_objective():
    with pytest.raises(PlanningError, match="differentiable"):
        make("gradient").plan(lambda a: quadratic(TARGET)(a.detach()))


def test_bad_configs_raise_config_error():
    with pytest.raises(ConfigError):
        CEMConfig(population=5, elites=10)
    with pytest.raises(ConfigError):
        MPPIConfig(beta=0.0)
    with pytest.raises(ConfigError):
        make("cem").plan(quadratic(TARGET), warm_start=torch.zeros(4, 2))


# ---- CEM warm start (Visual Foresight §6) ---------------------------------------------------------
def test_shift_plan_drops_first_action_and_appends_neutral():
    plan = torch.arange(8.0).reshape(4, 2) / 10
    spec = ActionSpec.box([-1.0, 0.0], [1.0, 1.0])
    shifted = shift_plan(plan, spec)
    assert torch.equal(shifted[:3], plan[1:])
    assert torch.equal(shifted[3], torch.tensor([0.0, 0.5]))


def test_cem_warm_start_mean_and_variance():
    cfg = CEMConfig(horizon=5, population=4000, elites=10, iterations=1, init_std=0.4, warm_std_scale=0.25)
    planner = CEMPlanner(SPEC, cfg, seed=0)
    warm = torch.tensor([[0.1, -0.1], [0.2, -0.2], [0.3, -0.3], [0.4, -0.4], [0.0, 0.0]])
    mean, std, _ = planner.initial_distribution(warm)
    assert torch.equal(mean, warm)
    assert torch.allclose(std[:4], torch.full((4, 2), 0.1))
    assert torch.allclose(std[4], torch.full((2,), 0.4))
    cold_mean, cold_std, _ = planner.initial_distribution(None)
    assert torch.equal(cold_mean, torch.zeros(5, 2)) and torch.allclose(cold_std, torch.full((5, 2), 0.4))
    # the first iteration's samples really come from that distribution
    seen = []
    planner.plan(lambda a: seen.append(a.clone()) or a.sum((1, 2)), warm_start=warm)
    samples = seen[0]
    assert torch.allclose(samples.mean(0), warm, atol=0.03)
    assert torch.allclose(samples.std(0)[:4], torch.full((4, 2), 0.1), atol=0.01)
    assert torch.allclose(samples.std(0)[4], torch.full((2,), 0.4), atol=0.03)


def test_cem_smoothing_mixes_old_and_refit_distribution():
    def run(smoothing):
        cfg = CEMConfig(horizon=3, population=100, elites=10, iterations=1, smoothing=smoothing)
        planner = CEMPlanner(SPEC, cfg, seed=0)
        planner.plan(quadratic(torch.full((3, 2), 0.8)))
        return planner.final_mean, planner.final_std

    mean0, std0 = run(0.0)
    mean5, std5 = run(0.5)
    assert torch.allclose(mean5, 0.5 * 0.0 + 0.5 * mean0)
    assert torch.allclose(std5, 0.5 * 0.5 + 0.5 * std0)  # initial std: 0.5 of the half-range 1


# ---- discrete action dimensions -------------------------------------------------------------------
MIXED = ActionSpec((Continuous(-1.0, 1.0), Discrete((-1.0, 1.0)), Discrete((0.0, 1.0, 2.0))))


def gripper_objective(actions):
    """A 1-D point moves by a[0] only on steps where the gripper a[1] == 1 and the gear a[2] == 2
    (gear 1 moves it half as far, gear 0 not at all); the goal at 8.5 needs >= 9 of 10 full steps."""
    gear = actions[..., 2] / 2
    x = (actions[..., 0] * (actions[..., 1] > 0) * gear).sum(1)
    return (x - 8.5).abs()


def test_discrete_dims_take_allowed_values_and_cem_finds_the_choice():
    seen = []
    cfg = CEMConfig(horizon=10, population=300, elites=30, iterations=8)
    planner = CEMPlanner(MIXED, cfg, seed=0)
    plan = planner.plan(lambda a: seen.append(a.clone()) or gripper_objective(a))
    for a in seen + [plan[None]]:
        assert set(a[..., 1].unique().tolist()) <= {-1.0, 1.0}
        assert set(a[..., 2].unique().tolist()) <= {0.0, 1.0, 2.0}
    assert gripper_objective(plan[None]).item() < 0.1
    assert (plan[:, 1] == 1).sum() >= 9 and (plan[:, 2] == 2).sum() >= 9
    # the categorical converged on the winning choices
    assert (planner.final_probs[:, 0, 1] > 0.8).sum() >= 8


@pytest.mark.parametrize("name", ["icem", "mppi", "random", "gradient"])
def test_discrete_dims_allowed_in_every_planner(name):
    seen = []
    options = {"samples": 200} if name in ("mppi", "random") else {"iterations": 3} if name == "icem" else {"steps": 5}
    planner = make(name, MIXED, horizon=4, **options)
    plan = planner.plan(lambda a: seen.append(a.detach().clone()) or gripper_objective(a))
    for a in seen + [plan[None]]:
        assert MIXED.contains(a)


def test_cem_warm_start_concentrates_discrete_choice():
    cfg = CEMConfig(horizon=4, population=2000, elites=10, iterations=1, warm_discrete_keep=0.9)
    planner = CEMPlanner(MIXED, cfg, seed=0)
    warm = torch.tensor([[0.0, 1.0, 2.0]] * 3 + [[0.0, -1.0, 0.0]])
    _, _, probs = planner.initial_distribution(warm)
    assert torch.allclose(probs[:3, 0], torch.tensor([0.05, 0.95, 0.0]))  # padded third choice
    assert torch.allclose(probs[:3, 1], torch.tensor([0.1 / 3, 0.1 / 3, 0.9 + 0.1 / 3]))
    assert torch.allclose(probs[3, 0], torch.tensor([0.5, 0.5, 0.0]))  # last step keeps full exploration


# ---- MPPI against eqs. 16-18 -----------------------------------------------------------------------
def reference_mppi(objective, n, m, h, a_dim, beta, gamma, sigma, low, high, seed):
    """Eqs. 16-18 written plainly with loops over samples and time (same random draws)."""
    g = torch.Generator().manual_seed(seed)
    mu = torch.zeros(h, a_dim)
    best, best_cost = None, float("inf")
    for _ in range(m):
        u = (torch.randn(h, n, a_dim, generator=g) * sigma).transpose(0, 1)  # eq. 17 (drawn time-major)
        acts = torch.zeros(n, h, a_dim)
        for i in range(n):
            prev = torch.zeros(a_dim)  # n_{t<0} = 0
            for t in range(h):
                noise = beta * u[i, t] + (1 - beta) * prev  # eq. 18
                prev = noise
                acts[i, t] = torch.clamp(mu[t] + noise, low, high)  # eq. 16
        costs = objective(acts)
        rewards = -costs
        weights = [torch.exp(gamma * (rewards[k] - rewards.max())) for k in range(n)]
        total = sum(weights)
        mu = sum(weights[k] * acts[k] for k in range(n)) / total
        k = int(torch.argmin(costs))
        if costs[k] < best_cost:
            best, best_cost = acts[k].clone(), float(costs[k])
    return mu, best


def test_mppi_matches_reference_eqs_16_to_18():
    target = torch.tensor([[0.5, -0.4]] * 6)
    cfg = MPPIConfig(samples=64, iterations=3, horizon=6, beta=0.7, temperature=5.0, noise_std=0.6)
    planner = MPPIPlanner(SPEC, cfg, seed=11)
    plan = planner.plan(quadratic(target))
    mu, best = reference_mppi(quadratic(target), 64, 3, 6, 2, 0.7, 5.0, 0.6, -1.0, 1.0, seed=11)
    assert torch.allclose(planner.final_mean, mu, atol=1e-5)
    assert torch.allclose(plan, best, atol=1e-6)


def test_noise_filter_matrix_is_the_recursion():
    u = torch.randn(5, 3)
    n, prev = torch.zeros(5, 3), torch.zeros(3)
    for t in range(5):
        prev = 0.7 * u[t] + 0.3 * prev
        n[t] = prev
    assert torch.allclose(noise_filter_matrix(5, 0.7) @ u, n, atol=1e-6)


def test_mppi_paper_defaults():
    cfg = MPPIConfig()
    assert (cfg.samples, cfg.iterations, cfg.horizon, cfg.beta) == (1000, 3, 10, 0.7)


# ---- mixed continuous + discrete actions in closed loop (VF §6) ------------------------------------
class GraspLine:
    """An analytic 1-D pick-or-push world: state (gripper x, object x, held), action (velocity v in
    [-1,1], close in {0,1}), 0.1 s steps. Closed within 5 cm of the object, the gripper holds it and
    carries it at full speed; open, it pushes the object ahead of itself but only at half speed."""

    radius, dt = 0.05, 0.1

    def observe(self, obs):
        return torch.as_tensor(obs[-1], dtype=torch.float32)

    def step(self, s, a):
        g, o = s[..., 0], s[..., 1]
        held = (a[..., 1] > 0.5) & ((g - o).abs() <= self.radius + 1e-4)
        g_new = g + a[..., 0] * self.dt
        pushing = ~held & (g_new > o - self.radius) & (g < o)
        g_new = torch.where(pushing, g + 0.5 * a[..., 0] * self.dt, g_new)
        o_new = torch.where(held, o + (g_new - g), torch.where(pushing, torch.maximum(o, g_new + self.radius), o))
        return torch.stack([g_new, o_new, held.float()], -1)

    def rollout(self, state, actions):
        s, out = state.expand(actions.shape[0], -1), []
        for t in range(actions.shape[1]):
            s = self.step(s, actions[:, t])
            out.append(s)
        return torch.stack(out, 1)  # [B,H,3]


def test_mixed_cem_picks_the_cheaper_discrete_branch_and_commits_to_it_under_the_warm_start():
    from vismpc.control import MPCController

    world, goal = GraspLine(), 0.8  # pushing at half speed gets the object to 0.675 at best in 10 steps
    spec = ActionSpec((Continuous(-1.0, 1.0), Discrete((0.0, 1.0))))
    cost = lambda pred, goal: (pred[:, :, 1] - goal).abs().sum(1)  # noqa: E731  summed over the horizon (§6)
    cfg = CEMConfig(horizon=10, population=300, elites=20, iterations=8)
    start = torch.tensor([0.0, 0.3, 0.0])
    plan = CEMPlanner(spec, cfg, seed=0).plan(lambda a: cost(world.rollout(start, a), goal))
    push_only = ActionSpec((Continuous(-1.0, 1.0), Discrete((0.0,))))
    pushed = CEMPlanner(push_only, cfg, seed=0).plan(lambda a: cost(world.rollout(start, a), goal))
    grasp_cost, push_cost = (cost(world.rollout(start, p[None]), goal).item() for p in (plan, pushed))
    assert grasp_cost < push_cost - 0.5  # carrying beats pushing at half speed
    assert plan[:, 1].sum() >= 5 and world.rollout(start, plan[None])[0, -1, 2] == 1
    # closed loop, replanning every step from the warm start: once it holds the object it keeps it
    controller = MPCController(world, cost, CEMPlanner(spec, cfg, seed=1))
    state, closes, held = start, [], []
    for _ in range(10):
        action = torch.as_tensor(controller.act(state.numpy(), goal))
        state = world.step(state, action)
        closes.append(int(action[1])), held.append(int(state[2]))
        if abs(state[1].item() - goal) < 0.01:
            break
    first = held.index(1)  # it grasped, and carried the object to the goal without letting go
    assert all(held[first:]) and all(closes[first:]) and len(held) <= 8, (closes, held)
