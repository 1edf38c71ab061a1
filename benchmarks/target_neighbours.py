"""Do the targets go where the data has been? Their real and imagined states' distance to the data.

    PYTHONPATH=. python benchmarks/target_neighbours.py /tmp/sacrep/pcm-8000 /tmp/sacrep/pam-8000 --data /tmp/cal/hc-sac/data --imagined --errors /tmp/sacrep/pcm-8000 ...

For each finished ``torchrl-pcm benchmark`` run, with :class:`~torchrl_pcm.evaluation.StateSupport`
(distances to the nearest data state, in the data's per-dimension standard deviations; medians
over steps):

- the yardsticks: the data's own episodes held out from the rest, ``--holdout`` of them at random
  and the data's last ``--holdout`` (for a training run's data: its newest policies), and each
  behaviour policy (up to 8) held out from the others (the median; each is printed);
- *real*: a few real episodes of every target (seeds apart from the truth's);
- *imagined* (``--imagined``): the target's rollouts in each of the run's seed-0 models, as
  ``evaluate(..., support=...)`` (and ``torchrl-pcm evaluate --support``) report them: a measure
  that needs no real rollout.

``--errors RUN ...`` adds each target's OPE error (estimate minus truth, over the range of true
values, mean over the seeds and methods of those of the runs made on the same data) and scipy's
Spearman correlation of each distance with its absolute value over the targets; ``--plot PATH``
draws the absolute error against the real states' distance over the yardstick (``--scale
policies``: over the behaviour policies' median). The true values
only describe here; nothing is chosen on them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from benchmarks._tables import data_folders, runs_parser, save_figure
from torchrl_pcm.benchmark import make_policies
from torchrl_pcm.data import TrajectoryDataset, collect
from torchrl_pcm.evaluation import StateSupport, evaluate, policy_yardstick
from torchrl_pcm.metrics import normalised_errors
from torchrl_pcm.world_model import PolicyConditionedWorldModel


def measure(run: Path, data_dir: Path, episodes: int, holdout: int, imagined: bool):
    """The yardsticks, and per target its real (and imagined) states' median distance to the data."""
    results = json.loads((run / "results.json").read_text())
    c = results["config"]
    data = TrajectoryDataset.load(data_dir)
    support = StateSupport.from_dataset(data)
    last = data.data["episode"].unique()[-holdout:].tolist()
    yardsticks = {f"{holdout} random episodes": support.heldout_distance(holdout),
                  f"the last {holdout} episodes": support.heldout_distance(last)}
    if support.policy_count > 1:  # the yardstick for an unseen policy: a behaviour policy against the others
        by_policy = support.heldout_policy_distances()
        yardsticks[f"each of {len(by_policy)} behaviour policies (median)"] = policy_yardstick(by_policy)
        print(f"{run.name}: each behaviour policy's states' distance to the others': "
              + ", ".join(f"{data.policy_names[p]} {d:.2f}" for p, d in by_policy.items()))
    names = list(results["true_values"])
    policies = make_policies(names, c["env_id"], c["policy_dir"])
    rows = {}
    for name in names:
        real = collect(c["env_id"], {name: policies[name]}, episodes, max_steps=c["max_steps"], seed=10_000,
                       progress=False)
        rows[name] = {"real": support.median_distance(real["observation"])}
    for method in results["estimates"] if imagined else ():
        if method == "FQE":
            continue
        model = PolicyConditionedWorldModel.load(run / "seed0" / f"{method.lower()}.pt")
        estimates = evaluate(model, policies, num_rollouts=c["num_rollouts"], max_steps=c["eval_max_steps"] or c["max_steps"],
                             gamma=c["gamma"], initial_observations=data, env_id=c["env_id"], progress=False,
                             support=support)
        for name in names:
            rows[name][f"imagined, {method}"] = estimates[name].support_distance
    return results, yardsticks, rows


DATA_KEYS = ("env_id", "behaviour", "episodes_per_policy", "max_steps", "data_seed")


