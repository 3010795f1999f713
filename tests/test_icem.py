"""iCEM (Pinneri et al. 2020): the colored noise's spectrum and variance, β = 0 with no kept elites
and no decay drawing exactly the CEM's samples, the decaying population, elites kept across
iterations and into the next MPC step, and the rollout count every planner reports."""

import pytest
import torch

from vismpc.actions import ActionSpec, Continuous, Discrete
from vismpc.errors import ConfigError
from vismpc.planning import CEMConfig, CEMPlanner, ICEMConfig, ICEMPlanner, colored_noise, make_planner, shift_plan

SPEC = ActionSpec.box([-1.0, -1.0], [1.0, 1.0])
MIXED = ActionSpec((Continuous(-1.0, 1.0), Discrete((-1.0, 1.0)), Discrete((0.0, 1.0, 2.0))))


def recording(objective):
    """`objective` that also keeps every batch of actions it scores."""
    seen = []

    def f(actions):
        seen.append(actions.clone())
        return objective(actions)
    return f, seen


def spread(a):
    return ((a - 0.4) ** 2).sum((1, 2))


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0, 3.0])
def test_colored_noise_power_spectrum_follows_beta_with_unit_variance(beta):
    x = colored_noise(3000, 64, 2, beta, torch.Generator().manual_seed(1)).double()  # [N,T,C]
    assert x.shape == (3000, 64, 2)
    power = (torch.fft.rfft(x, dim=1).abs() ** 2).mean((0, 2))[1:-1]  # without f = 0 and Nyquist
    f = torch.fft.rfftfreq(64, dtype=torch.float64)[1:-1]
    design = torch.stack([f.log(), torch.ones_like(f)], 1)
    slope = torch.linalg.lstsq(design, power.log()[:, None]).solution[0, 0].item()
    assert slope == pytest.approx(-beta, abs=0.1)
    assert x.var(0).mean().item() == pytest.approx(1.0, abs=0.05)  # per step, over samples


def test_colored_noise_is_temporally_correlated_for_short_horizons():
    x = colored_noise(20000, 5, 1, 2.0, torch.Generator().manual_seed(0))[..., 0]
    assert x.var(0).min() > 0.9 and x.var(0).max() < 1.1
    lag1 = torch.corrcoef(torch.stack([x[:, :-1].flatten(), x[:, 1:].flatten()]))[0, 1]
    white = colored_noise(20000, 5, 1, 0.0, torch.Generator().manual_seed(0))[..., 0]
    lag1_white = torch.corrcoef(torch.stack([white[:, :-1].flatten(), white[:, 1:].flatten()]))[0, 1]
    assert lag1 > 0.3 and abs(lag1_white) < 0.05  # 0.35 at 5 steps: the lowest frequency is 1/5


@pytest.mark.parametrize("spec", [SPEC, MIXED], ids=["continuous", "mixed"])
def test_beta_zero_no_memory_no_decay_draws_the_cems_samples_exactly(spec):
    cfg = dict(horizon=4, population=50, elites=5, iterations=3)
    cem = CEMPlanner(spec, CEMConfig(**cfg), seed=3)
    icem = ICEMPlanner(spec, ICEMConfig(**cfg, beta=0.0, decay=1.0, keep_elites=0.0), seed=3)
    f_cem, seen_cem = recording(spread)
    f_icem, seen_icem = recording(spread)
    warm = None
    for _ in range(3):  # three MPC steps, warm-started
        plan_cem, plan_icem = cem.plan(f_cem, warm), icem.plan(f_icem, warm)
        torch.testing.assert_close(plan_icem, plan_cem, rtol=0, atol=0)
        warm = shift_plan(plan_cem, spec)
    assert len(seen_cem) == len(seen_icem) == 9
    for a, b in zip(seen_cem, seen_icem, strict=True):
        torch.testing.assert_close(b, a, rtol=0, atol=0)


def test_population_decays_and_rollouts_are_counted():
    planner = ICEMPlanner(SPEC, ICEMConfig(horizon=3, population=100, elites=10, iterations=4, decay=2.0))
    f, seen = recording(spread)
    planner.plan(f)
    assert [len(a) for a in seen] == [100, 50, 25, 20]  # 100 / 2^i, never below 2 elites
    assert planner.rollouts == 195
    cem = make_planner("cem", SPEC, {"horizon": 3, "population": 30, "iterations": 2})
    cem.plan(spread)
    assert cem.rollouts == 60


def test_kept_elites_join_the_next_iteration_and_the_next_step_shifted():
    cfg = ICEMConfig(horizon=4, population=40, elites=10, iterations=2, keep_elites=0.3, beta=2.0)
    planner = ICEMPlanner(SPEC, cfg, seed=0)
    costs_of = {}

    def f(actions):
        c = spread(actions)
        for a, v in zip(actions, c, strict=True):
            costs_of[tuple(a.flatten().tolist())] = float(v)
        return c
    first = planner.plan(f)
    assert planner.memory.shape == (3, 4, 2)  # round(0.3 * 10) elites, full actions
    kept = planner.memory.clone()
    _, seen = recording(spread)
    f2, seen = recording(spread)
    planner.plan(f2, shift_plan(first, SPEC))
    torch.testing.assert_close(seen[0][-3:], kept)  # the last samples of the next step's first iteration
    # the kept elites were shifted: their first three steps are the last three of sequences scored before
    scored = {k[2:] for k in costs_of}
    assert all(tuple(k[:-1].flatten().tolist()) in scored for k in kept)
    planner.plan(spread)  # no warm start: a new episode forgets the kept elites
    assert planner.memory is not None  # ... and keeps this plan's for the step after it
    assert not any(torch.equal(m, k) for m in planner.memory for k in kept)


def test_icem_is_registered_with_validated_options():
    planner = make_planner("icem", MIXED, {"horizon": 3, "beta": 1.5})
    assert isinstance(planner, ICEMPlanner) and planner.config.beta == 1.5
    for bad in ({"beta": -1.0}, {"decay": 0.5}, {"keep_elites": 1.5}, {"beta": float("nan")}):
        with pytest.raises(ConfigError):
            make_planner("icem", SPEC, bad)
