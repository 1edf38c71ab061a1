"""evaluate(): exact values on hand-built models, termination masking, seeding, batching."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_pcm.envs import PCMEnv
from torchrl_pcm.evaluation import ValueEstimate, evaluate, rollout_returns
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

OBS, ACT = 11, 3


def known_model(reward=2.0, height_step=0.0, policy_conditioned=True):
    """Tiny model with (almost) deterministic dynamics: delta ~= delta_mean, reward ~= reward_mean."""
    cfg = WorldModelConfig(OBS, ACT, policy_conditioned=policy_conditioned, hidden_size=16,
                           num_layers=2, encoder_hidden_size=8, encoder_layers=1,
                           embedding_size=4, decoder_hidden_size=8, decoder_layers=2)
    model = PolicyConditionedWorldModel(cfg)
    dm = torch.zeros(OBS)
    dm[0] = height_step
    model.set_normalization(dict(
        obs_mean=torch.zeros(OBS), obs_std=torch.ones(OBS), delta_mean=dm,
        delta_std=torch.full((OBS,), 1e-8), reward_mean=torch.tensor([reward]),
        reward_std=torch.tensor([1e-8]),
    ))
    return model


def starts(n=4, height=1.25):
    obs = torch.zeros(n, OBS)
    obs[:, 0] = height
    return obs


class Constant(nn.Module):
    def __init__(self, value):
        super().__init__()
        self.value = value

    def forward(self, obs):
        return torch.full((*obs.shape[:-1], ACT), self.value)


def constant_policy(value):
    return TensorDictModule(Constant(value), ["observation"], ["action"])


def test_constant_reward_gives_discounted_sum():
    gamma, c, horizon = 0.9, 2.0, 30
    est = evaluate(known_model(c), {"a": constant_policy(0.1)}, num_rollouts=5, max_steps=horizon,
                   gamma=gamma, initial_observations=starts(), termination="none", progress=False)
    e = est["a"]
    expected = c * (1 - gamma ** horizon) / (1 - gamma)
    assert isinstance(e, ValueEstimate)
    assert e.value == pytest.approx(expected, rel=1e-5)
    assert e.undiscounted == pytest.approx(c * horizon, rel=1e-5)
    assert e.lengths == [horizon] * 5 and e.num_nonfinite == 0
    assert e.stderr == pytest.approx(0.0, abs=1e-4) and e.gamma == gamma
    assert e.ci_low == pytest.approx(expected, rel=1e-4)


def test_termination_rule_masks_rewards():
    # height 1.25 falls by 0.1 per step: Hopper's rule (height <= 0.7) fires on the 6th step
    gamma, c = 0.5, 1.0
    model = known_model(c, height_step=-0.1)
    est = evaluate(model, {"p": constant_policy(0.0)}, num_rollouts=3, max_steps=50, gamma=gamma,
                   initial_observations=starts(), env_id="Hopper-v5", progress=False)["p"]
    assert est.lengths == [6, 6, 6]
    assert est.value == pytest.approx(sum(gamma ** t for t in range(6)), rel=1e-5)
    assert est.undiscounted == pytest.approx(6.0, rel=1e-5)


def test_env_input_truncation_and_rollout_returns_agree_with_env_rollout():
    model = known_model(1.0)
    env = PCMEnv(model, starts(), termination="none", max_steps=7)
    est = evaluate(env, {"p": constant_policy(0.2)}, num_rollouts=4, max_steps=20, gamma=0.9,
                   progress=False)["p"]
    assert est.lengths == [7] * 4
    traj = env.rollout(20, constant_policy(0.2), tensordict=env.reset(batch_size=4),
                       auto_reset=False, break_when_any_done=False)  # auto-resets at 7
    disc, undisc, lengths, bad = rollout_returns(traj, 0.9)
    assert lengths.tolist() == [7] * 4 and not bad.any()
    assert torch.allclose(disc, torch.tensor(est.returns, dtype=torch.float64), atol=1e-6)


def test_seeded_reproducibility_and_policy_batching():
    model = known_model(1.0)
    model.set_normalization(dict(
        obs_mean=torch.zeros(OBS), obs_std=torch.ones(OBS), delta_mean=torch.zeros(OBS),
        delta_std=torch.full((OBS,), 0.05), reward_mean=torch.zeros(1), reward_std=torch.ones(1)))
    pool = torch.randn(9, OBS)
    pols = {"a": constant_policy(0.5), "b": constant_policy(-0.5), "c": constant_policy(0.0)}
    kw = dict(num_rollouts=6, max_steps=15, gamma=0.95, initial_observations=pool,
              termination="none", sample=True, progress=False)
    one = evaluate(model, pols, seed=1, **kw)
    two = evaluate(model, pols, seed=1, **kw)
    other = evaluate(model, pols, seed=2, **kw)
    assert list(one) == ["a", "b", "c"]
    for n in pols:
        assert one[n].returns == two[n].returns
        assert one[n].returns != other[n].returns
    # the sample noise differs per row, so batched vs separate rollouts differ only by noise:
    # with mean predictions they must agree exactly
    kw["sample"] = False
    batched = evaluate(model, pols, seed=1, batch_policies=True, **kw)
    separate = evaluate(model, pols, seed=1, batch_policies=False, **kw)
    for n in pols:
        assert batched[n].returns == pytest.approx(separate[n].returns, abs=1e-5)
    assert batched["a"].returns != pytest.approx(batched["b"].returns)


def test_nonfinite_rollouts_counted(monkeypatch):
    model = known_model(1.0)
    original = model.predict_step

    def predict_step(obs, *args, **kwargs):
        next_obs, reward, state, term = original(obs, *args, **kwargs)
        next_obs = next_obs.clone()
        next_obs[obs[..., 0] > 2.0] = float("nan")  # rows starting high blow up
        return next_obs, reward, state, term

    monkeypatch.setattr(model, "predict_step", predict_step)
    pool = torch.cat([starts(2, 1.0), starts(2, 3.0)])
    est = evaluate(model, {"p": constant_policy(0.0)}, num_rollouts=4, max_steps=10, gamma=1.0,
                   initial_observations=pool, termination="none", progress=False)["p"]
    assert est.num_nonfinite == 2
    assert sorted(est.lengths) == [1, 1, 10, 10]
    assert sorted(est.returns) == pytest.approx([0.0, 0.0, 10.0, 10.0], abs=1e-4)


def test_errors_name_the_problem():
    model = known_model()
    with pytest.raises(ValueError, match="initial_observations"):
        evaluate(model, {"p": constant_policy(0.0)}, max_steps=3, termination="none", progress=False)
    with pytest.raises(TypeError, match="mapping"):
        evaluate(model, [constant_policy(0.0)], max_steps=3, initial_observations=starts())
    with pytest.raises(ValueError, match="obs_dim"):
        evaluate(model, {"p": constant_policy(0.0)}, initial_observations=torch.zeros(3, 4))


def test_horizon_is_a_deprecated_alias_of_max_steps():
    model = known_model(1.0)
    kw = dict(num_rollouts=2, gamma=1.0, initial_observations=starts(2, 1.0), termination="none",
              progress=False)
    with pytest.warns(DeprecationWarning, match="max_steps"):
        old = evaluate(model, {"p": constant_policy(0.0)}, horizon=4, **kw)["p"]
    new = evaluate(model, {"p": constant_policy(0.0)}, max_steps=4, **kw)["p"]
    assert old.lengths == new.lengths == [4, 4] and old.returns == new.returns


def test_seeded_perturbations_are_rewound_so_estimates_do_not_depend_on_history():
    from torchrl_pcm.policies import GaussianNoise

    torch.manual_seed(0)
    model = PolicyConditionedWorldModel(WorldModelConfig(OBS, ACT, hidden_size=16,
                                                         encoder_hidden_size=8, embedding_size=4,
                                                         decoder_hidden_size=16))
    noisy = GaussianNoise(constant_policy(0.1), sigma=0.5, low=-1.0, high=1.0, seed=3)
    kw = dict(num_rollouts=3, max_steps=10, initial_observations=starts(3), termination="none",
              progress=False)
    first = evaluate(model, {"n": noisy}, **kw)["n"].returns
    evaluate(model, {"n": noisy, "c": constant_policy(0.3)}, **kw)  # advances the noise stream
    assert evaluate(model, {"n": noisy}, **kw)["n"].returns == first


def test_a_policy_emitting_nan_or_the_wrong_size_is_named():
    model = known_model(1.0)
    kw = dict(num_rollouts=2, max_steps=3, initial_observations=starts(2), progress=False)
    with pytest.raises(ValueError, match="policy 'broken' wrote non-finite actions"):
        evaluate(model, {"ok": constant_policy(0.0), "broken": constant_policy(float("nan"))}, **kw)
    wide = TensorDictModule(nn.Linear(OBS, ACT + 2), ["observation"], ["action"])
    with pytest.raises(ValueError, match=rf"policy 'wide' wrote actions of shape .*{ACT} dimensions"):
        evaluate(model, {"wide": wide}, **kw)
