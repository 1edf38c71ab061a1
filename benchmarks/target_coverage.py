"""Does a benchmark's data cover its targets? Real target states outside the data, and the data's best return.

    PYTHONPATH=. python benchmarks/target_coverage.py /tmp/rep/hopper-pcm-8000 /tmp/rep/halfcheetah-pcm-8000

For each finished ``torchrl-pcm benchmark`` run: the behaviour data's best discounted episode
return against each target's true value, and the share of the target's real states (a few
episodes in the simulator, seeds apart from the truth's) that lie outside the model's clamp
range (the data's observation range widened by ``PCMEnv``'s default ``obs_margin``, 10% of the
span) in at least one dimension. A model cannot imagine such a state: a target that lives there
is valued from the data's edge. The true values only describe; nothing is chosen on them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from torchrl_pcm.benchmark import behaviour_values, make_policies
from torchrl_pcm.data import TrajectoryDataset, collect

MARGIN = 0.1  # PCMEnv's default obs_margin


def coverage(run: Path, episodes: int) -> None:
    results = json.loads((run / "results.json").read_text())
    c = results["config"]
    data = TrajectoryDataset.load(run / "data")
    obs = data.data["observation"]
    low, high = obs.min(0).values, obs.max(0).values
    low, high = low - MARGIN * (high - low), high + MARGIN * (high - low)
    best = max(behaviour_values(data, c["gamma"]).values())
    names = list(results["true_values"])
    policies = make_policies(names, c["env_id"], c["policy_dir"])
    print(f"\n{run.name}: {data.num_episodes} episodes, best discounted return in the data {best:.0f}\n")
    print("| target | true value | above the data's best | real states outside the clamp range |")
    print("|---|---|---|---|")
    for name in names:
        real = collect(c["env_id"], {name: policies[name]}, episodes, max_steps=c["max_steps"], seed=10_000,
                       progress=False)["observation"]
        outside = ((real < low) | (real > high)).any(-1).float().mean().item()
        value = results["true_values"][name]["value"]
        print(f"| {name} | {value:.0f} | {'yes' if value > best else 'no'} | {100 * outside:.0f}% |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="+", help="finished benchmark --out folders (with data/)")
    parser.add_argument("--episodes", type=int, default=2, help="real episodes per target")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for run in args.runs:
        coverage(run, args.episodes)


if __name__ == "__main__":
    main()
