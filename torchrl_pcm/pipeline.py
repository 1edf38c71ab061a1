"""The end-to-end offline evaluation job behind ``torchrl-pcm quickstart``.

Collect a multi-policy dataset in the real simulator, train PCM and PAM with the same budget,
estimate held-out target policies' values inside each model, measure their true values in the
simulator, and compare: a table, a JSON file and a plot.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import torch

from torchrl_pcm.data import TrajectoryDataset, collect, true_value
from torchrl_pcm.evaluation import evaluate
from torchrl_pcm.metrics import summarize
from torchrl_pcm.policies import make_policy
from torchrl_pcm.reporting import plot_estimates, write_json
from torchrl_pcm.training import WorldModelTrainer, TrainingConfig, build_model

DEFAULT_BEHAVIOUR = (
    "builtin:hopper_ars_010",
    "builtin:hopper_ars_100+gauss=0.3",
    "builtin:hopper_ars_300",
    "builtin:hopper_ars_160+eps=0.4",
    "random",
)
DEFAULT_TARGETS = (
    "builtin:hopper_ars_040",
    "builtin:hopper_ars_100",
    "builtin:hopper_ars_160",
    "builtin:hopper_ars_300+gauss=0.2",
    "builtin:hopper_ars_010+gauss=0.3",
    "builtin:hopper_ars_100+eps=0.2",
)


@dataclasses.dataclass
class QuickstartConfig:
    """Settings of the quickstart job. The defaults finish in about 10 minutes on 2 CPU cores.

    Args:
        env_id: the task.
        behaviour: policy specs that collect the offline data.
        targets: held-out policy specs whose values are estimated (never in the data).
        episodes_per_policy, max_steps: the offline dataset's size.
        max_updates: training budget, identical for PCM and PAM.
        rollouts, horizon, gamma: OPE settings (paper: 10 rollouts, horizon 1000, gamma 0.995).
        true_value_episodes: real-env episodes per target for the ground truth.
        out_dir: where the data, models, JSON and plot go.
        seed: one seed for everything.
    """

    env_id: str = "Hopper-v5"
    behaviour: tuple[str, ...] = DEFAULT_BEHAVIOUR
    targets: tuple[str, ...] = DEFAULT_TARGETS
    episodes_per_policy: int = 10
    max_steps: int = 1000
    max_updates: int = 3000
    rollouts: int = 10
    horizon: int = 1000
    gamma: float = 0.995
    true_value_episodes: int = 10
    out_dir: str = "quickstart-out"
    seed: int = 0
    progress: bool = True


def run_quickstart(config: QuickstartConfig | None = None) -> dict:
    """Run the whole job and return its results (also written to ``out_dir/results.json``)."""
    c = config or QuickstartConfig()
    out = Path(c.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings = {}

    def stage(name):
        print(f"\n== {name}", flush=True)
        timings[name] = time.perf_counter()

    def done(name):
        timings[name] = time.perf_counter() - timings[name]

    behaviour = dict(make_policy(spec, c.env_id) for spec in c.behaviour)
    targets = dict(make_policy(spec, c.env_id) for spec in c.targets)
    overlap = set(behaviour) & set(targets)
    if overlap:
        raise ValueError(f"target policies must be held out of the data; both sets contain {sorted(overlap)}")

    stage("collect")
    dataset = TrajectoryDataset(collect(c.env_id, behaviour, c.episodes_per_policy, c.max_steps,
                                        seed=c.seed, progress=c.progress))
    dataset.save(out / "data", overwrite=True)
    print(f"{dataset!r}")
    done("collect")

    models = {}
    for kind, conditioned in (("PCM", True), ("PAM", False)):
        stage(f"train {kind}")
        torch.manual_seed(c.seed)
        model = build_model(dataset, policy_conditioned=conditioned)
        trainer = WorldModelTrainer(model, dataset, TrainingConfig(max_updates=c.max_updates, seed=c.seed,
                                                        progress=c.progress),
                          out_dir=out / kind.lower())
        models[kind] = trainer.fit()
        models[kind].save(out / f"{kind.lower()}.pt")
        print(f"{kind}: {trainer.updates} updates, holdout dynamics MSE {trainer.best_score:.4f}")
        done(f"train {kind}")

    estimates = {}
    for kind, model in models.items():
        stage(f"evaluate targets in {kind}")
        estimates[kind] = evaluate(model, targets, num_rollouts=c.rollouts, horizon=c.horizon,
                                   gamma=c.gamma, seed=c.seed, progress=c.progress,
                                   initial_observations=dataset.initial_observations)
        done(f"evaluate targets in {kind}")

    stage("true values in the simulator")
    truth = {name: true_value(c.env_id, policy, c.true_value_episodes, gamma=c.gamma,
                              max_steps=c.horizon, seed=c.seed, name=name)
             for name, policy in targets.items()}
    done("true values in the simulator")

    names = list(targets)
    true_values = [truth[n].value for n in names]
    metrics = {kind: summarize(true_values, [estimates[kind][n].value for n in names], seed=c.seed)
               for kind in models}
    plot = plot_estimates({n: truth[n].value for n in names}, estimates, out / "estimates.png",
                          title=f"{c.env_id}: held-out targets")
    results = {
        "config": dataclasses.asdict(c),
        "true_values": {n: truth[n].to_dict() for n in names},
        "estimates": {kind: {n: r.to_dict() for n, r in est.items()} for kind, est in estimates.items()},
        "metrics": metrics,
        "timings_s": timings,
    }
    write_json(out / "results.json", results)  # strict JSON: an undefined metric is null
    print("\n" + comparison_table(names, truth, estimates, metrics))
    print(f"\nplot: {plot}\nresults: {out / 'results.json'}")
    return results


def comparison_table(names, truth, estimates, metrics) -> str:
    """Markdown: true value and each model's estimate per policy, then each model's metrics."""
    kinds = list(estimates)
    lines = ["| policy | true value | " + " | ".join(f"{k} estimate" for k in kinds) + " |",
             "|---|---|" + "---|" * len(kinds)]
    for n in names:
        cells = " | ".join(f"{estimates[k][n].value:.1f} ± {estimates[k][n].stderr:.1f}" for k in kinds)
        lines.append(f"| {n} | {truth[n].value:.1f} ± {truth[n].stderr:.1f} | {cells} |")
    lines += ["", "| model | absolute error | rank correlation | regret@1 |", "|---|---|---|---|"]
    for k in kinds:
        m = metrics[k]
        lines.append(f"| {k} | {m['absolute_error']:.3f} ± {m['absolute_error_std']:.3f} "
                     f"| {m['rank_correlation']:.3f} ± {m['rank_correlation_std']:.3f} "
                     f"| {m['regret@1']:.3f} ± {m['regret@1_std']:.3f} |")
    return "\n".join(lines)
