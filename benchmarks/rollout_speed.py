"""Imagined steps/s of PCMEnv.rollout and PCMEnv.lean_rollout vs a raw torch loop.

Same modules in all three: a default-architecture PCM (paper appendix B: dynamics 4 x 200,
3-layer GRU encoder of 128, embedding 128) with random weights and Hopper shapes (obs 11,
act 3), and a 64-64 tanh MLP policy. No termination (every row runs the whole horizon).

- raw: ``a = net(obs); obs, r, state = bare_step(model, obs, a, state)`` in a Python loop (the
  model's prediction and encoder update on plain tensors, no env rules: ``benchmarks/_bare.py``).
- env.rollout: ``env.rollout(T, policy, tensordict=env.reset(batch_size=B), auto_reset=False,
  break_when_any_done=False)``.
- lean: ``env.lean_rollout(policy, T, start)`` (what ``evaluate`` uses).

Usage:
    PYTHONPATH=. python benchmarks/rollout_speed.py [--batches 1 64 1024] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from benchmarks._bare import bare_step
from torchrl_pcm.envs import PCMEnv
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

OBS, ACT = 11, 3


def build():
    torch.manual_seed(0)
    model = PolicyConditionedWorldModel(WorldModelConfig(OBS, ACT)).eval()
    net = nn.Sequential(nn.Linear(OBS, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(),
                        nn.Linear(64, ACT), nn.Tanh())
    policy = TensorDictModule(net, ["observation"], ["action"])
    env = PCMEnv(model, 0.1 * torch.randn(100, OBS), termination="none", max_steps=None)
    return model, net, policy, env


def raw_loop(model, net, obs, steps):
    state = model.initial_state(obs.shape[:-1])
    for _ in range(steps):
        a = net(obs)
        obs, _, state = bare_step(model, obs, a, state)
    return obs


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024])
    p.add_argument("--steps", type=int, nargs="+", default=None,
                   help="horizon per batch size (default 200, 100, 20)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    steps = args.steps or [{1: 200, 64: 100}.get(b, 20) for b in args.batches]
    model, net, policy, env = build()
    rows = []
    with torch.no_grad():
        for b, t in zip(args.batches, steps):
            start = env.reset(batch_size=b)
            obs = start["observation"].clone()
            raw_loop(model, net, obs, 3)  # warm-up
            env.rollout(3, policy, tensordict=start.clone(), auto_reset=False)
            env.lean_rollout(policy, 3, start.clone())
            # interleave the three methods in each repeat so load changes hit all equally
            best = {"raw": float("inf"), "env": float("inf"), "lean": float("inf")}
            for _ in range(args.repeats):
                for name in best:
                    tic = time.perf_counter()
                    if name == "raw":
                        raw_loop(model, net, obs, t)
                    elif name == "env":
                        env.rollout(t, policy, tensordict=start.clone(), auto_reset=False,
                                    break_when_any_done=False)
                    else:
                        env.lean_rollout(policy, t, start.clone())
                    best[name] = min(best[name], time.perf_counter() - tic)
            sps = {k: b * t / v for k, v in best.items()}
            rows.append((b, t, sps["raw"], sps["env"], sps["lean"]))
    print(f"threads={args.threads}, repeats={args.repeats} (best of), default PCM, Hopper shapes\n")
    print("| batch | steps | raw loop (steps/s) | env.rollout (steps/s) | lean_rollout (steps/s) "
          "| env.rollout / raw | lean / raw |")
    print("|---|---|---|---|---|---|---|")
    for b, t, raw, envr, lean in rows:
        print(f"| {b} | {t} | {raw:,.0f} | {envr:,.0f} | {lean:,.0f} | {envr / raw:.2f} "
              f"| {lean / raw:.2f} |")


if __name__ == "__main__":
    main()
