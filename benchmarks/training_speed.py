"""Training throughput of PCM and PAM (default architecture and TrainingConfig) and the share of
each update spent outside the model's forward/backward/optimizer step.

    PYTHONPATH=. python benchmarks/training_speed.py --updates 150 --threads 1 2

Prints a markdown table. Data: synthetic Hopper-shaped episodes (11-d observations, 3-d actions,
1000 steps each): throughput does not depend on the values.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from torchrl_pcm.data import TrajectoryDataset
from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model


def synthetic_dataset(episodes: int, length: int, obs_dim: int = 11, act_dim: int = 3) -> TrajectoryDataset:
    g = torch.Generator().manual_seed(0)
    n = episodes * length
    obs = torch.randn(episodes, length + 1, obs_dim, generator=g).cumsum(1) * 0.1
    done = torch.zeros(episodes, length, 1, dtype=torch.bool)
    done[:, -1] = True
    td = TensorDict({
        "observation": obs[:, :-1].reshape(n, obs_dim),
        "action": torch.rand(n, act_dim, generator=g) * 2 - 1,
        "episode": torch.arange(episodes).repeat_interleave(length),
        ("next", "observation"): obs[:, 1:].reshape(n, obs_dim),
        ("next", "reward"): torch.randn(n, 1, generator=g),
        ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        ("next", "truncated"): done.reshape(n, 1),
        ("next", "done"): done.reshape(n, 1),
    }, [n])
    return TrajectoryDataset(td)


def measure(dataset, conditioned: bool, updates: int, eval_every: int) -> dict:
    torch.manual_seed(0)
    model = build_model(dataset, policy_conditioned=conditioned)
    config = TrainingConfig(max_updates=updates, eval_every=eval_every, patience=10**6, progress=False,
                           logger="csv", checkpoint_every=0)
    import tempfile

    with tempfile.TemporaryDirectory() as out:
        trainer = WorldModelTrainer(model, dataset, config, out_dir=out)
        t = time.perf_counter()
        trainer.fit()
        total = time.perf_counter() - t
    train_time = total - trainer.time_in_eval
    return {
        "model": "PCM" if conditioned else "PAM",
        "ms_per_update": 1000 * train_time / trainer.updates,
        "transitions_per_s": trainer.transitions_seen / train_time,
        "outside_share": (train_time - trainer.time_in_model) / train_time,
        "eval_s": trainer.time_in_eval,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=150)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    dataset = synthetic_dataset(args.episodes, 1000)
    c = TrainingConfig()
    print(f"data: {dataset!r}; {args.updates} updates, the default batch ({c.batch_episodes} "
          f"{c.batch_composition} x {c.chunk_len} steps), logging every {c.log_every} updates, "
          "holdout check at the end (timed apart)\n")
    print("| threads | model | ms / update | transitions / s | share outside fwd/bwd/step | holdout check (s) |")
    print("|---|---|---|---|---|---|")
    for threads in args.threads:
        torch.set_num_threads(threads)
        for conditioned in (True, False):
            r = measure(dataset, conditioned, args.updates, eval_every=args.updates)
            print(f"| {threads} | {r['model']} | {r['ms_per_update']:.1f} | {r['transitions_per_s']:,.0f} "
                  f"| {100 * r['outside_share']:.1f}% | {r['eval_s']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
