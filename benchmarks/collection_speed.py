"""Collection throughput: torchrl_pcm.data.collect vs a plain gymnasium loop, same policy and steps.

Prints a markdown table of env steps per second. ``collect`` runs the episodes batched in one
TorchRL env (``--num-envs`` gymnasium envs stepped together); the raw baseline is a plain
``gymnasium.make`` loop calling the same policy's network on one observation at a time, for
the same number of steps, in the same process. Policy: the zoo's ``ppo`` for each env when the
zoo is found ($TORCHRL_PCM_ZOO or ../shared/zoo), else a seeded random linear + tanh policy.

    PYTHONPATH=. python benchmarks/collection_speed.py --episodes 32 --max-steps 1000 --repeats 3
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import gymnasium as gym
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_pcm.data import collect, collect_seeds

REPO = Path(__file__).resolve().parents[1]


def find_zoo() -> Path | None:
    env = os.environ.get("TORCHRL_PCM_ZOO")
    candidate = Path(env) if env else REPO.parent / "shared" / "zoo"
    return candidate if (candidate / "README.md").exists() else None


def get_policy(env_id: str, obs_dim: int, act_dim: int):
    zoo = find_zoo()
    if zoo is not None and (zoo / env_id / "ppo.json").exists():
        from torchrl_pcm.policies import load_policy

        return "zoo ppo", load_policy(zoo / env_id / "ppo.json")
    g = torch.Generator().manual_seed(0)
    lin = torch.nn.Linear(obs_dim, act_dim)
    with torch.no_grad():
        lin.weight.copy_(torch.randn(act_dim, obs_dim, generator=g) * 0.1)
        lin.bias.zero_()
    net = torch.nn.Sequential(lin, torch.nn.Tanh())
    return "random linear", TensorDictModule(net, in_keys=["observation"], out_keys=["action"])


def raw_loop(env_id: str, policy, seeds: list[int], total_steps: int, max_steps: int) -> float:
    """Seconds for ``total_steps`` steps of a plain gymnasium loop (episodes reset with ``seeds``)."""
    env = gym.make(env_id)
    # the cheapest plain call of the same policy: its torch network on a tensor when it has one
    net = getattr(policy, "module", None)

    def act(obs):
        x = torch.as_tensor(obs, dtype=torch.float32)
        if net is not None:
            return net(x).numpy()
        return policy(TensorDict({"observation": x}, []))["action"].numpy()

    steps, ep, t = 0, 0, 0
    start = time.perf_counter()
    with torch.no_grad():
        obs, _ = env.reset(seed=seeds[0])
        while steps < total_steps:
            obs, _, term, trunc, _ = env.step(act(obs))
            steps += 1
            t += 1
            if term or trunc or t >= max_steps:
                ep += 1
                t = 0
                obs, _ = env.reset(seed=seeds[ep % len(seeds)])
    elapsed = time.perf_counter() - start
    env.close()
    return elapsed


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["Hopper-v5", "HalfCheetah-v5"])
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--max-steps", type=int, default=1000)
    p.add_argument("--num-envs", type=int, default=None, help="envs stepped together (default: collect's)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    rows = []
    for env_id in args.envs:
        probe = gym.make(env_id)
        obs_dim, act_dim = probe.observation_space.shape[0], probe.action_space.shape[0]
        probe.close()
        name, policy = get_policy(env_id, obs_dim, act_dim)
        # warm-up (imports, first env construction)
        collect(env_id, {name: policy}, num_episodes=2, max_steps=20, progress=False)
        t_collect, t_raw = [], []
        # interleaved repeats, best of each: the machine is shared, so the minimum is the most
        # faithful estimate of each method's own cost
        for _ in range(args.repeats):
            start = time.perf_counter()
            td = collect(env_id, {name: policy}, args.episodes, max_steps=args.max_steps, seed=0,
                         progress=False, num_envs=args.num_envs)
            t_collect.append(time.perf_counter() - start)
            n = td.batch_size[0]
            t_raw.append(raw_loop(env_id, policy, collect_seeds(0, args.episodes), n, args.max_steps))
        rows.append((env_id, name, args.episodes, n, n / min(t_collect), n / min(t_raw)))

    print(f"torch threads: {args.threads}, best of {args.repeats} interleaved runs, num_envs: {args.num_envs or 'default'}\n")
    print("| env | policy | episodes | env steps | collect (steps/s) | raw gymnasium (steps/s) | ratio |")
    print("|---|---|---|---|---|---|---|")
    for env_id, name, eps, n, c, r in rows:
        print(f"| {env_id} | {name} | {eps} | {n} | {c:,.0f} | {r:,.0f} | {c / r:.2f} |")


if __name__ == "__main__":
    main()
