"""Compacted lean rollouts (finished rows leave the batch) equal uncompacted ones.

``PCMEnv.lean_rollout(..., compact=True)`` steps and asks the policies for the alive rows only
and assembles the ``[B, T]`` trajectory at the end; ``compact=False`` steps every row and keeps
finished rows absorbing with ``TensorDict.where``. Both must give the same trajectory (up to
float rounding: CPU kernels may round a row differently at another batch size), and compaction
must really skip finished rows (counted at the model's ``predict_step``).
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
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


class Counting(TensorDictModuleBase):
    """Wraps a policy; records the rows of every call (row-wise, so rollouts may compact it)."""

    rowwise = True

    def __init__(self, policy):
        super().__init__()
        self.policy, self.calls = policy, []
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)

    def forward(self, td):
        self.calls.append(td.batch_size[0])
        return self.policy(td)


def env_for(max_steps=40, **kw):
    return PCMEnv(drifting_model(), starts(), env_id="Hopper-v5", max_steps=max_steps, **kw)


def start_td(env, n_rows, extra=None):
    obs = starts(n_rows // N * N if n_rows >= N else n_rows)
    td = TensorDict({"observation": obs}, [obs.shape[0]])
    if extra is not None:
        td.update(extra)
    return env.reset(td, set_state=True)


def assert_same(a, b, atol=1e-6):
    assert a.batch_size == b.batch_size
    keys_a, keys_b = set(a.keys(True, True)), set(b.keys(True, True))
    assert keys_a == keys_b, keys_a ^ keys_b
    for key in keys_a:
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype, key
        if x.is_floating_point():
            torch.testing.assert_close(x, y, rtol=0, atol=atol, msg=f"{key} differs")
        else:
            assert torch.equal(x, y), key


def rollouts(env, policy, steps, start, **kw):
    return [env.lean_rollout(policy, steps, start.clone(), compact=c, **kw) for c in (True, False)]


@pytest.mark.parametrize("break_when_all_done", [True, False])
@pytest.mark.parametrize("keep_hidden", [False, True])
def test_compacted_equals_uncompacted(break_when_all_done, keep_hidden):
    env = env_for()
    traj, ref = rollouts(env, linear_policy(0), 40, start_td(env, N),
                         break_when_all_done=break_when_all_done, keep_hidden=keep_hidden)
    assert_same(traj, ref)
    lengths = (~traj["done"].squeeze(-1)).sum(-1)  # steps taken while not done
    assert lengths.min() == 1 and lengths.max() > 8 and len(set(lengths.tolist())) > 4, lengths
    assert traj.shape[1] == (lengths.max() if break_when_all_done else 40)
    # finished rows absorbing: observation, step count and action frozen, reward 0, done set
    last = lengths - 1
    rows = torch.arange(N)
    after = torch.arange(traj.shape[1]) > last[:, None]
    assert traj["next", "reward"][after].eq(0).all() and traj["next", "done"][after].all()
    final = {"observation": traj["next", "observation"][rows, last],
             ("next", "observation"): traj["next", "observation"][rows, last],
             ("next", "step_count"): traj["next", "step_count"][rows, last],
             "action": traj["action"][rows, last]}
    for key, value in final.items():
        assert torch.equal(traj[key][after], value[:, None].expand_as(traj[key])[after]), key


def test_several_policies_recurrent_noisy_and_not_rowwise():
    class Replay(TensorDictModuleBase):  # indexes by row: not row-wise, never compacted
        in_keys, out_keys = ["observation"], ["action"]

        def forward(self, td):
            return td.set("action", torch.tanh(td["observation"][:, :ACT] + torch.arange(
                td.batch_size[0])[:, None] * 0.01))

    env = env_for()
    policies = [linear_policy(1), recurrent_policy(2), GaussianNoise(linear_policy(3), 0.3, -1.0, 1.0, seed=5),
                Replay()]
    rh = TensorDict({"rh": torch.zeros(4 * N, 1, 6)}, [4 * N])
    start = start_td(env, 4 * N, rh)
    out = []
    for compact in (True, False):
        policies[2].reset_rng()
        out.append(env.lean_rollout(policies, 40, start.clone(), compact=compact))
    assert_same(*out)
    # each slice equals its policy run alone (its rows finish at different steps)
    for p in (0, 1):
        alone = env.lean_rollout(policies[p], out[0].shape[1], start[p * N:(p + 1) * N].clone(),
                                 break_when_all_done=False)
        assert_same(out[0][p * N:(p + 1) * N], alone, atol=1e-5)


def test_all_rows_finish_early_and_rows_done_at_start():
    env = env_for()
    low = start_td(env, N)
    low["observation"][:, 0] = 0.75  # every row ends within two steps
    for brk in (True, False):
        traj, ref = rollouts(env, linear_policy(0), 40, low, break_when_all_done=brk)
        assert_same(traj, ref)
        assert traj.shape[1] == (40 if not brk else int((~traj["done"]).sum(1).max()))
    done = start_td(env, N)
    for key in ("done", "terminated"):
        done[key][: N // 2] = True
    traj, ref = rollouts(env, linear_policy(0), 40, done)
    assert_same(traj, ref)
    assert traj["next", "reward"][: N // 2].eq(0).all()
    everything = start_td(env, N)
    everything["done"][:] = True
    for brk in (True, False):
        traj, ref = rollouts(env, linear_policy(0), 5, everything, break_when_all_done=brk)
        assert_same(traj, ref)


def count_model_rows(monkeypatch, model):
    rows = []
    original = model.predict_step

    def predict_step(obs, *args, **kwargs):
        rows.append(obs.shape[:-1].numel())
        return original(obs, *args, **kwargs)

    monkeypatch.setattr(model, "predict_step", predict_step)
    return rows


def test_finished_rows_are_not_stepped(monkeypatch):
    env = env_for()
    rows = count_model_rows(monkeypatch, env.model)
    policies = [Counting(linear_policy(1)), Counting(linear_policy(2))]
    start = start_td(env, 2 * N)
    start["observation"][N:, 0] = 0.75  # the second policy's rows all end at once
    traj = env.lean_rollout(policies, 40, start.clone())
    alive = (~traj["done"].squeeze(-1)).sum(0)  # rows not yet done at each step
    assert rows == alive.tolist() and sum(rows) < 2 * N * traj.shape[1] / 2
    assert policies[0].calls == (~traj["done"][:N].squeeze(-1)).sum(0).tolist()
    assert policies[1].calls == [N]  # its rows all end at the first step: never called again
    rows.clear()
    env.lean_rollout(policies, 40, start.clone(), compact=False)
    assert rows == [2 * N] * traj.shape[1]


def test_defaults_sampled_and_batched_rows_run_uncompacted(monkeypatch):
    sampled = env_for(sample=True, seed=1)
    rows = count_model_rows(monkeypatch, sampled.model)
    traj = sampled.lean_rollout(linear_policy(0), 40, start_td(sampled, N))
    assert rows == [N] * traj.shape[1]  # sample=True: each row keeps its noise
    env = env_for()
    rows = count_model_rows(monkeypatch, env.model)
    start = start_td(env, N).reshape(3, N // 3)
    traj = env.lean_rollout(linear_policy(0), 40, start.clone())
    assert traj.shape[:2] == (3, N // 3) and rows == [N] * traj.shape[2]
    # compacted sampling is allowed when asked for (different noise per row, same layout)
    rows.clear()
    sampled.lean_rollout(linear_policy(0), 40, start_td(sampled, N), compact=True)


def test_evaluate_unchanged_by_compaction():
    env = env_for(max_steps=30)
    policies = {"a": linear_policy(1), "b": recurrent_policy(2),
                "c": GaussianNoise(linear_policy(3), 0.3, -1.0, 1.0, seed=5)}
    est = [evaluate(env, policies, num_rollouts=N, max_steps=30, seed=4, progress=False,
                    compact=c, initial_observations=starts()) for c in (True, False)]
    for name in policies:
        assert est[0][name].lengths == est[1][name].lengths
        assert est[0][name].returns == pytest.approx(est[1][name].returns, abs=1e-5)
    assert len(set(est[0]["a"].lengths)) > 3
