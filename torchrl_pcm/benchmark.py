"""The benchmark runner: OPE accuracy of PCM, PAM and FQE on held-out target policies.

One job, behind both ``torchrl-pcm benchmark --preset NAME`` and ``torchrl-pcm quickstart``
(the ``quickstart`` preset): collect a dataset from *behaviour* policies (policy specs in
:func:`torchrl_pcm.policies.make_policy` syntax, perturbations included), train PCM and PAM with
the same budget, fit FQE (d3rlpy, optional) per target, estimate each held-out *target*
policy's value, measure the targets' true values in the simulator, and report the DOPE metrics
(normalised absolute error, Spearman rank correlation, regret@1). Writes ``results.json``,
``table.md`` and ``estimates.png`` to ``out_dir``.

The dataset is collected once (``data_seed``); each seed in ``seeds`` retrains every model
(initialisation, batches, dropout) and reseeds the OPE rollouts. The true values are measured
after every estimate, so nothing looks at them before the metrics.

The settings (:class:`~torchrl_pcm.benchmark_config.BenchmarkConfig`), the presets
(:func:`~torchrl_pcm.benchmark_presets.preset`, ``PRESETS``) and the spec helpers
(``resolve_spec``, ``make_policies``) are documented in :mod:`torchrl_pcm.benchmark_config` and
:mod:`torchrl_pcm.benchmark_presets` and importable from here too.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from torchrl_pcm.baselines.fqe import FQESettings, fqe_evaluate, select_fqe_settings
from torchrl_pcm.benchmark_config import METHODS as METHODS
from torchrl_pcm.benchmark_config import METRICS, BenchmarkConfig
from torchrl_pcm.benchmark_presets import CPU_MODEL as CPU_MODEL
from torchrl_pcm.benchmark_presets import PRESETS as PRESETS
from torchrl_pcm.benchmark_presets import make_policies as make_policies
from torchrl_pcm.benchmark_presets import preset as preset
from torchrl_pcm.benchmark_presets import resolve_spec as resolve_spec
from torchrl_pcm.benchmark_store import load_or_collect, load_or_measure_truth
from torchrl_pcm.data import TrajectoryDataset
from torchrl_pcm.data.replay_run import is_replay_spec
from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.evaluation.returns import behaviour_values as behaviour_values
from torchrl_pcm.evaluation.support import StateSupport
from torchrl_pcm.metrics import calibration, summarize
from torchrl_pcm.reporting import write_json

__all__ = ["behaviour_values", "run_benchmark"]


# ---------------------------------------------------------------------------- helpers
def _train(c: BenchmarkConfig, dataset: TrajectoryDataset, kind: str, seed: int, out: Path):
    from torchrl_pcm.training import WorldModelTrainer, build_model

    torch.manual_seed(seed)
    model = build_model(dataset, policy_conditioned=kind == "PCM", **{"ensemble_size": c.ensemble_size, **c.model})
    config = c.training_config(kind, seed)
    run_dir = out / f"seed{seed}" / kind.lower() if c.training_logs else None
    trainer = WorldModelTrainer(model, dataset, config, out_dir=run_dir)
    model = trainer.fit()
    model.save(out / f"seed{seed}" / f"{kind.lower()}.pt")
    return model, trainer


def _policy_yardsticks(support: StateSupport, dataset) -> dict[str, float] | None:
    """Each of (up to 8) behaviour policies' states' distance to the others', by name (None for one policy)."""
    if support.policy_count < 2:
        return None
    names = dataset.policy_names
    return {names[p] if p < len(names) else str(p): d for p, d in support.heldout_policy_distances().items()}


def _estimate(c: BenchmarkConfig, model, targets: dict, seed: int, dataset, support) -> dict[str, ValueEstimate]:
    """The one OPE call of the runner (each estimate with its imagined states' distance to the data)."""
    from torchrl_pcm.evaluation import evaluate

    return evaluate(model, targets, num_rollouts=c.num_rollouts, max_steps=c.eval_steps, gamma=c.gamma,
                    seed=seed, initial_observations=dataset, env_id=c.env_id, progress=c.progress,
                    confidence=c.confidence, member_sampling=c.member_sampling, support=support)


