"""FQE adapter (d3rlpy): data conversion, raw observations for the policy, analytic values."""

from __future__ import annotations

import importlib
import sys

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_pcm.data import TrajectoryDataset

d3rlpy = pytest.importorskip("d3rlpy", reason="d3rlpy not installed (extra 'fqe')")

from torchrl_pcm.baselines.fqe import (  # noqa: E402
    FQESettings,
    PolicyAlgo,
    TransitionSampler,
    fit_fqe,
    fqe_evaluate,
    possible_values,
    require_d3rlpy,
    select_fqe_settings,
    to_d3rlpy_dataset,
)

GAMMA = 0.9
OFFSET = 100.0  # observations live in [100, 101]: scaled ones would be near 0


def _dataset(episodes=20, length=50, reward="action_sq", seed=0, terminate_first=False):
    """Random-walk-free toy MDP: s ~ U[OFFSET, OFFSET + 1]^2 i.i.d., actions U[-1, 1]."""
    g = torch.Generator().manual_seed(seed)
    rows = []
    for e in range(episodes):
        obs = OFFSET + torch.rand(length + 1, 2, generator=g)
        act = torch.rand(length, 1, generator=g) * 2 - 1
        rew = act ** 2 if reward == "action_sq" else torch.ones(length, 1)
        term = torch.zeros(length, 1, dtype=torch.bool)
        trunc = torch.zeros(length, 1, dtype=torch.bool)
        if terminate_first and e == 0:
            term[-1] = True
        else:
            trunc[-1] = True
        rows.append(TensorDict({
            "observation": obs[:-1], "action": act,
            "next": {"observation": obs[1:], "reward": rew, "terminated": term, "truncated": trunc,
                     "done": term | trunc},
            "episode": torch.full((length,), e, dtype=torch.long),
        }, [length]))
    return TrajectoryDataset(torch.cat(rows, 0))


class _Recorder(nn.Module):
    """Random-sign policy (a = +-1): its mean action 0 would give reward 0. Records its inputs."""

    def __init__(self):
        super().__init__()
        self.low, self.high = np.inf, -np.inf

    def forward(self, obs):
        self.low = min(self.low, float(obs.min()))
        self.high = max(self.high, float(obs.max()))
        return (torch.randint(0, 2, (*obs.shape[:-1], 1)) * 2 - 1).float()


SMALL = dict(n_steps=800, batch_size=64, hidden_units=(64, 64), learning_rate=1e-3,
             target_update_interval=8, action_samples=20)


def test_require_d3rlpy_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "d3rlpy", None)
    with pytest.raises(ImportError, match=r"torchrl-pcm\[fqe\]"):
        require_d3rlpy()


def test_package_imports_without_d3rlpy(monkeypatch):
    import torchrl_pcm.baselines as baselines
    import torchrl_pcm.baselines.fqe as fqe

    monkeypatch.setitem(sys.modules, "d3rlpy", None)  # "import d3rlpy" now raises ImportError
    try:
        importlib.reload(fqe)
        importlib.reload(baselines)
        assert callable(baselines.fqe_evaluate)
    finally:
        monkeypatch.undo()
        importlib.reload(fqe)
        importlib.reload(baselines)


def test_conversion_matches_dataset_transitions():
    ds = _dataset(episodes=3, length=5, terminate_first=True)
    buf = to_d3rlpy_dataset(ds, reward_scale=2.0)
    assert buf.transition_count == len(ds) == 15
    from d3rlpy.dataset import BasicTransitionPicker

    pick = BasicTransitionPicker()
    data = ds.data
    row = 0
    for ep in buf.episodes:
        for i in range(ep.transition_count):
            tr = pick(ep, i)
            np.testing.assert_allclose(tr.observation, data["observation"][row].numpy())
            np.testing.assert_allclose(tr.action, data["action"][row].numpy())
            np.testing.assert_allclose(tr.reward, data["next", "reward"][row].numpy() / 2.0, rtol=1e-6)
            terminal = bool(data["next", "terminated"][row])
            assert tr.terminal == float(terminal)
            if not terminal:  # truncated last steps keep their real next observation
                np.testing.assert_allclose(tr.next_observation, data["next", "observation"][row].numpy())
            row += 1
    assert row == len(ds)
    # the vectorised sampler draws exactly these transitions
    s = TransitionSampler(ds, reward_scale=2.0)
    np.testing.assert_allclose(s.rewards[:, 0], data["next", "reward"][:, 0].numpy() / 2.0, rtol=1e-6)
    assert s.terminals.sum() == 1 and s.terminals[4, 0] == 1 and (s.next_observations[4] == 0).all()
    np.testing.assert_allclose(s.next_observations[5:], data["next", "observation"][5:].numpy())


