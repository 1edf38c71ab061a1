"""How much a trained PCM's dynamics lean on the exact embedding of the episode at hand.

    PYTHONPATH=. python benchmarks/embedding_reliance.py /tmp/s34/pcm-base /tmp/s34/pcm-ed02

Reads finished benchmark runs (``torchrl-pcm benchmark ... --methods PCM --out DIR``). For every
saved PCM it recomputes the one-step dynamics MSE (normalised units, dropout off, teacher-forced
as early stopping scores it) on the episodes its training used and on those it held out (the
run's own split), each with four embeddings at every step: the episode's own; the encoder's
start embedding (no information about the policy); and the embedding, at the same step, of
another episode of the same behaviour policy, or of another policy (chosen at random, seeded).
A model whose error multiplies with another episode's embedding of the *same* policy has learnt
the episode, not the policy: in an imagined rollout of an unseen policy the embedding is never one
it trained on. Prints a markdown table (one row per model, then the mean per run) with the run's
OPE error per model beside it. The true values are read only to print that error.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from benchmarks._tables import run_training_config
from torchrl_pcm.data import TrajectoryDataset
from torchrl_pcm.keys import MASK
from torchrl_pcm.metrics import absolute_error
from torchrl_pcm.world_model import PolicyConditionedWorldModel

SOURCES = ("own", "start", "same policy", "other policy")


def donors(policy_ids: torch.Tensor, same_policy: bool, seed: int = 0) -> torch.Tensor:
    """For each episode another one of the same policy (or of another policy), at random; itself
    where there is none."""
    g = torch.Generator().manual_seed(seed)
    ids, picks = policy_ids.tolist(), []
    for i, p in enumerate(ids):
        pool = [j for j, q in enumerate(ids) if j != i and (q == p) == same_policy]
        picks.append(pool[int(torch.randint(len(pool), (1,), generator=g))] if pool else i)
    return torch.tensor(picks)


@torch.no_grad()
def one_step_errors(model: PolicyConditionedWorldModel, split) -> dict[str, float]:
    """The split's masked one-step MSE with each embedding source of :data:`SOURCES`."""
    td = split.episodes(range(split.num_episodes))
    obs, act, mask = td["observation"], td["action"], td[MASK].bool()
    target = model.normalize_targets(obs, td["next", "observation"], td["next", "reward"])
    own, _ = model.sequence(obs, act)
    lengths = split.episode_lengths
    out = {}
    for source in SOURCES:
        if source == "own":
            z = own
        elif source == "start":
            z = model.initial_state(obs.shape[:-1]).get("embedding")
        else:  # the donor's embedding at the same step (its last one past its end)
            d = donors(split.episode_policy_ids, source == "same policy")
            step = torch.minimum(torch.arange(obs.shape[1])[None], (lengths[d] - 1)[:, None])
            z = torch.gather(own[d], 1, step[..., None].expand(-1, -1, own.shape[-1]))
        err = (model.predict(obs, act, z).loc - target).pow(2).mean(-1)
        out[source] = float(err[mask].mean())
    return out


def rows(run: Path, data: Path | None = None) -> list[dict]:
    results = json.loads((run / "results.json").read_text())
    names = list(results["true_values"])
    truth = [results["true_values"][n]["value"] for n in names]
    dataset = TrajectoryDataset.load(data or run / "data")
    out = []
    for seed, by_name in results["estimate_details"]["PCM"].items():
        model = PolicyConditionedWorldModel.load(run / f"seed{seed}" / "pcm.pt").eval()
        train, holdout = run_training_config(results, seed).split(dataset)
        row = {"seed": int(seed), "ope_error": absolute_error(truth, [by_name[n]["value"] for n in names])}
        row.update({f"train {s}": e for s, e in one_step_errors(model, train).items()})
        row.update({f"holdout {s}": e for s, e in one_step_errors(model, holdout).items()})
        out.append(row)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="+", help="finished benchmark runs with PCM models")
    parser.add_argument("--data", type=Path, help="their dataset folder (default: RUN/data)")
    args = parser.parse_args(argv)
    columns = ["train own", *(f"holdout {s}" for s in SOURCES), "ope_error"]
    print("| run | seed | " + " | ".join(c.replace("ope_error", "OPE abs. error") for c in columns) + " |")
    print("|---|---|" + "---|" * len(columns))
    for run in args.runs:
        found = rows(run, args.data)
        for r in found + [{"seed": "mean", **{c: np.mean([r[c] for r in found]) for c in columns}}]:
            print(f"| {run.name} | {r['seed']} | " + " | ".join(f"{r[c]:.3f}" for c in columns) + " |", flush=True)


if __name__ == "__main__":
    main()
