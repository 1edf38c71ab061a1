"""CPU time of one PCM training update: eager, under ``torch.compile`` and under bf16 autocast.

Every variant is a :class:`~torchrl_pcm.training.WorldModelTrainer` on the same data and settings
(the default batch, CPU model sizes, one torch thread); after a warm-up (which includes the
compilation) the variants take turns for ``--rounds`` rounds of ``--updates`` updates each, so
load on the machine hits them alike. Prints a table of the median CPU ms per update.

    PYTHONPATH=. python benchmarks/update_numerics.py --data /tmp/cal/hopper/data
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from benchmarks.training_efficiency import time_updates
from torchrl_pcm.benchmark import CPU_MODEL
from torchrl_pcm.data import TrajectoryDataset
from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model

VARIANTS = ("eager", "compile: loss", "compile: MLPs", "bf16 autocast")


def _trainer(dataset, variant: str) -> WorldModelTrainer:
    torch.manual_seed(0)
    model = build_model(dataset, policy_conditioned=True, **CPU_MODEL)
    config = TrainingConfig(max_updates=10**9, eval_every=10**9, patience=10**6, logger=None,
                            progress=False, checkpoint_every=0)
    trainer = WorldModelTrainer(model, dataset, config)
    if variant == "compile: loss":
        trainer.loss = torch.compile(trainer.loss)
    elif variant == "compile: MLPs":  # the dynamics and decoder networks; the GRU stays eager
        model.dynamics, model.decoder = torch.compile(model.dynamics), torch.compile(model.decoder)
    elif variant == "bf16 autocast":
        loss = trainer.loss

        def autocast_loss(chunk):
            with torch.autocast("cpu", dtype=torch.bfloat16):
                return loss(chunk)
        trainer.loss = autocast_loss
    return trainer


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="a saved TrajectoryDataset (a benchmark run's data/)")
    p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    p.add_argument("--updates", type=int, default=30)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--warmup", type=int, default=5)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    dataset = TrajectoryDataset.load(args.data)
    trainers, warmup = {}, {}
    for variant in args.variants:
        trainers[variant] = _trainer(dataset, variant)
        start = time.perf_counter()
        for _ in range(args.warmup):
            trainers[variant]._update()
        warmup[variant] = time.perf_counter() - start
        print(f"{variant}: warm-up {warmup[variant]:.1f} s", flush=True)
    times = time_updates(trainers, args.updates, args.rounds)
    base = np.median(times[args.variants[0]])
    print(f"\n| variant | warm-up s ({args.warmup} updates) | CPU ms / update (median, range) | relative to {args.variants[0]} |")
    print("|---|---|---|---|")
    for variant, ts in times.items():
        print(f"| {variant} | {warmup[variant]:.1f} | {np.median(ts):.1f} ({min(ts):.1f}-{max(ts):.1f}) "
              f"| {np.median(ts) / base:.2f}x |")


if __name__ == "__main__":
    main()