def test_policy_algo_unscales_what_d3rlpy_passes():
    from d3rlpy.preprocessing import StandardObservationScaler

    rec = _Recorder()
    pi = TensorDictModule(rec, in_keys=["observation"], out_keys=["action"])
    scaler = StandardObservationScaler(mean=np.array([OFFSET, OFFSET]), std=np.array([2.0, 2.0]))
    algo = PolicyAlgo(pi, observation_scaler=scaler)
    raw = torch.full((4, 2), OFFSET + 0.5)
    algo.impl.predict_best_action(scaler.transform(raw))
    assert rec.low == pytest.approx(OFFSET + 0.5, abs=1e-3) and rec.high == pytest.approx(OFFSET + 0.5, abs=1e-3)


def test_constant_reward_value_is_r_over_one_minus_gamma(recwarn):
    ds = _dataset(reward="constant")
    rec = _Recorder()
    pi = TensorDictModule(rec, in_keys=["observation"], out_keys=["action"])
    est = fqe_evaluate(ds, {"pi": pi}, gamma=GAMMA, settings=FQESettings(**SMALL), progress=False)
    assert est["pi"].value == pytest.approx(1.0 / (1.0 - GAMMA), rel=0.1)
    # at the top of the possible range, yet converged: no divergence warning
    assert not [w for w in recwarn if "diverged" in str(w.message)]
    # the policy only ever saw raw observations (scaled ones would be near 0)
    assert OFFSET - 1e-3 <= rec.low and rec.high <= OFFSET + 1 + 1e-3


def test_stochastic_target_is_sampled_not_averaged():
    # r = a^2, target a = +-1 at random: V = 1 / (1 - gamma) = 10; its mean action 0 would give 0.
    ds = _dataset(reward="action_sq")
    pi = TensorDictModule(_Recorder(), in_keys=["observation"], out_keys=["action"])
    fitted = fit_fqe(ds, pi, gamma=GAMMA, settings=FQESettings(**SMALL))
    starts = ds.initial_observations.numpy()
    value = fitted.value(starts, num_action_samples=20).mean()
    assert value == pytest.approx(1.0 / (1.0 - GAMMA), rel=0.12)
    # Q(s, 0) = 0 + gamma * V: the immediate reward a^2 was learned from the data
    q0 = fitted.q_value(starts, np.zeros((len(starts), 1), np.float32)).mean()
    assert q0 == pytest.approx(GAMMA / (1.0 - GAMMA), rel=0.15)
    assert value - q0 == pytest.approx(1.0, abs=0.4)


def test_possible_values_span_the_rewards_discounted_sum():
    ds = _dataset(reward="action_sq")  # rewards a^2 in [0, 1]
    r = ds.data["next", "reward"]
    low, high = possible_values(ds, GAMMA)
    assert low == 0.0 and high == pytest.approx(float(r.max()) / (1 - GAMMA))
    ds.data["next", "reward"] = r - 2.0  # all negative: the lowest is r_min / (1 - gamma), the highest 0
    low, high = possible_values(ds, GAMMA)
    assert low == pytest.approx(float(r.min() - 2.0) / (1 - GAMMA)) and high == 0.0
    assert possible_values(ds, 1.0) == (-np.inf, np.inf)


def test_a_diverged_estimate_is_named_in_a_warning(monkeypatch):
    import torchrl_pcm.baselines.fqe as fqe

    class Diverged:  # what a blown-up fit returns: values far above r_max / (1 - gamma) = 10
        steps, time_s, losses = 1, 0.0, [1e9]

        def value(self, starts, samples):
            return np.full(len(starts), 3.0e5)

    monkeypatch.setattr(fqe, "fit_fqe", lambda *a, **k: Diverged())
    ds = _dataset(reward="constant")
    with pytest.warns(RuntimeWarning, match=r"'pi' is 3e\+05, outside \[0, 10\].*diverged"):
        est = fqe_evaluate(ds, {"pi": None}, gamma=GAMMA, settings=FQESettings(**SMALL), progress=False)
    assert est["pi"].value == pytest.approx(3.0e5)  # reported, not altered


class _Constant(nn.Module):
    def __init__(self, action: float):
        super().__init__()
        self.action = action

    def forward(self, obs):
        return torch.full((*obs.shape[:-1], 1), self.action)


def _two_policy_dataset(length=50):
    """Episodes of a = 1 (reward 1 per step) then of a = 0 (reward 0), recorded under their names."""
    from torchrl_pcm.data import DatasetInfo

    ones, zeros = _dataset(episodes=10, length=length, seed=1).data, _dataset(episodes=10, length=length, seed=2).data
    ones["action"], zeros["action"] = torch.ones_like(ones["action"]), torch.zeros_like(zeros["action"])
    zeros["episode"] = zeros["episode"] + 10
    for td, pid in ((ones, 0), (zeros, 1)):
        td["next", "reward"] = td["action"] ** 2
        td["policy_id"] = torch.full((td.shape[0],), pid, dtype=torch.long)
    return TrajectoryDataset(torch.cat([ones, zeros]), info=DatasetInfo(env_id="toy", policy_names=["ones", "zeros"]))


