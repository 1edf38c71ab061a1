"""How should an ensemble step in imagination: one member per rollout, a random member per step, or
the members' mean?

    PYTHONPATH=. python benchmarks/ensemble_propagation.py /tmp/ens/hopper-pcm /tmp/ens/hopper-pam --data /tmp/cal/hopper/data --plot p.png

Reads finished ensemble runs (``torchrl-pcm benchmark ... --ensemble-size K --out DIR``) and
rolls every saved ensemble out once per ``member_sampling`` of :class:`~torchrl_pcm.envs.PCMEnv`:
``trajectory`` (each rollout follows one member, the estimate is the members' mean value),
``step`` (a random member each step) and ``mean`` (the members' mean prediction each step,
PETS's "expectation"; evaluate's default). Every way's interval comes from the trajectory
way's rollouts, and its coverage of the true values is reported. For each it prints what data alone can see, the open-loop
replay of the run's own holdout episodes (:func:`~torchrl_pcm.training.validation.replay_errors`:
the ensemble's return error and the replayed states' error), beside the OPE error on the run's
targets, their imagined episode lengths against the real ones, and the OPE error of the way each
seed's holdout replay picks. The true values only score; nothing is chosen on them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from benchmarks._tables import cell, data_folders, runs_parser, save_figure
from torchrl_pcm.benchmark import make_policies
from torchrl_pcm.data import TrajectoryDataset
from torchrl_pcm.data.replay_run import is_replay_spec
from torchrl_pcm.evaluation import behaviour_values, evaluate
from torchrl_pcm.metrics import absolute_error, calibration, rank_correlation, regret_at_k
from torchrl_pcm.training import TrainingConfig, WorldModelTrainer
from torchrl_pcm.training.validation import replay_errors
from torchrl_pcm.world_model import PolicyConditionedWorldModel

WAYS = ("trajectory", "step", "mean")


def estimates_per_way(model, policies, ways=WAYS, **kwargs) -> dict:
    """``{way: {name: ValueEstimate}}`` for ``trajectory`` and the other ``ways``. Every way's
    interval comes from the trajectory way's own rollouts (as ``evaluate(member_intervals=True)``
    gives it), which are run once."""
    each = evaluate(model, policies, member_sampling="trajectory", **kwargs)
    out = {"trajectory": each}
    for way in (w for w in ways if w != "trajectory"):
        est = evaluate(model, policies, member_sampling=way, member_intervals=False, **kwargs)
        out[way] = {n: e.with_member_spread(each[n]) for n, e in est.items()}
    return out


def add_coverage(run: Path, dataset: TrajectoryDataset, scored: dict) -> None:
    """Adds each way's interval coverage to a record scored before coverage was measured."""
    results = json.loads((run / "results.json").read_text())
    c, names = results["config"], scored["targets"]
    truth = [results["true_values"][n]["value"] for n in names]
    targets = make_policies(names, c["env_id"], c["policy_dir"])
    for kind in methods(scored):
        for way in WAYS:
            scored[kind]["ways"][way]["coverage"] = []
        for seed in results["estimate_details"][kind]:
            model = PolicyConditionedWorldModel.load(run / f"seed{seed}" / f"{kind.lower()}.pt").eval()
            for way, est in estimates_per_way(model, targets, **_ope_kwargs(c, seed, dataset)).items():
                scored[kind]["ways"][way]["coverage"].append(calibration(truth, [[est[n] for n in names]])["coverage"])


def _ope_kwargs(c: dict, seed, dataset) -> dict:
    return dict(num_rollouts=c["num_rollouts"], max_steps=c["eval_max_steps"] or c["max_steps"], gamma=c["gamma"],
                seed=int(seed), initial_observations=dataset, env_id=c["env_id"], confidence=c["confidence"],
                progress=False)


