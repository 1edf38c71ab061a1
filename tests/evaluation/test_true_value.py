"""true_value against independent plain-gymnasium Monte-Carlo loops."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from tests.data.helpers import linear_policy, plain_episode
from torchrl_pcm.data import collect_seeds
from torchrl_pcm.evaluation.true_value import true_value, true_value_seeds

ENV = "Hopper-v5"


@pytest.fixture(scope="module")
def load_policy():
    from torchrl_pcm.policies import load_policy

    return load_policy


def test_true_value_matches_plain_loop_linear():
    pol = linear_policy(11, 3, seed=3, scale=0.05)
    est = true_value(ENV, pol, num_episodes=3, gamma=0.9, max_steps=30, seed=1)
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


def test_zoo_true_value_matches_independent_mc(zoo_dir, load_policy):
    path = zoo_dir / ENV / "ppo.json"
    pol = load_policy(path)
    episodes, max_steps, gamma = 4, 200, 0.995
    est = true_value(ENV, pol, num_episodes=episodes, gamma=gamma, max_steps=max_steps, seed=0, name="ppo")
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



def test_episodes_keyword_is_a_deprecated_alias():
    pol = linear_policy(11, 3, seed=3, scale=0.05)
    new = true_value(ENV, pol, num_episodes=2, max_steps=10, seed=1)
    with pytest.warns(DeprecationWarning, match=r"episodes=.*num_episodes="):
        old = true_value(ENV, pol, episodes=2, max_steps=10, seed=1)
    assert old.returns == new.returns and old.lengths == new.lengths
    with pytest.raises(ValueError, match="num_episodes must be >= 1"):
        true_value(ENV, pol, 0)
