"""CEM controller: sampler, update rule, bounds, finding a known optimum, seeds, particles."""

from __future__ import annotations

import math

import pytest
import torch
from scipy import stats
from tensordict import TensorDict

from tests.planning._toy import TargetSequence
from torchrl_pcm.keys import PLAN as PLAN_KEY
from torchrl_pcm.planning import CEMController, cem_update, truncated_normal


def test_truncated_normal_matches_scipy_per_dimension():
    g = torch.Generator().manual_seed(0)
    mean = torch.tensor([0.0, 0.9, -2.0, 5.0])
    std = torch.tensor([1.0, 0.3, 0.5, 1.0])
    low = torch.tensor([-1.0, 0.0, -1.0, -1.0])
    high = torch.tensor([1.0, 1.0, 1.0, 1.0])  # dims 2 and 3: far tails below / above the mean
    x = truncated_normal(mean, std, low, high, shape=(40000, 4), generator=g)
    assert x.dtype == torch.float32 and x.shape == (40000, 4)
    assert bool((x >= low).all() and (x <= high).all())
    for d in range(4):
        a, b = (low[d] - mean[d]) / std[d], (high[d] - mean[d]) / std[d]
        ref = stats.truncnorm(a.item(), b.item(), loc=mean[d].item(), scale=std[d].item())
        assert x[:, d].mean().item() == pytest.approx(ref.mean(), abs=0.01)
        assert x[:, d].std().item() == pytest.approx(ref.std(), abs=0.01)
        # Kolmogorov-Smirnov against the exact distribution
        assert stats.kstest(x[:, d].double().numpy(), ref.cdf).pvalue > 1e-3


def test_truncated_normal_seeded_and_rejects_bad_bounds():
    args = (torch.zeros(3), torch.ones(3), -1.0, 1.0, (5, 3))
    a = truncated_normal(*args, generator=torch.Generator().manual_seed(3))
    b = truncated_normal(*args, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match="low must be <= high"):
        truncated_normal(torch.zeros(1), torch.ones(1), 1.0, -1.0)


def test_cem_update_smoothing():
    mean, var = torch.full((2, 3, 1), 0.5), torch.full((2, 3, 1), 4.0)
    elites = torch.randn(2, 7, 3, 1)
    m, v = cem_update(mean, var, elites, alpha=0.1)
    em = elites.mean(1)
    ev = ((elites - em[:, None]) ** 2).mean(1)
    assert torch.allclose(m, 0.1 * 0.5 + 0.9 * em)
    assert torch.allclose(v, 0.1 * 4.0 + 0.9 * ev)


def _ctrl(dyn, **kw):
    settings = dict(planning_horizon=4, num_candidates=200, top_k=20, optim_steps=8, seed=0)
    settings.update(kw)
    return CEMController(dyn, **settings)


def _obs(t, batch=()):
    return TensorDict({"observation": torch.full((*batch, 1), float(t))}, list(batch))


def test_finds_known_best_sequence_better_than_random():
    g = torch.Generator().manual_seed(1)
    target = torch.rand(10, 3, generator=g) * 1.6 - 0.8
    dyn = TargetSequence(target, -1.0, 1.0)
    ctrl = _ctrl(dyn, write_plan=True)
    td = ctrl(_obs(0))
    plan = td[PLAN_KEY]
    assert plan.shape == (4, 3)
    # the executed action is the first action of the final mean
    assert torch.equal(td["action"], plan[0])
    err = (plan - target[:4]).abs().max().item()
    assert err < 0.1, f"CEM plan is {err:.3f} away from the known optimum"
    rand = torch.rand(1000, 4, 3, generator=g) * 2 - 1
    random_cost = ((rand - target[:4]) ** 2).sum((-1, -2)).mean().item()
    cem_cost = ((plan - target[:4]) ** 2).sum().item()
    assert cem_cost < 0.01 * random_cost


def test_actions_respect_per_dimension_bounds():
    # optimum outside the bounds in every dim: the best feasible plan is the nearest bound
    low, high = torch.tensor([-1.0, 0.0, 2.0]), torch.tensor([1.0, 0.5, 3.0])
    target = torch.tensor([[5.0, -5.0, 10.0]]).expand(10, 3)
    dyn = TargetSequence(target, low, high)
    ctrl = _ctrl(dyn, write_plan=True, optim_steps=25)
    for t in range(3):
        td = ctrl(_obs(t))
        a = td["action"]
        assert bool((a >= low).all() and (a <= high).all()), a
        assert bool((td[PLAN_KEY] >= low).all() and (td[PLAN_KEY] <= high).all())
    # truncated samples approach a bound from inside only: within 10% of each dim's range
    assert bool(((a - torch.tensor([1.0, 0.0, 3.0])).abs() <= 0.1 * (high - low)).all()), a