def score_run(run: Path, dataset: TrajectoryDataset) -> dict:
    """One benchmark run's saved ensembles, scored each way: ``{"targets", "true_lengths",
    method: {"train_s", "updates", "ways": {way: {measure: [per seed]}}}}``."""
    results = json.loads((run / "results.json").read_text())
    c = results["config"]
    names = list(results["true_values"])
    truth = [results["true_values"][n]["value"] for n in names]
    true_len = [results["true_values"][n]["mean_length"] for n in names]
    out = {"targets": names, "true_lengths": true_len}
    # built once: evaluate restarts every policy's own generator, so reuse gives the same rollouts
    targets = make_policies(names, c["env_id"], c["policy_dir"])
    behaviour = make_policies([b for b in c["behaviour"] if not is_replay_spec(b)], c["env_id"], c["policy_dir"])
    data_values = behaviour_values(dataset, c["gamma"])
    for kind, by_seed in results["estimate_details"].items():
        if kind == "FQE":
            continue
        training = results["training"][kind]
        out[kind] = {"train_s": [training[seed]["train_s"] for seed in by_seed],
                     "updates": training[next(iter(by_seed))]["updates"],
                     "ways": {way: {"behaviour_error": [], "holdout_return_error": [], "holdout_replay_mse": [],
                                    "ope_error": [], "spearman": [], "regret@1": [], "coverage": [],
                                    "lengths": []} for way in WAYS}}
        rows = out[kind]["ways"]
        for seed in by_seed:
            model = PolicyConditionedWorldModel.load(run / f"seed{seed}" / f"{kind.lower()}.pt").eval()
            if model.ensemble_size < 2:
                raise SystemExit(f"{run}/seed{seed}/{kind.lower()}.pt is a single model; run the benchmark "
                                 "with --ensemble-size K (K >= 2)")
            holdout = WorldModelTrainer(model, dataset, TrainingConfig(seed=int(seed), logger=None,
                                                                       progress=False)).holdout_data
            kwargs = _ope_kwargs(c, seed, dataset)
            estimates = estimates_per_way(model, targets, **kwargs)
            for way in WAYS:
                replay = replay_errors(model, holdout, gamma=c["gamma"], member_sampling=way)
                est = estimates[way]
                # the behaviour policies in closed loop, scored against their own returns in the data
                behaving = evaluate(model, behaviour, member_sampling=way, member_intervals=False, **kwargs)
                values = [est[n].value for n in names]
                r = rows[way]
                r["behaviour_error"].append(absolute_error([data_values[n] for n in behaviour],
                                                           [behaving[n].value for n in behaviour]))
                r["holdout_return_error"].append(float(replay["ensemble_return_error"]))
                r["holdout_replay_mse"].append(float(replay["replay_mse"].mean()))
                r["ope_error"].append(absolute_error(truth, values))
                r["spearman"].append(rank_correlation(truth, values))
                r["regret@1"].append(regret_at_k(truth, values, 1))
                r["coverage"].append(calibration(truth, [[est[n] for n in names]])["coverage"])
                r["lengths"].append([est[n].mean_length for n in names])
                print(f"{run.name} {kind} seed {seed} {way}: holdout return error "
                      f"{r['holdout_return_error'][-1]:.4f}, OPE error {r['ope_error'][-1]:.3f}", flush=True)
    return out


def methods(scored: dict) -> list[str]:
    return [k for k in scored if k not in ("targets", "true_lengths")]


def report(run: Path, scored: dict) -> None:
    names, true_len = scored["targets"], np.array(scored["true_lengths"])
    for kind in methods(scored):
        rows, train_s = scored[kind]["ways"], scored[kind]["train_s"]
        print(f"\n{run}, {kind}, {len(train_s)} seeds, {scored[kind]['updates']} updates, training "
              f"{cell(train_s, '.0f')} s per ensemble\n")
        print("| member sampling | behaviour policies' abs. error | holdout replay: ensemble return error "
              "| holdout replay MSE | OPE abs. error | Spearman | regret@1 | coverage | mean abs(imagined/real length - 1) |")
        print("|---|---|---|---|---|---|---|---|---|")
        for way, r in rows.items():
            ratio = [float(np.mean(np.abs(np.array(x) / true_len - 1))) for x in r["lengths"]]
            print(f"| {way} | {cell(r['behaviour_error'])} | {cell(r['holdout_return_error'], '.4f')} "
                  f"| {cell(r['holdout_replay_mse'], '.4f')} "
                  f"| {cell(r['ope_error'])} | {cell(r['spearman'], '.2f')} | {cell(r['regret@1'])} "
                  f"| {cell(r['coverage'], '.2f')} | {cell(ratio, '.2f')} |")
        # per seed, the way each data-only score prefers
        for score in ("behaviour_error", "holdout_return_error"):
            picked = [min(WAYS, key=lambda w: rows[w][score][i]) for i in range(len(rows["mean"]["ope_error"]))]
            errors = [rows[w]["ope_error"][i] for i, w in enumerate(picked)]
            print(f"\npicked by {score} per seed: {', '.join(picked)} -> OPE abs. error {cell(errors)}")
        print("\n| target | real length | " + " | ".join(WAYS) + " |")
        print("|---|---|" + "---|" * len(WAYS))
        for i, name in enumerate(names):
            means = [np.mean([x[i] for x in rows[w]["lengths"]]) for w in WAYS]
            print(f"| {name} | {true_len[i]:.0f} | " + " | ".join(f"{x:.0f}" for x in means) + " |")