def _fqe(c: BenchmarkConfig, dataset, targets: dict, behaviour: dict, seed: int) -> tuple[dict, dict]:
    """FQE's estimates of the targets, and what the fit used (with its settings' selection)."""
    def settings(lr, interval):
        return FQESettings(n_steps=c.fqe_steps, batch_size=c.fqe_batch_size, learning_rate=lr,
                           target_update_interval=interval, hidden_units=c.fqe_hidden, seed=seed)

    grid = [settings(*g) for g in c.fqe_grid] or [settings(c.fqe_lr, c.fqe_target_update_interval)]
    chosen, info = grid[0], {"steps": c.fqe_steps}
    if len(grid) > 1:
        chosen, info["selection"] = select_fqe_settings(dataset, behaviour, grid, c.gamma, progress=c.progress)
    info.update(learning_rate=chosen.learning_rate, target_update_interval=chosen.target_update_interval)
    return fqe_evaluate(dataset, targets, gamma=c.gamma, settings=chosen, progress=False), info


def _seed_mean_estimate(name: str, values: list[float], gamma: float) -> ValueEstimate:
    n = len(values)
    return ValueEstimate.from_returns(name, values, [math.nan] * n, [0] * n, gamma)


def _summary(c: BenchmarkConfig, metrics: dict, estimates: dict, true_v: list[float], names: list[str]) -> dict:
    summary = {}
    for kind in c.methods:
        summary[kind] = {}
        for key in METRICS:
            vals = [metrics[kind][s][key] for s in c.seeds]
            boots = [metrics[kind][s][f"{key}_std"] for s in c.seeds]
            summary[kind][key] = {
                "mean": float(np.nanmean(vals)),
                "seed_std": float(np.nanstd(vals, ddof=1)) if len(vals) > 1 else math.nan,
                "bootstrap_std": float(np.nanmean(boots)),
                "per_seed": vals,
            }
        mean_est = [float(np.mean([estimates[kind][s][n].value for s in c.seeds])) for n in names]
        summary[kind]["seed_mean_estimates"] = summarize(true_v, mean_est, seed=0)
        if kind != "FQE":
            summary[kind]["calibration"] = calibration(true_v, [[estimates[kind][s][n] for n in names]
                                                                for s in c.seeds])
    return summary


