"""Distributed OPE on Ray: wall time of N policies on 1 against 2 workers, and single-process.

    PYTHONPATH=. python benchmarks/distributed_ope.py --policies 1000 --workers 1 2

The policies are perturbed copies of one built-in policy, ``builtin:hopper_ars_040+gauss=0.1,
seed=i`` (each its own noise stream), evaluated in an untrained Hopper-sized model (``--hidden``
wide; speed does not depend on the weights) with the termination rule off, so every rollout runs
all ``--max-steps`` steps. ``single process`` is :func:`torchrl_pcm.evaluate` in this process
on one thread (building the policies included); each ``evaluate_distributed`` run includes
starting its workers (a Ray actor each: importing torch and the package, rebuilding the model)
on a local Ray instance started once beforehand (its start-up is reported on its own). The last
column compares each run's values with the single-process ones (the batches differ, so float
rounding may). The machine's 1-minute load average before each run says how much of the cores
other jobs took (a speed-up from 2 workers needs 2 idle cores).
"""

from __future__ import annotations

import argparse
import logging
import os
import time

import torch

from torchrl_pcm import evaluate
from torchrl_pcm.distributed import evaluate_distributed
from torchrl_pcm.policies import make_policy
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig


def hopper_model(hidden: int) -> PolicyConditionedWorldModel:
    torch.manual_seed(0)
    model = PolicyConditionedWorldModel(WorldModelConfig(
        obs_dim=11, act_dim=3, hidden_size=hidden, encoder_hidden_size=hidden // 2,
        embedding_size=16, decoder_hidden_size=hidden))
    starts = torch.randn(100, 11, generator=torch.Generator().manual_seed(0)) * 0.005
    starts[:, 0] += 1.25
    model.env_id, model.initial_observations = "Hopper-v5", starts
    return model


def max_rel_diff(a: dict, b: dict) -> float:
    return max(abs(a[n].value - b[n].value) / max(abs(b[n].value), 1e-12) for n in b)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", type=int, default=1000)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--num-rollouts", type=int, default=10)
    parser.add_argument("--max-steps", type=int, default=100)
    parser.add_argument("--hidden", type=int, default=64, help="width of the model's layers")
    parser.add_argument("--no-single", action="store_true", help="skip the single-process run")
    args = parser.parse_args()
    import ray

    torch.set_num_threads(1)
    model = hopper_model(args.hidden)
    specs = [f"builtin:hopper_ars_040+gauss=0.1,seed={i}" for i in range(args.policies)]
    ope = dict(num_rollouts=args.num_rollouts, max_steps=args.max_steps, termination="none")
    rows = []
    reference = None
    if not args.no_single:
        load, t = os.getloadavg()[0], time.perf_counter()
        policies = dict(make_policy(s, "Hopper-v5") for s in specs)
        reference = evaluate(model, policies, progress=False, **ope)
        rows.append(("single process (`evaluate`)", "-", time.perf_counter() - t, reference, load))
    t = time.perf_counter()
    ray.init(num_cpus=max(args.workers), include_dashboard=False, logging_level=logging.WARNING)
    ray_start = time.perf_counter() - t
    try:
        for w in args.workers:
            load, t = os.getloadavg()[0], time.perf_counter()
            est = evaluate_distributed(model, specs, workers=w, progress=False, **ope)
            rows.append(("`evaluate_distributed`", str(w), time.perf_counter() - t, est, load))
    finally:
        ray.shutdown()
    one = next((r[2] for r in rows if r[1] == "1"), None)
    print(f"{args.policies} policies x {args.num_rollouts} rollouts x {args.max_steps} steps, "
          f"model width {args.hidden}; Ray start-up {ray_start:.1f} s (not in the times below)\n")
    print("| run | workers | wall time (s) | policies/s | speed-up vs 1 worker | load before | "
          "max rel. diff vs single process |")
    print("|---|---|---|---|---|---|---|")
    for name, w, wall, est, load in rows:
        speed = f"{one / wall:.2f}x" if one is not None and w != "-" else "-"
        diff = "-" if reference is None or est is reference else f"{max_rel_diff(est, reference):.1e}"
        print(f"| {name} | {w} | {wall:.1f} | {args.policies / wall:.0f} | {speed} | {load:.1f} | {diff} |")


if __name__ == "__main__":
    main()
