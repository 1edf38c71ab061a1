"""Model predictive control (CEM) in HalfCheetah-v5 with PCM, PAM and the true simulator.

Reproduces the shape of the paper's Sec. 6.2.3 / Fig. 5 at a small scale:

1. collect a dataset from several behaviour policies (the zoo policies in ``../shared/zoo``
   plus noisy copies; random policies when the zoo is absent);
2. train a PCM and a PAM on it with ``torchrl_pcm.training.train`` (small budget);
3. run CEM-MPC on the real env with PCM, PAM and the true dynamics (MuJoCo itself) for the same
   episodes, via :func:`torchrl_pcm.planning.run_mpc_comparison`;
4. print each model's cumulative reward per episode and the regret of its plans.

Regret (paper Fig. 5b), at real step ``t`` of an episode driven by a model's controller:
``R*(s_t, a*) - R*(s_t, a_hat)``, where ``a_hat`` is the model's chosen plan (final CEM mean, its
first action is executed), ``a*`` is the plan a CEM search with the true dynamics chooses from the
same real state, same settings and same initial mean, and ``R*`` is the true undiscounted
``horizon``-step return of a plan in the simulator. Lower is better; 0 means the model's plan is
as good, in truth, as the true-dynamics planner's.

Settings. The defaults run in a few minutes on 2 CPU cores (small networks, a short training
budget, 1 episode of 100 steps, horizon 10, 64 candidates, 3 iterations); a model trained this
briefly plans much worse than the simulator, so expect PCM/PAM far below "true". The paper's
settings are ``--planning-horizon 30 --num-candidates 500 --top-k 50 --optim-steps 25 --mpc-steps 1000``
with models trained to convergence on a large dataset (``--model-size paper
--episodes-per-policy 20 --max-steps 1000 --train-updates 20000``): about 5 s per action for
PCM and ~20 s for the true simulator on one CPU core (see docs/benchmarks.md), i.e. hours per
episode on a CPU.

Run::

    PYTHONPATH=. python examples/mpc_halfcheetah.py
    PYTHONPATH=. python examples/mpc_halfcheetah.py --mpc-steps 200 --regret-every 10
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path


@dataclasses.dataclass
class Args:
    env_id: str = "HalfCheetah-v5"
    zoo: str = ""  # policy zoo folder; "" = $TORCHRL_PCM_ZOO or ../shared/zoo beside the repo
    episodes_per_policy: int = 2  # dataset episodes per behaviour policy
    max_steps: int = 200  # dataset episode length
    noise: float = 0.3  # each zoo policy also collects with Gaussian action noise of this std
    model_size: str = "small"  # "small" (fast on CPU) or "paper" (the paper's architecture)
    train_updates: int = 400  # optimiser steps per model
    mpc_episodes: int = 1
    mpc_steps: int = 100  # real steps per MPC episode (paper: 1000)
    planning_horizon: int = 10  # paper: 30
    num_candidates: int = 64  # paper: 500
    top_k: int = 8  # paper: 50
    optim_steps: int = 3  # paper: 25
    alpha: float = 0.1  # paper: 0.1
    regret_every: int = 5  # compute the regret every this many real steps
    seed: int = 0
    threads: int = 1  # torch threads (1 avoids oversubscribing shared cores)
    out: str = ""  # write the results as JSON here


SMALL = dict(hidden_size=64, encoder_hidden_size=32, embedding_size=16, decoder_hidden_size=64)


def parse_args() -> Args:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for f in dataclasses.fields(Args):
        parser.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    return Args(**vars(parser.parse_args()))


def behaviour_policies(args: Args) -> dict:
    """Zoo policies (and noisy copies) when the zoo is there, else seeded random policies."""
    from torchrl_pcm.policies import GaussianNoise, RandomPolicy, load_policy

    zoo = Path(args.zoo or os.environ.get("TORCHRL_PCM_ZOO", "")
               or Path(__file__).resolve().parents[2] / "shared" / "zoo")
    files = sorted((zoo / args.env_id).glob("*.json"))
    if not files:
        print(f"no zoo policies under {zoo / args.env_id}: using random policies")
        return {f"random{i}": RandomPolicy(6, -1.0, 1.0, seed=args.seed + i) for i in range(4)}
    policies = {}
    for i, f in enumerate(files):
        policy = load_policy(f)
        policies[f.stem] = policy
        policies[f"{f.stem}+noise"] = GaussianNoise(policy, args.noise, -1.0, 1.0, seed=args.seed + i)
    policies["random"] = RandomPolicy(6, -1.0, 1.0, seed=args.seed)
    return policies


def main(args: Args) -> None:
    import torch

    from torchrl_pcm.data import TrajectoryDataset, collect
    from torchrl_pcm.planning import run_mpc_comparison
    from torchrl_pcm.training import TrainingConfig, train

    torch.set_num_threads(args.threads)
    start = time.perf_counter()

    # 1. dataset
    policies = behaviour_policies(args)
    data = collect(args.env_id, policies, num_episodes=args.episodes_per_policy,
                   max_steps=args.max_steps, seed=args.seed, progress=False)
    dataset = TrajectoryDataset(data)
    print(f"dataset: {len(dataset)} transitions, {dataset.num_episodes} episodes from "
          f"{len(policies)} policies ({time.perf_counter() - start:.0f} s)")

    # 2. models
    sizes = SMALL if args.model_size == "small" else {}
    config = TrainingConfig(max_updates=args.train_updates, eval_every=max(args.train_updates // 4, 1),
                           seed=args.seed, progress=False, logger=None)
    models = {}
    for name, conditioned in (("pcm", True), ("pam", False)):
        t0 = time.perf_counter()
        models[name] = train(dataset, policy_conditioned=conditioned, config=config, **sizes)
        print(f"trained {name} ({args.train_updates} updates, {time.perf_counter() - t0:.0f} s)")

    # 3. MPC with PCM, PAM and the true dynamics, same episodes and seeds
    result = run_mpc_comparison(
        args.env_id, models, episodes=args.mpc_episodes, steps=args.mpc_steps,
        planning_horizon=args.planning_horizon, num_candidates=args.num_candidates,
        top_k=args.top_k, optim_steps=args.optim_steps, alpha=args.alpha, regret_every=args.regret_every,
        seed=args.seed, log=print,
    )

    # 4. report: cumulative reward per episode (Fig. 5a) and plan regret (Fig. 5b)
    print("\n" + result.table())
    marks = sorted({0, args.mpc_steps // 4, args.mpc_steps // 2, args.mpc_steps - 1})
    print("\ncumulative reward of episode 0 at steps", marks)
    for name, run in result.runs.items():
        cum = torch.tensor(run.rewards[0]).cumsum(0)
        print(f"  {name:<6}", "  ".join(f"{cum[min(m, len(cum) - 1)].item():9.1f}" for m in marks))
    if args.out:
        Path(args.out).write_text(result.to_json())
        print(f"results written to {args.out}")
    print(f"total {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main(parse_args())
