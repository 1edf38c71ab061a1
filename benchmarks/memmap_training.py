"""Training from memory-mapped datasets: peak resident memory and throughput against the data's size.

    PYTHONPATH=. python benchmarks/memmap_training.py --sizes 1000000 10000000 --updates 300

Writes synthetic Hopper-shaped datasets (11-d observations, 3-d actions, episodes of 200-1000
steps) to ``--data-dir`` with :class:`~torchrl_pcm.data.writer.DatasetWriter`, one part of
100 episodes at a time, then trains on each in a fresh process (``TrajectoryDataset.load(...,
mmap=True)``, the CPU model sizes, one thread), so that each process's peak RSS
(``getrusage``'s ``ru_maxrss``) is its own. With ``--in-memory`` the smallest size is also
trained after loading it into memory, the path for data that fits. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict


@dataclass
class Args:
    sizes: tuple = (1_000_000, 10_000_000)  # transitions per dataset
    updates: int = 300
    batch_episodes: int = 32
    chunk_len: int = 50
    holdout_fraction: float = 0.04  # at least 64 episodes (one holdout batch) at every size
    data_dir: str = "/tmp/pcm-memmap-bench"
    in_memory: bool = False
    keep: bool = False


BYTES_PER_TRANSITION = (11 + 3 + 11 + 1) * 4 + 4 + 2 * 8  # floats, 4 bool flags, episode and policy ids


def write_dataset(path: Path, transitions: int) -> None:
    """Synthetic episodes (values do not change the speed), written 100 episodes at a time."""
    from torchrl_pcm.data import DatasetInfo, DatasetWriter

    g = torch.Generator().manual_seed(0)
    lengths = []
    while sum(lengths) < transitions:
        lengths.append(int(torch.randint(200, 1001, (1,), generator=g)))
    lengths[-1] -= sum(lengths) - transitions
    with DatasetWriter(path, info=DatasetInfo(env_id="Hopper-v5"), overwrite=True) as writer:
        for first in range(0, len(lengths), 100):
            part = lengths[first:first + 100]
            n = sum(part)
            states = torch.randn(n + len(part), 11, generator=g).cumsum(0) * 0.01
            keep = torch.ones(len(states), dtype=torch.bool)
            keep[torch.cumsum(torch.tensor(part) + 1, 0) - 1] = False  # each episode's own last state
            obs_rows = torch.arange(len(states))[keep]
            truncated = torch.zeros(n, 1, dtype=torch.bool)
            truncated[torch.cumsum(torch.tensor(part), 0) - 1] = True
            writer.append(TensorDict({
                "observation": states[obs_rows],
                "action": torch.rand(n, 3, generator=g) * 2 - 1,
                "episode": torch.arange(first, first + len(part)).repeat_interleave(torch.tensor(part)),
                "policy_id": torch.zeros(n, dtype=torch.long),
                ("next", "observation"): states[obs_rows + 1],
                ("next", "reward"): torch.randn(n, 1, generator=g),
                ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
                ("next", "truncated"): truncated,
                ("next", "done"): truncated,
            }, [n]))


def _memory() -> dict:
    """This process's peak RSS, and its current own (anonymous) and file-backed RSS, in MB."""
    status = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines() if ":" in line)
    kb = {k: int(status[k].split()[0]) for k in ("RssAnon", "RssFile") if k in status}
    return {"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "anon_mb": kb.get("RssAnon", 0) / 1024, "file_mb": kb.get("RssFile", 0) / 1024}


def child(path: str, mmap: bool, args: Args) -> dict:
    """One training run in this (fresh) process."""
    from torchrl_pcm.benchmark_presets import CPU_MODEL
    from torchrl_pcm.data import TrajectoryDataset
    from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model

    torch.set_num_threads(1)
    torch.zeros(1).sum()  # torch's own start-up memory before the baseline
    baseline = _memory()["peak_rss_mb"]
    t = time.perf_counter()
    data = TrajectoryDataset.load(path, mmap=mmap)
    open_s = time.perf_counter() - t
    torch.manual_seed(0)
    t = time.perf_counter()
    model = build_model(data, **CPU_MODEL)  # the normalisation statistics: one pass over the data
    config = TrainingConfig(max_updates=args.updates, eval_every=10 * args.updates, batch_episodes=args.batch_episodes,
                            chunk_len=args.chunk_len, holdout_fraction=args.holdout_fraction, logger=None,
                            progress=False, checkpoint_every=0)
    trainer = WorldModelTrainer(model, data, config)  # the split, and the fingerprint: one more pass
    setup_s = time.perf_counter() - t
    setup_peak = _memory()["peak_rss_mb"]
    t = time.perf_counter()
    trainer.fit()
    train_s = time.perf_counter() - t - trainer.time_in_eval
    return {"transitions": len(data), "episodes": data.num_episodes, "mmap": mmap, "baseline_mb": baseline,
            "open_s": open_s, "setup_s": setup_s, "eval_s": trainer.time_in_eval,
            "transitions_per_s": trainer.transitions_seen / train_s, "setup_peak_mb": setup_peak,
            "outside_share": 1 - trainer.time_in_model / train_s, **_memory()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(Args.sizes))
    parser.add_argument("--updates", type=int, default=Args.updates)
    parser.add_argument("--data-dir", default=Args.data_dir)
    parser.add_argument("--in-memory", action="store_true", help="also train the smallest size loaded into memory")
    parser.add_argument("--keep", action="store_true", help="keep the written datasets (and reuse kept ones)")
    parser.add_argument("--child", nargs=2, metavar=("PATH", "MMAP"), help=argparse.SUPPRESS)
    ns = parser.parse_args()
    args = Args(sizes=tuple(ns.sizes), updates=ns.updates, data_dir=ns.data_dir, in_memory=ns.in_memory, keep=ns.keep)
    if ns.child:
        print(json.dumps(child(ns.child[0], ns.child[1] == "1", args)))
        return

    root = Path(args.data_dir)
    root.mkdir(parents=True, exist_ok=True)
    need = sum(args.sizes) * BYTES_PER_TRANSITION
    free = shutil.disk_usage(root).free
    if free < 1.2 * need:
        sys.exit(f"{root}: {free / 1e9:.1f} GB free, the datasets need {need / 1e9:.1f} GB")
    runs = [(size, True) for size in args.sizes] + ([(min(args.sizes), False)] if args.in_memory else [])
    rows = []
    for size in sorted(set(args.sizes)):
        path = root / f"data-{size}"
        meta = path / "dataset.json"
        if args.keep and meta.is_file() and json.loads(meta.read_text())["num_transitions"] == size:
            continue  # kept from an earlier run
        t = time.perf_counter()
        write_dataset(path, size)
        print(f"wrote {size:,} transitions to {path} in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    for size, mmap in runs:
        out = subprocess.run([sys.executable, __file__, "--child", str(root / f"data-{size}"), str(int(mmap)),
                              "--updates", str(args.updates)], capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(rows[-1], file=sys.stderr)
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)

    print("| transitions | episodes | loaded | open (s) | stats + split + fingerprint (s) | transitions / s "
          "| time outside the model | peak RSS (MB) | after imports | after setup | RSS at the end: own / file pages (MB) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['transitions']:,} | {r['episodes']:,} | {'memory-mapped' if r['mmap'] else 'in memory'} "
              f"| {r['open_s']:.1f} | {r['setup_s']:.1f} | {r['transitions_per_s']:,.0f} | {r['outside_share']:.1%} "
              f"| {r['peak_rss_mb']:,.0f} "
              f"| {r['baseline_mb']:,.0f} | {r['setup_peak_mb']:,.0f} | {r['anon_mb']:,.0f} / {r['file_mb']:,.0f} |")


if __name__ == "__main__":
    main()