def summary(runs: dict[Path, dict]) -> None:
    """One row per run and method: every way's behaviour-policy and target errors side by side."""
    ways = " / ".join(WAYS)
    print(f"\n| run | method | updates | training s | behaviour policies' error ({ways}) | OPE abs. error ({ways}) "
          f"| Spearman ({ways}) | coverage ({ways}) | way the behaviour error picks per seed: its OPE error |")
    print("|---|---|---|---|---|---|---|---|---|")
    for run, scored in runs.items():
        for kind in methods(scored):
            rows = scored[kind]["ways"]

            def each(measure, fmt=".3f", _rows=rows):
                return " / ".join(cell(_rows[w][measure], fmt) for w in WAYS)

            picked = [min(WAYS, key=lambda w: rows[w]["behaviour_error"][i]) for i in range(len(rows["mean"]["ope_error"]))]
            print(f"| {run.name} | {kind} | {scored[kind]['updates']} | {cell(scored[kind]['train_s'], '.0f')} "
                  f"| {each('behaviour_error')} | {each('ope_error')} | {each('spearman', '.2f')} "
                  f"| {each('coverage', '.2f')} "
                  f"| {cell([rows[w]['ope_error'][i] for i, w in enumerate(picked)])} |")


def plot(runs: dict[Path, dict], path: Path) -> None:
    """Per run and method, each way's OPE error beside the behaviour policies' error (data alone)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [(run, kind) for run, scored in runs.items() for kind in methods(scored)]
    fig, axes = plt.subplots(1, 2, figsize=(14, 5.2), sharey=True)
    x = np.arange(len(groups))
    width = 0.8 / len(WAYS)
    for ax, measure, title in ((axes[0], "ope_error", "targets: OPE error (only scores)"),
                               (axes[1], "behaviour_error", "behaviour policies: error (data alone)")):
        for j, way in enumerate(WAYS):
            ys = [runs[run][kind]["ways"][way][measure] for run, kind in groups]
            pos = x + (j - (len(WAYS) - 1) / 2) * width
            ax.bar(pos, [np.mean(y) for y in ys], width, color=f"C{j}", label=way, alpha=0.8)
            for p, y in zip(pos, ys):
                ax.scatter([p] * len(y), y, color="k", s=8, zorder=3)
        ax.set_xticks(x, [f"{run.name} ({kind}, {runs[run][kind]['updates']} upd)" for run, kind in groups],
                      fontsize=8, rotation=30, ha="right")
        ax.set(title=title, ylabel="normalised abs. error")
    axes[0].legend(title="member_sampling", fontsize=8)
    save_figure(fig, path)


def main():
    parser = runs_parser(__doc__, "finished ensemble benchmark --out folders")
    parser.add_argument("--plot", type=Path, help="write the figure here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    runs = {}
    for run, folder in zip(args.runs, data_folders(parser, args.runs, args.data)):
        saved = run / "propagation.json"  # a scored run is read back, not rolled out again
        if saved.is_file():
            runs[run] = json.loads(saved.read_text())
            if "coverage" not in runs[run][methods(runs[run])[0]]["ways"]["mean"]:  # scored before coverage
                add_coverage(run, TrajectoryDataset.load(folder), runs[run])
                saved.write_text(json.dumps(runs[run], indent=1))
        else:
            runs[run] = score_run(run, TrajectoryDataset.load(folder))
            saved.write_text(json.dumps(runs[run], indent=1))
        report(run, runs[run])
    summary(runs)
    if args.plot:
        plot(runs, args.plot)


if __name__ == "__main__":
    main()