def test_settings_are_selected_on_the_behaviour_policies_returns_in_the_data():
    ds = _two_policy_dataset()
    behaviour = {n: TensorDictModule(_Constant(a), in_keys=["observation"], out_keys=["action"])
                 for n, a in (("ones", 1.0), ("zeros", 0.0))}
    starved = FQESettings(**dict(SMALL, n_steps=2, learning_rate=1e-6))  # stays near its initial Q
    good = FQESettings(**SMALL)
    best, scores = select_fqe_settings(ds, behaviour, [starved, good], gamma=GAMMA, progress=False)
    assert best is good
    # scored against the hand-computed returns: sum_{t<50} 0.9^t for a = 1, and 0 for a = 0
    ones_value = (1 - GAMMA ** 50) / (1 - GAMMA)
    assert scores[1]["values"]["ones"] == pytest.approx(ones_value, rel=0.15)
    assert abs(scores[1]["values"]["zeros"]) < 0.15 * ones_value
    errors = [abs(scores[1]["values"][n] - v) for n, v in (("ones", ones_value), ("zeros", 0.0))]
    assert scores[1]["absolute_error"] == pytest.approx(np.mean(errors) / ones_value, rel=1e-6)
    assert scores[0]["absolute_error"] > 2 * scores[1]["absolute_error"]
    assert [s["n_steps"] for s in scores] == [2, SMALL["n_steps"]]


def test_settings_selection_rejects_what_it_cannot_score():
    ds = _two_policy_dataset(length=5)
    pi = TensorDictModule(_Constant(1.0), in_keys=["observation"], out_keys=["action"])
    with pytest.raises(ValueError, match="at least 2 behaviour policies"):
        select_fqe_settings(ds, {"ones": pi}, [FQESettings(**SMALL)])
    with pytest.raises(ValueError, match=r"\['other'\] have no episodes in the dataset; its policies are \['ones', 'zeros'\]"):
        select_fqe_settings(ds, {"ones": pi, "other": pi}, [FQESettings(**SMALL)])
    with pytest.raises(ValueError, match="at least one FQESettings"):
        select_fqe_settings(ds, {"ones": pi, "zeros": pi}, [])
    with pytest.raises(ValueError, match="same policies"):
        fqe_evaluate(ds, {"ones": pi}, initial_observations={"zeros": ds.initial_observations}, progress=False)


class _Coin(nn.Module):
    """a = 0 or 1 at random: Q(s, 1) - Q(s, 0) = 1 under r = a^2, so the drawn actions move the value."""

    def forward(self, obs):
        return torch.randint(0, 2, (*obs.shape[:-1], 1)).float()


def test_an_estimate_does_not_depend_on_the_policies_beside_it():
    ds = _dataset(reward="action_sq", episodes=6, length=20)
    coin = TensorDictModule(_Coin(), in_keys=["observation"], out_keys=["action"])
    settings = FQESettings(**dict(SMALL, n_steps=50, action_samples=3))
    alone = fqe_evaluate(ds, {"coin": coin}, gamma=GAMMA, settings=settings, progress=False)
    after = fqe_evaluate(ds, {"first": coin, "coin": coin}, gamma=GAMMA, settings=settings, progress=False)
    assert after["coin"].value == alone["coin"].value
    torch.manual_seed(123)  # nor on the global random state it starts from
    again = fqe_evaluate(ds, {"coin": coin}, gamma=GAMMA, settings=settings, progress=False)
    assert again["coin"].value == alone["coin"].value


def test_a_candidates_score_does_not_depend_on_its_place_in_the_grid():
    # the behaviour policies carry their own seeded noise (as the zoo's perturbations do): every
    # candidate's fits must see it from its seed, not where the previous candidate left it
    from torchrl_pcm.policies import GaussianNoise

    ds = _two_policy_dataset(length=10)
    behaviour = {n: GaussianNoise(TensorDictModule(_Constant(a), in_keys=["observation"], out_keys=["action"]),
                                  sigma=0.5, low=-1.0, high=1.0, seed=3) for n, a in (("ones", 1.0), ("zeros", 0.0))}
    settings = FQESettings(**dict(SMALL, n_steps=30, action_samples=2))
    _, scores = select_fqe_settings(ds, behaviour, [settings, settings], gamma=GAMMA, progress=False)
    assert scores[0]["values"] == scores[1]["values"]
