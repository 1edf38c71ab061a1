"""Which validation measure, computed from data alone, predicts a model's OPE error?

    PYTHONPATH=. python benchmarks/validation_measures.py /tmp/cal/hopper /tmp/cal/halfcheetah

Reads finished benchmark runs (``torchrl-pcm benchmark ... --out DIR``; ensemble runs give one
point per member and seed, single-model runs one per seed). For every saved model it recomputes,
on the holdout episodes its training held out (the run's split: its seed and ``holdout_split``),
the one-step dynamics MSE that early stopping uses today, the open-loop replay errors of
:func:`torchrl_pcm.training.validation.replay_errors` (each whole episode from its start) and the
k-step open-loop MSE (``PCMLoss(rollout_steps=k)``'s chains from every 5th step, the encoder
reading the real history; ``--horizons``), with ``--behaviour-snapshots`` the behaviour value
error (closed loop: each held-out episode's own behaviour policy, saved by
``collect_sac_run(snapshot_dir=)``, rolled out in the model as OPE rolls out a target, against
that episode's real discounted return; normalised as OPE's error), and correlates each with the
model's normalised absolute OPE error on the run's targets (Spearman over all points, and the
mean of the per-seed Spearman). Prints a markdown table, and a second one: the OPE error of the model each
measure would choose among each run's seeds. The true values are read only to score the
measures, never to choose anything.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from scipy import stats
from torchrl.envs.utils import ExplorationType

from benchmarks._tables import run_training_config
from torchrl_pcm.data import TrajectoryDataset
from torchrl_pcm.data.sac_run import sac_actor
from torchrl_pcm.metrics import absolute_error
from torchrl_pcm.objectives import PCMLoss
from torchrl_pcm.training import WorldModelTrainer
from torchrl_pcm.training.validation import behaviour_value_errors, replay_errors
from torchrl_pcm.world_model import PolicyConditionedWorldModel

MEASURES = ("one-step MSE", "replay return error", "replay MSE")  # and each "k-step MSE"


def snapshot_policies(holdout, snapshots: Path) -> tuple[list[int], list]:
    """The held-out episodes of a SAC replay dataset that a learning actor collected (the run's
    uniform episodes left out), and each one's actor snapshot (``collect_sac_run(snapshot_dir=)``)."""
    info = holdout.info
    settings = info.extra["settings"]
    if settings["frames_per_batch"] != info.max_steps or holdout.data["next", "terminated"].any():
        raise ValueError("behaviour snapshots are per collector batch; they are per episode only when "
                         "frames_per_batch == max_steps and no episode terminates")
    starts = [info.extra["start_step"][k] for k in holdout.episode_policy_ids.tolist()]
    keep = [i for i, s in enumerate(starts) if s >= settings["random_steps"]]
    policies = []
    for i in keep:
        policies.append(sac_actor(info.env_id, settings["hidden"]))
        batch = starts[i] // settings["frames_per_batch"]
        policies[-1].load_state_dict(torch.load(snapshots / f"batch_{batch:04d}.pt", weights_only=True))
    return keep, policies


def behaviour_errors(model, holdout, snapshots: Path, gamma: float) -> torch.Tensor:
    """:func:`behaviour_value_errors` on the held-out episodes of a SAC replay dataset, each
    with the snapshot that collected it (sampling, as it did)."""
    keep, policies = snapshot_policies(holdout, snapshots)
    return behaviour_value_errors(model, holdout.episodes(keep), policies, gamma,
                                  exploration_type=ExplorationType.RANDOM)


def points(run: Path, kind: str, data: Path | None = None, horizons=(), snapshots: Path | None = None) -> list[dict]:
    results = json.loads((run / "results.json").read_text())
    names = list(results["true_values"])
    truth = [results["true_values"][n]["value"] for n in names]
    dataset = TrajectoryDataset.load(data or run / "data")
    out = []
    for seed, by_name in results["estimate_details"][kind].items():
        model = PolicyConditionedWorldModel.load(run / f"seed{seed}" / f"{kind.lower()}.pt").eval()
        trainer = WorldModelTrainer(model, dataset, run_training_config(results, seed))  # the run's own holdout split
        one_step = trainer.member_holdout_errors()
        replay = replay_errors(model, trainer.holdout_data)
        episodes = trainer.holdout_data
        episodes = episodes if model.ensemble_size == 1 else episodes.expand(model.ensemble_size, *episodes.shape)
        behaviour = None
        if snapshots is not None:
            behaviour = behaviour_errors(model, trainer.holdout_set, snapshots, results["config"]["gamma"])
        with torch.no_grad():
            chains = {k: PCMLoss(model, rollout_steps=k, rollout_stride=5)(episodes)["member_rollout_mse"]
                      for k in horizons}
        members = ([by_name[n]["member_values"] for n in names] if by_name[names[0]].get("member_values")
                   else [[by_name[n]["value"]] for n in names])
        values = np.array(members)  # [targets, K]
        for k in range(values.shape[1]):
            out.append({"seed": int(seed), "member": k, "ope_error": absolute_error(truth, values[:, k]),
                        "one-step MSE": float(one_step[k]), "replay return error": float(replay["replay_return_error"][k]),
                        "replay MSE": float(replay["replay_mse"][k]),
                        **{f"{h}-step MSE": float(chain[k]) for h, chain in chains.items()},
                        **({} if behaviour is None else {"behaviour value error": float(behaviour[k])})})
    return out