def test_bounds_default_from_dynamics_and_override():
    dyn = TargetSequence(torch.zeros(5, 2), -2.0, 2.0)
    assert torch.equal(_ctrl(dyn).action_high, torch.tensor([2.0, 2.0]))
    ctrl = _ctrl(dyn, action_low=[0.5, 0.5], action_high=[1.0, 1.0])
    a = ctrl(_obs(0))["action"]
    assert bool((a >= 0.5).all() and (a <= 1.0).all())
    with pytest.raises(ValueError, match="top_k"):
        _ctrl(dyn, top_k=500)


def test_warm_start_shifts_previous_plan():
    target = torch.linspace(-0.9, 0.9, 12)[:, None]
    dyn = TargetSequence(target, -1.0, 1.0)
    ctrl = _ctrl(dyn, write_plan=True, optim_steps=3)
    prev = ctrl(_obs(0))[PLAN_KEY]
    td = ctrl(_obs(1))
    init = td[("pcm", "plan_init")]
    assert torch.equal(init[:-1], prev[1:])
    assert torch.equal(init[-1], torch.zeros(1))  # middle of the bounds
    cold = _ctrl(dyn, write_plan=True, optim_steps=3, warm_start=False)
    cold(_obs(0))
    assert torch.equal(cold(_obs(1))[("pcm", "plan_init")], torch.zeros(4, 1))


def test_warm_start_improves_tracking_with_few_iterations():
    g = torch.Generator().manual_seed(2)
    target = torch.rand(30, 2, generator=g) * 1.6 - 0.8

    def tracking_error(warm):
        ctrl = _ctrl(TargetSequence(target, -1.0, 1.0), optim_steps=1, num_candidates=64,
                     top_k=8, warm_start=warm, init_std=0.3)
        return sum((ctrl(_obs(t))["action"] - target[t]).abs().sum().item() for t in range(20))

    warm, cold = tracking_error(True), tracking_error(False)
    assert warm < 0.8 * cold, (warm, cold)


def test_seeded_generator_reproducible_and_independent_of_global_rng():
    dyn = TargetSequence(torch.rand(6, 2), -1.0, 1.0)
    a = _ctrl(dyn, optim_steps=2, seed=5)(_obs(0))["action"]
    torch.manual_seed(123)
    b = _ctrl(dyn, optim_steps=2, seed=5)(_obs(0))["action"]
    c = _ctrl(dyn, optim_steps=2, seed=6)(_obs(0))["action"]
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_particles_average_repeated_candidates():
    class Noisy(TargetSequence):
        stochastic = True

        def rollout(self, plan_state, actions, generator=None):
            self.shapes.append(tuple(actions.shape))
            base = super().rollout(plan_state, actions)
            return base + torch.randn(base.shape, generator=generator)

    dyn = Noisy(torch.zeros(6, 1), -1.0, 1.0)
    dyn.shapes = []
    _ctrl(dyn, num_candidates=10, top_k=2, optim_steps=1, num_particles=3)(_obs(0))
    assert dyn.shapes == [(1, 30, 4, 1)]


def test_batch_of_envs_plans_each_row():
    target = torch.stack([torch.full((10,), -0.7), torch.full((10,), 0.6)], -1)  # [T, 2]

    class PerRow(TargetSequence):
        def rollout(self, plan_state, actions, generator=None):
            goal = torch.tensor([[-0.7], [0.6]])[:, None, None, :]  # row 0 wants -0.7, row 1 +0.6
            return -((actions - goal) ** 2).sum((-1, -2))

    dyn = PerRow(target[:, :1], -1.0, 1.0)
    a = _ctrl(dyn)(_obs(0, batch=(2,)))["action"]
    assert a.shape == (2, 1)
    assert a[0].item() == pytest.approx(-0.7, abs=0.05) and a[1].item() == pytest.approx(0.6, abs=0.05)


def test_nan_returns_are_never_elites():
    class NanForPositive(TargetSequence):
        def rollout(self, plan_state, actions, generator=None):
            r = -((actions - 0.9) ** 2).sum((-1, -2))
            return torch.where(actions[..., 0, 0] > 0, torch.full_like(r, math.nan), r)

    a = _ctrl(NanForPositive(torch.zeros(5, 1), -1.0, 1.0))(_obs(0))["action"]
    assert a.item() <= 0.05
