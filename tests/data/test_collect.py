"""collect / true_value against the real env and independent plain-gymnasium loops."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from tests.data.helpers import linear_policy
from torchrl_pcm.data import (
    DatasetInfo,
    TrajectoryDataset,
    collect,
    collect_seeds,
    make_env,
    true_value,
    true_value_seeds,
)

ENV = "Hopper-v5"


@pytest.fixture(scope="module")
def load_policy():
    try:
        from torchrl_pcm.policies import load_policy
    except ImportError as err:
        pytest.skip(f"torchrl_pcm.policies.load_policy not importable yet: {err}")
    return load_policy


@pytest.fixture(scope="module")
def two_linear():
    return {"lin_a": linear_policy(11, 3, seed=1, scale=0.3), "lin_b": linear_policy(11, 3, seed=2, scale=0.3)}


@pytest.fixture(scope="module")
def collected(two_linear):
    return collect(ENV, two_linear, episodes_per_policy=3, max_steps=40, seed=5, progress=False, num_envs=2)


def plain_episode(policy, seed, max_steps):
    """One episode in a plain gymnasium loop: observations, actions, rewards, flags (numpy)."""
    env = gym.make(ENV)
    obs, _ = env.reset(seed=seed)
    rows = []
    for t in range(max_steps):
        with torch.no_grad():
            a = policy.module(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        nobs, r, term, trunc, _ = env.step(a)
        rows.append((obs, a, nobs, r, term, trunc or t + 1 == max_steps))
        obs = nobs
        if term or trunc:
            break
    env.close()
    return rows


def check_layout(td, num_policies, episodes_per_policy):
    n = td.batch_size[0]
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        assert td[key].dtype == torch.float32, key
    assert td["next", "reward"].shape == (n, 1)
    for key in ("terminated", "truncated", "done"):
        assert td["next", key].dtype == torch.bool and td["next", key].shape == (n, 1)
    assert torch.equal(td["next", "done"], td["next", "terminated"] | td["next", "truncated"])
    assert td["episode"].dtype == torch.int64 and td["policy_id"].dtype == torch.int64
    ep = td["episode"]
    ids, counts = torch.unique_consecutive(ep, return_counts=True)
    # each episode is one contiguous block, ids 0..E-1, and ends with exactly one done
    assert ids.tolist() == list(range(num_policies * episodes_per_policy))
    assert torch.equal(torch.unique(ep), ids)
    done = td["next", "done"].squeeze(-1)
    ends = torch.cumsum(counts, 0) - 1
    assert done[ends].all() and int(done.sum()) == len(ids)
    # policy ids: episodes k*E..(k+1)*E-1 belong to policy k
    assert torch.equal(td["policy_id"], ep // episodes_per_policy)
    # within an episode, next.observation is the following step's observation
    same = ep[1:] == ep[:-1]
    assert torch.equal(td["next", "observation"][:-1][same], td["observation"][1:][same])


def test_make_env_float32():
    env = make_env(ENV)
    td = env.reset()
    assert td["observation"].dtype == torch.float32 and env.batch_size == torch.Size([])
    env3 = make_env(ENV, num_envs=3, seed=0)
    assert env3.reset()["observation"].shape == (3, 11)


def test_collect_layout_and_metadata(collected):
    check_layout(collected, 2, 3)
    info = DatasetInfo.from_tensordict(collected)
    assert info.policy_names == ["lin_a", "lin_b"] and info.env_id == ENV
    assert (info.episodes_per_policy, info.max_steps, info.seed) == (3, 40, 5)
    ds = TrajectoryDataset(collected)
    assert ds.num_episodes == 6 and ds.info == info


def test_collect_matches_plain_gymnasium(collected, two_linear):
    """Every episode equals a plain gymnasium episode with seed ``seed + k`` (no reset garbage)."""
    seeds = collect_seeds(5, 6)
    for k in range(6):
        pol = two_linear["lin_a" if k < 3 else "lin_b"]
        ref = plain_episode(pol, seeds[k], 40)
        sub = collected[collected["episode"] == k]
        assert sub.batch_size[0] == len(ref), k
        np.testing.assert_allclose(sub["observation"].numpy(), np.stack([r[0] for r in ref]), atol=1e-5)
        np.testing.assert_allclose(sub["action"].numpy(), np.stack([r[1] for r in ref]), atol=1e-5)
        np.testing.assert_allclose(sub["next", "reward"].squeeze(-1).numpy(), [r[3] for r in ref], rtol=1e-4, atol=1e-4)
        assert sub["next", "terminated"][-1].item() == ref[-1][4]
        assert sub["next", "truncated"][-1].item() == (ref[-1][5] and not ref[-1][4])


def test_truncation_at_max_steps():
    # a small-gain policy keeps Hopper up for more than 15 steps: every episode is cut by max_steps
    pol = linear_policy(11, 3, seed=0, scale=0.01)
    td = collect(ENV, {"p": pol}, episodes_per_policy=3, max_steps=15, seed=0, progress=False)
    assert td.batch_size[0] == 45
    last = torch.arange(14, 45, 15)
    assert td["next", "truncated"][last].all() and td["next", "done"][last].all()
    assert not td["next", "terminated"].any()
    assert int(td["next", "done"].sum()) == 3


def test_collect_reproducible(two_linear, collected):
    again = collect(ENV, two_linear, episodes_per_policy=3, max_steps=40, seed=5, progress=False, num_envs=3)
    # same seed, different batching: identical data
    for key in ("observation", "action", ("next", "observation"), ("next", "reward"), "episode"):
        torch.testing.assert_close(again[key], collected[key], rtol=1e-5, atol=1e-5)
    other = collect(ENV, two_linear, episodes_per_policy=3, max_steps=40, seed=6, progress=False)
    assert not torch.equal(other["observation"][:1], collected["observation"][:1])


def test_true_value_matches_plain_loop_linear():
    pol = linear_policy(11, 3, seed=3, scale=0.05)
    est = true_value(ENV, pol, episodes=3, gamma=0.9, max_steps=30, seed=1)
    disc, und, lens = [], [], []
    for s in true_value_seeds(1, 3):
        rows = plain_episode(pol, s, 30)
        r = np.array([x[3] for x in rows])
        disc.append(float(np.sum(r * 0.9 ** np.arange(len(r)))))
        und.append(float(r.sum()))
        lens.append(len(r))
    assert est.lengths == lens
    np.testing.assert_allclose(est.returns, disc, rtol=1e-5)
    np.testing.assert_allclose(est.undiscounted_returns, und, rtol=1e-5)
    assert set(true_value_seeds(0, 5)).isdisjoint(collect_seeds(0, 1000))


def test_zoo_collect_two_policies(zoo_dir, load_policy):
    pols = {"ppo": load_policy(zoo_dir / ENV / "ppo.json"), "sac": load_policy(zoo_dir / ENV / "sac.json")}
    td = collect(ENV, pols, episodes_per_policy=2, max_steps=50, seed=0, progress=False)
    check_layout(td, 2, 2)
    assert DatasetInfo.from_tensordict(td).policy_names == ["ppo", "sac"]
    again = collect(ENV, pols, episodes_per_policy=2, max_steps=50, seed=0, progress=False)
    assert torch.equal(again["observation"], td["observation"]) and torch.equal(again["action"], td["action"])


def test_zoo_true_value_matches_independent_mc(zoo_dir, load_policy):
    path = zoo_dir / ENV / "ppo.json"
    pol = load_policy(path)
    episodes, max_steps, gamma = 4, 200, 0.995
    est = true_value(ENV, pol, episodes=episodes, gamma=gamma, max_steps=max_steps, seed=0, name="ppo")
    # independent Monte-Carlo: numpy forward pass of the mlp-policy/1 format, plain gymnasium loop
    import json
    spec = json.loads(path.read_text())
    arrays = np.load(path.with_suffix(".npz"))

    def act(x):
        x = x.astype(np.float32)
        norm = spec["obs_norm"]
        if norm:
            x = np.clip((x - arrays[norm["mean"]]) / np.sqrt(arrays[norm["var"]] + norm["epsilon"]), -norm["clip"], norm["clip"])
        for layer in spec["layers"]:
            x = x @ arrays[layer["weight"]].T + arrays[layer["bias"]]
            x = {"relu": lambda v: np.maximum(v, 0), "tanh": np.tanh, "clip": lambda v: np.clip(v, -1, 1)}[layer["activation"]](x)
        return x

    returns = []
    for s in true_value_seeds(0, episodes):
        env = gym.make(ENV)
        obs, _ = env.reset(seed=s)
        ret = 0.0
        for t in range(max_steps):
            obs, r, term, trunc, _ = env.step(act(obs))
            ret += gamma**t * r
            if term or trunc:
                break
        returns.append(ret)
    mc = float(np.mean(returns))
    assert est.name == "ppo" and len(est.returns) == episodes
    assert abs(est.value - mc) <= est.stderr + 0.02 * abs(mc), (est.value, mc, est.stderr)


def test_seeded_random_policies_reproducible():
    try:
        from torchrl_pcm.policies import RandomPolicy
    except ImportError as err:
        pytest.skip(f"torchrl_pcm.policies not importable yet: {err}")
    pols = {"rand": RandomPolicy(3, -1.0, 1.0, seed=0)}
    a = collect(ENV, pols, episodes_per_policy=3, max_steps=20, seed=0, progress=False)
    b = collect(ENV, pols, episodes_per_policy=3, max_steps=20, seed=0, progress=False)
    assert torch.equal(a["action"], b["action"]) and torch.equal(a["observation"], b["observation"])
    assert (a["action"].abs() <= 1).all()