def spearman(x, y) -> float:
    return float(stats.spearmanr(x, y).statistic) if len(set(x)) > 1 and len(set(y)) > 1 else math.nan


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--data", type=Path, default=None,
                        help="the runs' dataset, for runs made with --reuse (default: RUN/data)")
    parser.add_argument("--pool", action="store_true",
                        help="also a row per method, and one for all methods, over every run's points "
                             "(runs of other settings on the same data and targets); its per-seed "
                             "Spearman groups the runs' models by training seed (the same holdout episodes)")
    parser.add_argument("--methods", nargs="+", default=["PCM", "PAM"])
    parser.add_argument("--horizons", type=int, nargs="*", default=[5, 20],
                        help="the k of each k-step open-loop MSE")
    parser.add_argument("--behaviour-snapshots", type=Path, default=None, metavar="DIR",
                        help="the SAC run's actor snapshots (collect_sac_run(snapshot_dir=)): adds the "
                             "behaviour value error")
    parser.add_argument("--reuse", action="store_true",
                        help="read each run's saved RUN/validation_<method>.json when it has every measure")
    parser.add_argument("--plot", type=Path, default=None,
                        help="write each measure against the OPE error over every run's points here")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    measures = [*MEASURES, *(f"{h}-step MSE" for h in args.horizons),
                *(["behaviour value error"] if args.behaviour_snapshots else [])]
    print("| run | method | points | " + " | ".join(f"Spearman: {m} (per seed)" for m in measures) + " |")
    print("|---|---|---|" + "---|" * len(measures))
    pooled = {kind: [] for kind in args.methods}
    run_means = []  # one point per (run, method): the means over its models
    run_points = []  # each (run, method)'s points
    for run in args.runs:
        for kind in args.methods:
            if not list(run.glob(f"seed*/{kind.lower()}.pt")):
                continue  # the run did not train this method
            saved = run / f"validation_{kind.lower()}.json"
            pts = json.loads(saved.read_text()) if args.reuse and saved.is_file() else []
            if not pts or any(m not in pts[0] for m in measures):
                pts = points(run, kind, args.data, args.horizons, args.behaviour_snapshots)
                saved.write_text(json.dumps(pts, indent=1))
            print(row(run.name, kind, pts, measures), flush=True)
            pooled[kind] += pts
            run_points.append(pts)
            run_means.append({m: float(np.mean([p[m] for p in pts])) for m in ["ope_error", *measures]})
    if args.pool:
        pooled["all"] = [p for kind in args.methods for p in pooled[kind]]
        for kind, pts in pooled.items():
            if pts:
                print(row("all runs", kind, pts, measures), flush=True)
        # one point per run (a seed of its own, so no per-seed column)
        print(row("run means", "all", [{**p, "seed": i} for i, p in enumerate(run_means)], measures))
    print()
    print(picks_table(run_points, measures))
    if args.plot:
        plot(pooled, measures, args.plot)


def picks_table(run_points: list[list[dict]], measures: list[str]) -> str:
    """Each measure used to choose one model per run: the OPE error of the run's model with the
    lowest value, averaged over the runs with several models, beside the run's mean (a model
    chosen at random) and its lowest (an oracle)."""
    runs = [pts for pts in run_points if len(pts) > 1]
    if not runs:
        return "(no run has several models to choose from)"
    mean = np.mean([np.mean([p["ope_error"] for p in pts]) for pts in runs])
    best = np.mean([min(p["ope_error"] for p in pts) for pts in runs])
    picked = [np.mean([min(pts, key=lambda p: p[m])["ope_error"] for pts in runs]) for m in measures]
    return ("| runs | OPE error: any model (mean) | the best (oracle) | " + " | ".join(f"picked by {m}" for m in measures)
            + " |\n|---|---|---|" + "---|" * len(measures) + f"\n| {len(runs)} | {mean:.3f} | {best:.3f} | "
            + " | ".join(f"{v:.3f}" for v in picked) + " |")


def plot(pooled: dict[str, list[dict]], measures: list[str], path: Path) -> None:
    """One panel per measure: each model's measure against its OPE error, a colour per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, len(measures), figsize=(3.2 * len(measures), 3.2), sharey=True, squeeze=False)
    for ax, m in zip(axes[0], measures):
        for kind, pts in pooled.items():
            if kind != "all" and pts:
                ax.scatter([p[m] for p in pts], [p["ope_error"] for p in pts], s=14, label=kind)
        every = [p for kind, pts in pooled.items() if kind != "all" for p in pts]
        rho = spearman([p[m] for p in every], [p["ope_error"] for p in every])
        ax.set(xlabel=m, title=f"Spearman {rho:+.2f}")
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # the decades only: no overlapping labels
    axes[0][0].set_ylabel("OPE normalised absolute error")
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"plot: {path}")


def row(name: str, kind: str, pts: list[dict], measures: list[str]) -> str:
    """One table row: each measure's Spearman with the OPE error over ``pts`` (and per seed)."""
    err = [p["ope_error"] for p in pts]
    cells = []
    for m in measures:
        cell = f"{spearman([p[m] for p in pts], err):+.2f}"
        if len(pts) > len({p["seed"] for p in pts}):  # several points per seed
            by_seed = [spearman([p[m] for p in pts if p["seed"] == s], [p["ope_error"] for p in pts if p["seed"] == s])
                       for s in sorted({p["seed"] for p in pts})]
            cell += f" ({np.nanmean(by_seed):+.2f})"
        cells.append(cell)
    return f"| {name} | {kind} | {len(pts)} | " + " | ".join(cells) + " |"


if __name__ == "__main__":
    main()
