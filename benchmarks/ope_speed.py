"""Wall time of evaluate() for 11 policies x 10 rollouts x 1000 steps vs batch-1 step-by-step loops.

The paper's reference code evaluates one rollout at a time, one step at a time, batch 1. Two
such baselines are timed on the same modules (default-architecture PCM with random weights,
Hopper shapes, 11 different 64-64 tanh MLP policies, no termination so every rollout runs the
full horizon):

- batch-1 raw loop: per step ``a = net(obs)``, ``bare_step`` (``benchmarks/_bare.py``), the Hopper termination rule and
  a Python-float reward sum (``.item()``), i.e. the reference loop without its numpy copies;
- batch-1 env.rollout: ``PCMEnv.rollout`` of one rollout at batch 1.

Both are too slow to run in full (110 rollouts x 1000 steps), so each times ``--baseline-rollouts``
whole rollouts and extrapolates linearly to 110 (every rollout has the same length here).

Usage:
    PYTHONPATH=. python benchmarks/ope_speed.py [--baseline-rollouts 2] [--horizon 1000]
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from benchmarks._bare import bare_step
from torchrl_pcm.envs import PCMEnv, termination_fn
from torchrl_pcm.evaluation import evaluate
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

OBS, ACT = 11, 3


def make_policies(n):
    out = {}
    for i in range(n):
        torch.manual_seed(100 + i)
        net = nn.Sequential(nn.Linear(OBS, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(),
                            nn.Linear(64, ACT), nn.Tanh())
        out[f"pi{i:02d}"] = TensorDictModule(net, ["observation"], ["action"])
    return out


def batch1_raw(model, net, obs0, horizon, gamma, rule):
    obs, state = obs0.unsqueeze(0), model.initial_state((1,))
    ret, disc = 0.0, 1.0
    for _ in range(horizon):
        a = net(obs)
        obs, r, state = bare_step(model, obs, a, state)
        ret += disc * float(r.item())
        disc *= gamma
        rule(obs)  # the reference code checks its termination rule every step
    return ret


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policies", type=int, default=11)
    p.add_argument("--rollouts", type=int, default=10)
    p.add_argument("--horizon", type=int, default=1000)
    p.add_argument("--baseline-rollouts", type=int, default=2,
                   help="whole rollouts each batch-1 baseline runs before extrapolating")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = PolicyConditionedWorldModel(WorldModelConfig(OBS, ACT)).eval()
    pool = 0.1 * torch.randn(50, OBS)
    policies = make_policies(args.policies)
    total = args.policies * args.rollouts
    gamma = 0.995

    t = time.perf_counter()
    est = evaluate(model, policies, num_rollouts=args.rollouts, horizon=args.horizon,
                   gamma=gamma, initial_observations=pool, termination="none", progress=False)
    t_eval = time.perf_counter() - t
    assert all(len(e.lengths) == args.rollouts for e in est.values())

    rule = termination_fn("Hopper-v5")
    nets = [pol.module for pol in policies.values()]
    k = args.baseline_rollouts
    with torch.no_grad():
        t = time.perf_counter()
        for i in range(k):
            batch1_raw(model, nets[i % len(nets)], pool[i], args.horizon, gamma, rule)
        t_raw = (time.perf_counter() - t) / k * total

        env = PCMEnv(model, pool, termination="none", max_steps=None)
        pols = list(policies.values())
        t = time.perf_counter()
        for i in range(k):
            env.rollout(args.horizon, pols[i % len(pols)], tensordict=env.reset(batch_size=()),
                        auto_reset=False, break_when_any_done=False)
        t_env = (time.perf_counter() - t) / k * total

    steps = total * args.horizon
    print(f"threads={args.threads}; {args.policies} policies x {args.rollouts} rollouts x "
          f"{args.horizon} steps = {steps:,} imagined steps; baselines: {k} rollouts timed, "
          f"x{total / k:.0f} extrapolated\n")
    print("| method | wall time (s) | steps/s | speed-up of evaluate |")
    print("|---|---|---|---|")
    print(f"| `evaluate` (one batched rollout, {total} rows) | {t_eval:.1f} | {steps / t_eval:,.0f} | 1 |")
    print(f"| batch-1 raw torch loop (extrapolated) | {t_raw:.0f} | {steps / t_raw:,.0f} "
          f"| {t_raw / t_eval:.0f}x |")
    print(f"| batch-1 `env.rollout` (extrapolated) | {t_env:.0f} | {steps / t_env:,.0f} "
          f"| {t_env / t_eval:.0f}x |")


if __name__ == "__main__":
    main()
