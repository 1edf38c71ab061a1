"""Models trained apart, one per seed, joined into one ensemble: is it better than its members,
and do its intervals cover the truth?

    PYTHONPATH=. python benchmarks/seed_ensembles.py /tmp/sacrep/pcm-8000 /tmp/sacrep/pam-8000 --data /tmp/cal/hc-sac/data --plot p.png

Reads finished single-model runs (``torchrl-pcm benchmark --out DIR`` with two or more seeds; a
run given as ``DIR,DIR2,...`` is one setting whose seeds were run into several folders, as in
``compare_runs.py``, which refuses a seed given twice) and joins each method's seed models into one ensemble with
:meth:`~torchrl_pcm.PolicyConditionedWorldModel.from_members` (what ``torchrl-pcm evaluate
--model a.pt b.pt c.pt`` does). It rolls the ensemble out two ways (``member_sampling``):
``trajectory``, each rollout following one member and the value the members' mean (the average of
the seeds' estimates), and ``mean``, the members' mean prediction at each step (``evaluate``'s
default). For each it prints, beside the seeds' own errors (from ``results.json``), the OPE error,
Spearman, regret@1, the coverage and width of the 90% total interval, and the members' error
correlation over targets; then each target's truth against the ensemble's interval. The rollouts
use the run's first seed. The ensemble's training cost is the sum of its members' CPU-s.

``--behaviour-snapshots DIR`` (a SAC replay run's actors, ``collect_sac_run(snapshot_dir=)``)
adds the check a user can make from data alone: on runs whose seeds share one holdout
(``--holdout-split latest`` or ``policies``), each held-out episode's own policy is evaluated in
the ensemble (``mean``, sampling as it did) and the interval's coverage of those episodes' real
returns is printed beside the targets'. Scores are kept in ``RUN/seed_ensemble.json`` (a join's in
its first folder, named by the others too) and read back on the next call.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType

from benchmarks._tables import cell, data_folders, folders, label, runs_parser, save_figure
from benchmarks.compare_runs import setting_rows
from benchmarks.ensemble_propagation import _ope_kwargs, estimates_per_way
from benchmarks.validation_measures import snapshot_policies
from torchrl_pcm.benchmark import make_policies
from torchrl_pcm.data import TrajectoryDataset
from torchrl_pcm.metrics import absolute_error, calibration, rank_correlation, regret_at_k
from torchrl_pcm.training import TrainingConfig, WorldModelTrainer
from torchrl_pcm.training.validation import behaviour_estimates
from torchrl_pcm.world_model import PolicyConditionedWorldModel

WAYS = ("trajectory", "mean")


def _shares_holdout(run: Path) -> bool:
    """Whether every seed of a run held out the same episodes (not the default random split)."""
    config = json.loads((run / "results.json").read_text())["config"]
    return config.get("holdout_split", "episodes") != "episodes"


def behaviour_check(model, dataset, config: dict, seed: int, snapshots: Path) -> dict:
    """The ensemble's interval on the run's held-out behaviour episodes (one holdout for every seed)."""
    holdout = WorldModelTrainer(model, dataset, TrainingConfig(seed=seed, holdout_split=config["holdout_split"],
                                                               logger=None, progress=False)).holdout_set
    keep, policies = snapshot_policies(holdout, snapshots)
    real, est = behaviour_estimates(model, holdout.episodes(keep), policies, config["gamma"], seed=seed,
                                    exploration_type=ExplorationType.RANDOM)
    inside = [low <= r <= high for r, (low, high) in zip(real.tolist(), (e.interval() for e in est))]
    return {"coverage": float(np.mean(inside)), "real": real.tolist(), "values": [e.value for e in est]}


def score_run(spec, dataset: TrajectoryDataset, snapshots: Path | None = None) -> dict:
    """``{method: {...}}`` for one setting (a folder, or ``DIR,DIR2`` whose seeds were run into
    several): the seeds' own errors and CPU-s, each way's scores of the joined ensemble and its
    per-target intervals (and the behaviour check, see the module doc)."""
    first = folders(spec)[0]
    results = json.loads((first / "results.json").read_text())
    c, names = results["config"], sorted(results["true_values"])
    truth = [results["true_values"][n]["value"] for n in names]
    targets = make_policies(names, c["env_id"], c["policy_dir"])
    out = {}
    for row in setting_rows(str(spec)):  # refuses a seed given twice, or folders of other settings
        kind, seeds = row["method"], row["seeds"]
        if kind == "FQE":
            continue
        if len(seeds) < 2:
            raise SystemExit(f"{spec}: {kind} has one seed; an ensemble of seeds needs two or more")
        joined = PolicyConditionedWorldModel.from_members(
            [PolicyConditionedWorldModel.load(folder / f"seed{s}" / f"{kind.lower()}.pt")
             for folder, s in zip(row["folders"], seeds)]).eval()
        estimates = estimates_per_way(joined, targets, ways=WAYS, **_ope_kwargs(c, seeds[0], dataset))
        ways = {}
        for way, est in estimates.items():
            values = [est[n].value for n in names]
            cal = calibration(truth, [[est[n] for n in names]])
            ways[way] = {"ope_error": absolute_error(truth, values), "spearman": rank_correlation(truth, values),
                         "regret@1": regret_at_k(truth, values, 1), "coverage": cal["coverage"],
                         "width": cal["width"], "member_error": cal["member_absolute_error"],
                         "error_correlation": cal["member_error_correlation"],
                         "intervals": {n: [est[n].value, *est[n].interval()] for n in names}}
        behaviour = (behaviour_check(joined, dataset, c, int(seeds[0]), snapshots)
                     if snapshots is not None and _shares_holdout(first) else None)
        out[kind] = {"seeds": seeds, "updates": row["updates"], "behaviour": behaviour, "cpu_s": row["cpu_s"],
                     "seed_errors": row["error"], "truth": dict(zip(names, truth)), "ways": ways}
        print(f"{label(spec)} {kind}: {len(seeds)} seeds joined, OPE error "
              + ", ".join(f"{w} {ways[w]['ope_error']:.3f}" for w in WAYS), flush=True)
    return out


def saved_scores(spec) -> Path:
    """Where a setting's scores are kept: its first folder's ``seed_ensemble.json``, or for a join a
    file named by the other folders too, so a folder's own scores and its joins' do not mix."""
    first, *rest = folders(spec)
    return first / ("seed_ensemble.json" if not rest else f"seed_ensemble+{'+'.join(p.name for p in rest)}.json")


def report(runs: dict[str, dict]) -> None:
    print("\n| run | method | seeds | updates | training CPU-s (sum) | seeds' own error | ensemble error "
          "(trajectory / mean) | Spearman | regret@1 | coverage | width / value range | members' error correlation "
          "| coverage of held-out behaviour episodes |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for run, scored in runs.items():
        for kind, s in scored.items():
            w = s["ways"]

            def both(key, fmt=".3f", _w=w):
                return " / ".join(f"{_w[way][key]:{fmt}}" for way in WAYS)

            print(f"| {label(run)} | {kind} | {len(s['seeds'])} | {s['updates']} | {sum(s['cpu_s']):.0f} "
                  f"| {cell(s['seed_errors'])} | {both('ope_error')} | {both('spearman', '.2f')} "
                  f"| {both('regret@1')} | {both('coverage', '.2f')} | {both('width', '.2f')} "
                  f"| {w['trajectory']['error_correlation']:.2f} "
                  f"| {'-' if not s.get('behaviour') else format(s['behaviour']['coverage'], '.2f')} |")
    for run, scored in runs.items():
        for kind, s in scored.items():
            print(f"\n{label(run)} {kind}, `mean`: each target's truth against the ensemble's value and 90% interval\n")
            print("| target | true value | ensemble value | interval | inside |")
            print("|---|---|---|---|---|")
            for name, true in sorted(s["truth"].items(), key=lambda kv: kv[1]):
                value, low, high = s["ways"]["mean"]["intervals"][name]
                print(f"| {name} | {true:.0f} | {value:.0f} | [{low:.0f}, {high:.0f}] | {'yes' if low <= true <= high else 'no'} |")


def plot(runs: dict[str, dict], path: Path) -> None:
    """Per run and method: the seeds' own errors (dots) beside the joined ensemble's, each way."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [(run, kind) for run, scored in runs.items() for kind in scored]
    fig, axes = plt.subplots(1, 2, figsize=(13, 5), sharex=True)
    x = np.arange(len(groups))
    for (run, kind), xi in zip(groups, x):
        s = runs[run][kind]
        axes[0].scatter([xi - 0.2] * len(s["seed_errors"]), s["seed_errors"], color="k", s=12,
                        label="one seed's model" if xi == 0 else None)
        for j, way in enumerate(WAYS):
            axes[0].bar(xi + 0.2 * j, s["ways"][way]["ope_error"], 0.2, color=f"C{j}",
                        label=f"ensemble of the seeds, {way}" if xi == 0 else None)
            axes[1].bar(xi + 0.2 * j - 0.1, s["ways"][way]["coverage"], 0.2, color=f"C{j}")
    axes[1].axhline(0.9, color="grey", ls="--", lw=1, label="nominal 90%")
    labels = [f"{label(run)} ({kind})" for run, kind in groups]
    for ax in axes:
        ax.set_xticks(x, labels, fontsize=8, rotation=30, ha="right")
    axes[0].set(ylabel="normalised abs. error", title="OPE error")
    axes[1].set(ylabel="share of targets inside", title="coverage of the 90% total interval", ylim=(0, 1.05))
    axes[0].legend(fontsize=8)
    axes[1].legend(fontsize=8)
    save_figure(fig, path)


def main():
    parser = runs_parser(__doc__, "finished single-model benchmark --out folders (DIR,DIR2: one setting's "
                                  "seeds run into several folders, joined into one ensemble)")
    parser.add_argument("--plot", type=Path, help="write the figure here")
    parser.add_argument("--behaviour-snapshots", type=Path, default=None, metavar="DIR",
                        help="a SAC replay run's actor snapshots: adds the held-out behaviour episodes' coverage")
    args = parser.parse_args()
    torch.set_num_threads(1)
    runs = {}
    for run, folder in zip(args.runs, data_folders(parser, args.runs, args.data)):
        saved = saved_scores(run)
        runs[run] = json.loads(saved.read_text()) if saved.is_file() else None
        if runs[run] is None or (args.behaviour_snapshots and _shares_holdout(folders(run)[0])
                                 and any(s.get("behaviour") is None for s in runs[run].values())):
            runs[run] = score_run(run, TrajectoryDataset.load(folder), args.behaviour_snapshots)
            saved.write_text(json.dumps(runs[run], indent=1))
    report(runs)
    if args.plot:
        plot(runs, args.plot)


if __name__ == "__main__":
    main()