def target_errors(run: Path, runs: list[Path]) -> dict[str, float]:
    """Each target's mean signed error, over the range of true values, over the methods and seeds
    of those ``runs`` whose data is ``run``'s."""
    data = {k: json.loads((run / "results.json").read_text())["config"][k] for k in DATA_KEYS}
    errors: dict[str, list[float]] = {}
    for other in runs:
        results = json.loads((other / "results.json").read_text())
        if any(results["config"][k] != data[k] for k in DATA_KEYS):
            continue
        names = list(results["true_values"])
        truth = [results["true_values"][n]["value"] for n in names]
        for method, by_seed in results["estimates"].items():
            if method == "FQE":
                continue
            for values in by_seed.values():
                for name, error in zip(names, normalised_errors(truth, [values[n] for n in names])):
                    errors.setdefault(name, []).append(float(error))
    return {name: float(np.mean(e)) for name, e in errors.items()}


def main() -> None:
    parser = runs_parser(__doc__, "finished benchmark --out folders (with data/)")
    parser.add_argument("--episodes", type=int, default=2, help="real episodes per target")
    parser.add_argument("--holdout", type=int, default=15, help="data episodes held out as yardsticks")
    parser.add_argument("--imagined", action="store_true",
                        help="also the targets' imagined states in each of the run's seed-0 models")
    parser.add_argument("--errors", type=Path, nargs="*", default=[],
                        help="finished runs on the same data and targets whose per-target errors to correlate")
    parser.add_argument("--plot", type=Path, help="write |OPE error| against the real states' distance here")
    parser.add_argument("--scale", choices=("episodes", "policies"), default="episodes",
                        help="the plot's unit: the random held-out episodes' distance, or the behaviour policies' median")
    args = parser.parse_args()
    torch.set_num_threads(1)
    points = {}
    for run, folder in zip(args.runs, data_folders(parser, args.runs, args.data)):
        errors = target_errors(run, args.errors)
        results, yardsticks, rows = measure(run, folder, args.episodes, args.holdout, args.imagined)
        if errors:  # one series per dataset: runs on the same data share their errors
            if args.scale == "policies" and len(yardsticks) < 3:
                parser.error(f"--scale policies: {run.name}'s data has one behaviour policy")
            scale = list(yardsticks.values())[-1 if args.scale == "policies" else 0]
            c = results["config"]
            behaviour = ", ".join(c["behaviour"])  # a long list is named by the run's folder instead
            points[f"{c['env_id']}, {behaviour if len(behaviour) < 40 else run.name}"] = [
                (rows[n]["real"] / scale, abs(errors[n])) for n in rows if n in errors]
        print(f"\n{run.name}: median distance to the nearest data state, in the data's standard deviations; "
              + "; ".join(f"{label} held out: {d:.2f}" for label, d in yardsticks.items()) + "\n")
        keys = list(next(iter(rows.values())))
        print("| target | true value | " + " | ".join(f"{k} states" for k in keys) + " | OPE error |")
        print("|---|---|" + "---|" * len(keys) + "---|")
        for name, r in rows.items():
            err = f"{errors[name]:+.3f}" if name in errors else ""
            print(f"| {name} | {results['true_values'][name]['value']:.0f} | "
                  + " | ".join(f"{r[k]:.2f}" for k in keys) + f" | {err} |")
        targets = [n for n in rows if n in errors]
        if len(targets) > 2:
            size = [abs(errors[n]) for n in targets]
            print(f"\nSpearman with |OPE error| over {len(targets)} targets: " + ", ".join(
                f"{k} {spearmanr([rows[n][k] for n in targets], size).statistic:+.2f}" for k in keys))
    if args.plot and points:
        plot(points, args.plot, f"{args.holdout} held-out data episodes'" if args.scale == "episodes"
             else "a held-out behaviour policy's (median)")


def plot(points: dict[str, list[tuple[float, float]]], path: Path, unit: str) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for i, (label, xy) in enumerate(points.items()):
        ax.plot(*zip(*xy), "o", color=f"C{i}", label=label)
    ax.axvline(1.0, color="0.5", lw=1, ls="--")
    ax.set(xlabel=f"target's real states' distance to the data / {unit}",
           ylabel="|OPE error| / range of true values", xlim=(0, None), ylim=(0, None),
           title="each target: its error against how far it leaves the data")
    ax.legend(fontsize=8)
    save_figure(fig, path)


if __name__ == "__main__":
    main()