# ---------------------------------------------------------------------------- the job
def run_benchmark(c: BenchmarkConfig, log: Callable[[str], None] | None = None) -> dict:
    """Run the benchmark; returns the results dict (also ``out_dir/results.json``).

    Args:
        c: the configuration (e.g. from :func:`preset`).
        log: called with each progress line (default: print with the elapsed time).

    Examples:
        >>> res = run_benchmark(preset("hopper-builtin", seeds=(0,), max_updates=50))  # doctest: +SKIP
        >>> res["summary"]["PCM"]["absolute_error"]["mean"]  # doctest: +SKIP
    """
    from torchrl_pcm.reporting import benchmark_table, plot_estimates

    out = Path(c.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t_all, cpu_all = time.perf_counter(), time.process_time()
    log = log or (lambda msg: print(f"[{time.perf_counter() - t_all:7.1f}s] {msg}", flush=True))

    if "FQE" in c.methods:
        try:
            from torchrl_pcm.baselines.fqe import require_d3rlpy

            require_d3rlpy()
        except ImportError as err:
            raise ImportError(f"{err}; or leave FQE out: methods=('PCM', 'PAM') / --methods PCM PAM") from err
    behaviour = make_policies([s for s in c.behaviour if not is_replay_spec(s)], c.env_id, c.policy_dir)
    targets = make_policies(c.targets, c.env_id, c.policy_dir)
    overlap = set(behaviour) & set(targets)
    if overlap:
        raise ValueError(f"target policies must be held out of the data; both sets contain {sorted(overlap)}")

    t = time.perf_counter()
    dataset = load_or_collect(c, out, behaviour, log)
    timings["collect"] = time.perf_counter() - t
    log(f"dataset: {dataset.num_episodes} episodes, {len(dataset)} transitions")
    names = list(targets)
    support = StateSupport.from_dataset(dataset)

    estimates: dict[str, dict[int, dict[str, ValueEstimate]]] = {m: {} for m in c.methods}
    train_info: dict[str, dict[int, dict]] = {m: {} for m in c.methods}
    for seed in c.seeds:
        for kind in ("PCM", "PAM"):
            if kind not in c.methods:
                continue
            t, cpu = time.perf_counter(), time.process_time()
            model, trainer = _train(c, dataset, kind, seed, out)
            # CPU time as well as wall: on a shared machine wall time counts the waits for a core,
            # so equal-CPU comparisons read train_cpu_s
            t_train, cpu_train = time.perf_counter() - t, time.process_time() - cpu
            t = time.perf_counter()
            estimates[kind][seed] = _estimate(c, model, targets, seed, dataset, support)
            t_eval = time.perf_counter() - t
            train_info[kind][seed] = {"updates": trainer.updates, "holdout_mse": trainer.best_score,
                                      "train_s": t_train, "train_cpu_s": cpu_train,
                                      "evaluate_s": t_eval,
                                      "nonfinite_rollouts": sum(e.num_nonfinite for e in estimates[kind][seed].values())}
            log(f"seed {seed} {kind}: {trainer.updates} updates in {t_train:.0f} s, holdout MSE "
                f"{trainer.best_score:.4f}, OPE {t_eval:.0f} s")
        if "FQE" in c.methods:
            t, cpu = time.perf_counter(), time.process_time()
            estimates["FQE"][seed], info = _fqe(c, dataset, targets, behaviour, seed)
            # all its fits, those that chose its settings included
            train_info["FQE"][seed] = dict(info, train_s=time.perf_counter() - t, train_cpu_s=time.process_time() - cpu)
            log(f"seed {seed} FQE: lr {info['learning_rate']:g}, target update interval "
                f"{info['target_update_interval']}, fits in {time.perf_counter() - t:.0f} s")

    # measured after every estimate: no method sees them, nor the policies' random streams they use
    t = time.perf_counter()
    truth = load_or_measure_truth(c, out, targets, log)
    timings["true_values"] = time.perf_counter() - t
    true_v = [truth[n].value for n in names]
    spread = float(np.std(true_v))
    log(f"true values: spread (std over targets) {spread:.1f}, largest stderr "
        f"{max(truth[n].stderr for n in names):.1f}")
    metrics = {kind: {s: summarize(true_v, [estimates[kind][s][n].value for n in names], seed=s)
                      for s in c.seeds} for kind in c.methods}
    for kind in c.methods:
        for s, m in metrics[kind].items():
            log(f"seed {s} {kind}: abs error {m['absolute_error']:.3f}, Spearman "
                f"{m['rank_correlation']:.3f}, regret@1 {m['regret@1']:.3f}")

    if len(c.seeds) == 1:
        plotted, title = {k: estimates[k][c.seeds[0]] for k in c.methods}, f"{c.env_id}: held-out targets"
    else:
        plotted = {k: {n: _seed_mean_estimate(n, [estimates[k][s][n].value for s in c.seeds], c.gamma)
                       for n in names} for k in c.methods}
        title = f"{c.env_id}: held-out targets (mean over {len(c.seeds)} seeds)"
    plot = plot_estimates({n: truth[n].value for n in names}, plotted, out / "estimates.png", title=title)
    if c.ensemble_size > 1:  # each estimate with its total interval (model error + rollouts)
        s = c.seeds[0]
        plot_estimates({n: truth[n].value for n in names}, {k: estimates[k][s] for k in c.methods if k != "FQE"},
                       out / "intervals.png",
                       title=f"{c.env_id}: {100 * c.confidence:g}% total intervals, ensembles of "
                             f"{c.ensemble_size} (seed {s})")
    timings["total_wall_s"] = time.perf_counter() - t_all
    timings["total_cpu_s"] = time.process_time() - cpu_all
    results = {
        "config": dataclasses.asdict(c),
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "python": sys.version.split()[0], "torch": torch.__version__},
        "dataset": {"episodes": dataset.num_episodes, "transitions": len(dataset),
                    "behaviour_values_in_data": behaviour_values(dataset, c.gamma),
                    # the yardsticks of the estimates' support_distance
                    "heldout_support_distance": support.heldout_distance() if dataset.num_episodes > 1 else None,
                    "heldout_policy_support_distances": _policy_yardsticks(support, dataset)},
        "true_values": {n: truth[n].to_dict() for n in names},
        "true_value_spread": spread,
        "estimates": {k: {s: {n: e.value for n, e in est.items()} for s, est in by_seed.items()}
                      for k, by_seed in estimates.items()},
        "estimate_details": {k: {s: {n: e.to_dict() for n, e in est.items()} for s, est in by_seed.items()}
                             for k, by_seed in estimates.items()},
        "metrics": metrics,
        "summary": _summary(c, metrics, estimates, true_v, names),
        "training": train_info,
        "timings_s": timings,
    }
    write_json(out / "results.json", results)
    table = benchmark_table(results)
    (out / "table.md").write_text(table + "\n")
    print("\n" + table + f"\n\nplot: {plot}\nresults: {out / 'results.json'}", flush=True)
    return results
