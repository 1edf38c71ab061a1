import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_pcm.policies import (
    builtin_env_ids,
    builtin_policy_names,
    builtin_policy_path,
    load_builtin_policy,
)

from ._helpers import numpy_policy

LADDER = ["hopper_ars_010", "hopper_ars_040", "hopper_ars_100", "hopper_ars_160", "hopper_ars_300"]


def test_names_and_loading():
    assert "Hopper-v5" in builtin_env_ids()
    assert builtin_policy_names("Hopper-v5") == LADDER
    assert builtin_policy_names("NoSuchEnv-v0") == []
    assert builtin_policy_names("HalfCheetah-v5") == [
        "halfcheetah_ars_005", "halfcheetah_ars_010", "halfcheetah_ars_020", "halfcheetah_ars_050",
        "halfcheetah_ars_100",
    ]
    assert load_builtin_policy("HalfCheetah-v5", "halfcheetah_ars_100").obs_dim == 17
    rng = np.random.default_rng(0)
    for name in LADDER:
        policy = load_builtin_policy("Hopper-v5", name)
        assert (policy.name, policy.env_id, policy.obs_dim, policy.act_dim) == (name, "Hopper-v5", 11, 3)
        ref, meta = numpy_policy(builtin_policy_path("Hopper-v5", name))
        assert meta["format"] == "mlp-policy/1"
        obs = rng.standard_normal((6, 11)).astype(np.float32)
        got = policy(TensorDict(observation=torch.from_numpy(obs), batch_size=[6]))["action"]
        assert np.abs(got.detach().numpy() - ref(obs)).max() < 1e-5


def test_ladder_policies_differ_and_readme_lists_them():
    weights = [dict(np.load(builtin_policy_path("Hopper-v5", n).with_suffix(".npz")))["layer0.weight"] for n in LADDER]
    for a, b in zip(weights, weights[1:]):
        assert np.abs(a - b).max() > 1e-3
    readme = (builtin_policy_path("Hopper-v5", LADDER[0]).parent / "README.md").read_text()
    for name in LADDER:
        assert f"| {name} |" in readme
    meta = json.loads(builtin_policy_path("Hopper-v5", LADDER[-1]).read_text())
    assert meta["training"]["iteration"] == 300


def test_errors_list_available_names():
    with pytest.raises(KeyError, match=r"unknown built-in policy 'best'.*hopper_ars_010.*hopper_ars_300"):
        load_builtin_policy("Hopper-v5", "best")
    with pytest.raises(KeyError, match=r"no built-in policies for env 'Foo-v1'.*Hopper-v5"):
        load_builtin_policy("Foo-v1", "x")


def _episode_return(policy, seed, horizon=1000):
    env = gym.make("Hopper-v5")
    obs, _ = env.reset(seed=seed)
    total = 0.0
    with torch.no_grad():
        for _ in range(horizon):
            td = TensorDict(observation=torch.as_tensor(obs, dtype=torch.float32), batch_size=[])
            obs, r, term, trunc, _ = env.step(policy(td)["action"].numpy())
            total += r
            if term or trunc:
                break
    env.close()
    return total


def test_best_beats_worst_on_real_episodes():
    worst = load_builtin_policy("Hopper-v5", LADDER[0])
    best = load_builtin_policy("Hopper-v5", LADDER[-1])
    w = _episode_return(worst, seed=123)
    b = _episode_return(best, seed=123)
    assert b > 3 * w, (b, w)
