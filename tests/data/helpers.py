"""Synthetic transitions in the layouts the dataset accepts, and a seeded linear policy."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule


def linear_policy(obs_dim: int, act_dim: int, seed: int, scale: float = 1.0) -> TensorDictModule:
    """A seeded random linear layer + tanh, reading "observation", writing "action"."""
    g = torch.Generator().manual_seed(seed)
    lin = torch.nn.Linear(obs_dim, act_dim)
    with torch.no_grad():
        lin.weight.copy_(torch.randn(act_dim, obs_dim, generator=g) * scale)
        lin.bias.copy_(torch.randn(act_dim, generator=g) * 0.1)
    net = torch.nn.Sequential(lin, torch.nn.Tanh())
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"])


def transitions(lengths, terminated_last=None, obs_dim=3, act_dim=2, seed=0, dtype=torch.float32,
                policy_ids=None, episode_ids=None) -> TensorDict:
    """Episodes of the given lengths with next.observation = following observation.

    The last step of episode ``i`` is terminated if ``terminated_last[i]`` else truncated.
    """
    g = torch.Generator().manual_seed(seed)
    terminated_last = terminated_last if terminated_last is not None else [True] * len(lengths)
    policy_ids = policy_ids if policy_ids is not None else [0] * len(lengths)
    episode_ids = episode_ids if episode_ids is not None else list(range(len(lengths)))
    parts = []
    for i, T in enumerate(lengths):
        states = torch.randn(T + 1, obs_dim, generator=g, dtype=torch.float64).to(dtype)
        term = torch.zeros(T, 1, dtype=torch.bool)
        trunc = torch.zeros(T, 1, dtype=torch.bool)
        (term if terminated_last[i] else trunc)[-1] = True
        parts.append(TensorDict({
            "observation": states[:-1],
            "action": torch.randn(T, act_dim, generator=g, dtype=torch.float64).to(dtype),
            "next": {
                "observation": states[1:],
                "reward": torch.randn(T, 1, generator=g, dtype=torch.float64).to(dtype),
                "terminated": term, "truncated": trunc, "done": term | trunc,
            },
            "episode": torch.full((T,), episode_ids[i], dtype=torch.long),
            "policy_id": torch.full((T,), policy_ids[i], dtype=torch.long),
        }, batch_size=[T]))
    return torch.cat(parts, 0)


def d4rl_layout(td: TensorDict) -> TensorDict:
    """TorchRL's D4RLExperienceReplay layout: no episode key, next.obs zeroed where done."""
    out = td.exclude("episode", "policy_id").clone()
    done = out["next", "done"].squeeze(-1)
    out["next", "observation"][done] = 0
    # root-level shifted flags as D4RLExperienceReplay writes them
    for k in ("done", "terminated", "truncated"):
        v = out["next", k].clone()
        v[1:] = out["next", k][:-1]
        v[0] = False
        out[k] = v
    return out


def minari_layout(td: TensorDict) -> TensorDict:
    """TorchRL's MinariExperienceReplay layout: episode key, float64, extra info/index keys."""
    out = td.exclude("policy_id").clone()
    for k in ("observation", "action", ("next", "observation"), ("next", "reward")):
        out[k] = out[k].double()
    n = out.batch_size[0]
    out["index"] = torch.arange(n)
    out["info"] = TensorDict({"qpos": torch.randn(n, 4, dtype=torch.float64)}, [n])
    out["next", "info"] = TensorDict({"qpos": torch.randn(n, 4, dtype=torch.float64)}, [n])
    return out


def plain_episode(policy, seed, max_steps, env_id="Hopper-v5"):
    """One episode in a plain gymnasium loop: observations, actions, rewards, flags (numpy)."""
    import gymnasium as gym

    env = gym.make(env_id)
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
