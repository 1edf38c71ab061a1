"""Compacted lean rollouts (finished rows leave the batch) equal uncompacted ones.

``PCMEnv.lean_rollout(..., compact=True)`` steps only the alive rows (the policies still see
every row, so their actions and noise are those of an uncompacted run); ``compact=False`` steps
every row and keeps finished rows absorbing with ``TensorDict.where``. Both must give the same
trajectory (up to float rounding: CPU kernels may round a row differently at another batch
size), and compaction must really skip finished rows (counted at the model's ``predict_step``).
"""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import GRUModule

from torchrl_pcm.envs import PCMEnv
from torchrl_pcm.evaluation import evaluate
from torchrl_pcm.policies import GaussianNoise
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

OBS, ACT, N = 11, 3, 12


def drifting_model():
    """A small PCM whose height falls ~0.1 a step (the Hopper rule fires at spread-out steps)."""
    torch.manual_seed(0)
    cfg = WorldModelConfig(OBS, ACT, hidden_size=32, num_layers=2, encoder_hidden_size=16,
                           encoder_layers=2, embedding_size=8, decoder_hidden_size=32,
                           decoder_layers=2)
    model = PolicyConditionedWorldModel(cfg)
    delta_mean = torch.zeros(OBS)
    delta_mean[0] = -0.1
    model.set_normalization(dict(
        obs_mean=torch.zeros(OBS), obs_std=torch.ones(OBS), delta_mean=delta_mean,
        delta_std=torch.full((OBS,), 0.01), reward_mean=torch.zeros(1), reward_std=torch.ones(1)))
    return model.eval()


def starts(n=N):
    g = torch.Generator().manual_seed(2)
    obs = 0.01 * torch.randn(n, OBS, generator=g)
    obs[:, 0] = torch.linspace(0.75, 2.0, n)  # the first rows end at once, the last after ~13
    return obs


def linear_policy(seed):
    torch.manual_seed(seed)
    return TensorDictModule(nn.Sequential(nn.Linear(OBS, ACT), nn.Tanh()), ["observation"], ["action"])


def recurrent_policy(seed):
    torch.manual_seed(seed)
    gru = GRUModule(input_size=OBS, hidden_size=6, in_keys=["observation", "rh"],
                    out_keys=["feat", ("next", "rh")])
    head = TensorDictModule(nn.Sequential(nn.Linear(6, ACT), nn.Tanh()), ["feat"], ["action"])
    return TensorDictSequential(gru, head)


def env():
    return PCMEnv(drifting_model(), starts(), env_id="Hopper-v5", max_steps=30)


def assert_same(a, b):
    assert a.shape == b.shape
    for key in a.keys(True, True):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-5, msg=str(key))


@pytest.mark.parametrize("break_when_all_done", [True, False])
@pytest.mark.parametrize("keep_hidden", [False, True])
def test_compacted_equals_uncompacted(break_when_all_done, keep_hidden):
    e = env()
    kw = dict(break_when_all_done=break_when_all_done, keep_hidden=keep_hidden)
    start = e.initial_tensordict(observations=starts())
    full = e.lean_rollout(linear_policy(0), 30, start.clone(), compact=False, **kw)
    comp = e.lean_rollout(linear_policy(0), 30, start.clone(), compact=True, **kw)
    lengths = (full["next", "done"].squeeze(-1).cumsum(-1) == 0).sum(-1) + 1
    assert lengths.min() < lengths.max() <= 30  # rows really end at different steps
    assert_same(full, comp)


def test_several_policies_recurrent_and_noisy():
    e = env()
    policies = lambda: [linear_policy(0), recurrent_policy(1),  # noqa: E731
                        GaussianNoise(linear_policy(2), sigma=0.3, low=-1.0, high=1.0, seed=4)]
    start = e.initial_tensordict(observations=starts(N).repeat(3, 1))
    full = e.lean_rollout(policies(), 30, start.clone(), compact=False)
    comp = e.lean_rollout(policies(), 30, start.clone(), compact=True)
    assert_same(full, comp)


def test_finished_rows_are_not_stepped(monkeypatch):
    e = env()
    seen = []
    original = e.model.predict_step

    def counting(obs, *args, **kwargs):
        seen.append(obs.shape[0])
        return original(obs, *args, **kwargs)

    monkeypatch.setattr(e.model, "predict_step", counting)
    traj = e.lean_rollout(linear_policy(0), 30, e.initial_tensordict(observations=starts()),
                          break_when_all_done=False)
    alive_before = (traj["done"].squeeze(-1) == 0).sum(0).tolist()  # rows alive at each step
    assert seen == [n for n in alive_before if n > 0]
    assert seen[0] == N and seen[-1] < N


def test_sampled_predictions_and_2d_batches_step_every_row(monkeypatch):
    e = PCMEnv(drifting_model(), starts(), env_id="Hopper-v5", max_steps=30, sample=True)
    seen = []
    original = e.model.predict_step
    monkeypatch.setattr(e.model, "predict_step",
                        lambda obs, *a, **k: seen.append(obs.shape[:-1]) or original(obs, *a, **k))
    e.lean_rollout(linear_policy(0), 30, e.initial_tensordict(observations=starts()))
    assert all(s == torch.Size([N]) for s in seen)
    seen.clear()
    plain = env()
    monkeypatch.setattr(plain.model, "predict_step",
                        lambda obs, *a, **k: seen.append(obs.shape[:-1]) or original(obs, *a, **k))
    plain.lean_rollout(linear_policy(0), 30, plain.initial_tensordict(observations=starts().reshape(3, 4, OBS)))
    assert all(s == torch.Size([3, 4]) for s in seen)


def test_evaluate_is_unchanged_by_compaction():
    pols = {"a": linear_policy(0), "b": linear_policy(1)}
    kw = dict(num_rollouts=N, max_steps=30, initial_observations=starts(), env_id="Hopper-v5",
              progress=False)
    model = drifting_model()
    full = evaluate(model, pols, compact=False, **kw)
    comp = evaluate(model, pols, compact=True, **kw)
    for n in pols:
        assert full[n].lengths == comp[n].lengths
        assert full[n].returns == pytest.approx(comp[n].returns, abs=1e-5)
