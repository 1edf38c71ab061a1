"""OPE on a terminating task: evaluate() with finished rows compacted out of the batch vs not.

Hopper-v5 shapes and termination rule (height <= 0.7, |angle| >= 0.2, |state| >= 100), a
default-architecture PCM with random weights whose normalisation makes the imagined hopper
fall: the height's mean delta is ``--drift`` per step, and the network's random output (scaled
by ``--delta-std``) moves height and angle by policy- and state-dependent amounts, so the rule
fires at spread-out steps, tens of steps in, while ``max_steps`` is 1000. Builtin Hopper target
policies (deterministic ARS policies and seeded-noise perturbations of them), all rollouts of
all policies in one batched rollout. Each repeat times ``evaluate(compact=True)`` and
``evaluate(compact=False)`` back to back (order alternating), ``torch.set_num_threads(1)``;
medians of process CPU time and wall time. Checks that both give the same estimates.

Usage:
    PYTHONPATH=. python benchmarks/ope_terminating.py [--repeats 3] [--rollouts 10]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from torchrl_pcm.evaluation import evaluate
from torchrl_pcm.policies.spec import make_policy
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

OBS, ACT = 11, 3
TARGETS = ("builtin:hopper_ars_010", "builtin:hopper_ars_040", "builtin:hopper_ars_100",
           "builtin:hopper_ars_160", "builtin:hopper_ars_300", "builtin:hopper_ars_300+gauss=0.2",
           "builtin:hopper_ars_010+gauss=0.3", "builtin:hopper_ars_100+eps=0.2")


def falling_model(drift: float, delta_std: float) -> PolicyConditionedWorldModel:
    torch.manual_seed(0)
    model = PolicyConditionedWorldModel(WorldModelConfig(OBS, ACT))
    delta_mean = torch.zeros(OBS)
    delta_mean[0] = -drift
    std = torch.full((OBS,), delta_std)
    std[1] = delta_std / 100  # the angle barely moves: the height decides when a hopper falls
    model.set_normalization(dict(
        obs_mean=torch.zeros(OBS), obs_std=torch.ones(OBS), delta_mean=delta_mean,
        delta_std=std, reward_mean=torch.ones(1),
        reward_std=torch.full((1,), 0.1)))
    return model.eval()


def hopper_starts(n: int) -> torch.Tensor:
    """Hopper-v5 reset observations: qpos[1:] = (1.25, 0, ...) and qvel, each + U(-5e-3, 5e-3)."""
    g = torch.Generator().manual_seed(0)
    obs = (torch.rand(n, OBS, generator=g) - 0.5) * 1e-2
    obs[:, 0] += 1.25
    return obs


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rollouts", type=int, default=10)
    p.add_argument("--max-steps", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--drift", type=float, default=0.008)
    p.add_argument("--delta-std", type=float, default=0.01)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    model = falling_model(args.drift, args.delta_std)
    everything = dict(make_policy(spec, "Hopper-v5") for spec in TARGETS)
    pool = hopper_starts(50)
    print(f"threads={args.threads}; {args.rollouts} rollouts per policy, max_steps={args.max_steps}; "
          f"{args.repeats} interleaved repeats, medians\n")
    print("| targets | rows | mean length (min-max) | stepped row-steps: compacted / not | "
          "uncompacted CPU (wall) s | compacted CPU (wall) s | speed-up (CPU) |")
    print("|---|---|---|---|---|---|---|")
    sets = {"8 (5 ARS + 3 noise-perturbed)": everything,
            "5 deterministic ARS": {k: v for k, v in everything.items() if "+" not in k}}
    for label, policies in sets.items():
        print(measure(model, policies, pool, args, label))


def measure(model, policies, pool, args, label):
    def run(compact):
        return evaluate(model, policies, num_rollouts=args.rollouts, max_steps=args.max_steps,
                        initial_observations=pool, env_id="Hopper-v5", progress=False,
                        compact=compact)

    run(True), run(False)  # warm-up
    times = {True: [], False: []}
    results = {}
    for r in range(args.repeats):
        for compact in ((True, False) if r % 2 == 0 else (False, True)):
            cpu, wall = time.process_time(), time.perf_counter()
            results[compact] = run(compact)
            times[compact].append((time.process_time() - cpu, time.perf_counter() - wall))
    for n in policies:  # the same estimates (up to float rounding)
        assert results[True][n].lengths == results[False][n].lengths, n
        diff = max(abs(a - b) for a, b in zip(results[True][n].returns, results[False][n].returns))
        assert diff < 1e-3, (n, diff)
    lengths = [x for est in results[True].values() for x in est.lengths]
    med = {c: (statistics.median(t[0] for t in times[c]), statistics.median(t[1] for t in times[c]))
           for c in times}
    return (f"| {label} | {len(lengths)} | {statistics.mean(lengths):.1f} ({min(lengths)}-{max(lengths)}) "
            f"| {sum(lengths):,} / {len(lengths) * max(lengths):,} "
            f"| {med[False][0]:.2f} ({med[False][1]:.2f}) | {med[True][0]:.2f} ({med[True][1]:.2f}) "
            f"| {med[False][0] / med[True][0]:.2f}x |")


if __name__ == "__main__":
    main()
