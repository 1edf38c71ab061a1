"""OPE accuracy on real policies: PCM vs PAM vs FQE on held-out target policies.

Collects a dataset from a *behaviour* set of policies (policy specs in
:func:`torchrl_pcm.policies.make_policy` syntax, perturbations included), measures the true value
of each held-out *target* policy in the simulator, trains PCM and PAM with the same number of
updates, fits FQE (d3rlpy, optional) per target, and reports the DOPE metrics (normalised
absolute error, Spearman rank correlation, regret@1), each as mean and std over seeds plus the
bootstrap std over policies. Writes ``results.json``, ``table.md`` and ``estimates.png``.

Command line (from the repository root)::

    PYTHONPATH=. python benchmarks/ope_benchmark.py --preset hopper-zoo --out runs/ope-hopper
    PYTHONPATH=. python benchmarks/ope_benchmark.py --env HalfCheetah-v5 \\
        --policy-dir ../shared/zoo/HalfCheetah-v5 --behaviour trpo a2c+gauss=0.3 random \\
        --targets ppo sac+gauss=0.2 --seeds 0 1 2

From Python::

    from benchmarks.ope_benchmark import BenchmarkConfig, run_benchmark, preset
    results = run_benchmark(preset("hopper-builtin", out_dir="runs/ope-hopper-ars"))

A bare SOURCE in a spec (``ppo+gauss=0.3``) is looked up in ``policy_dir`` (``PATH.json``);
``builtin:``, ``random``, ``zero``, paths, ``.pt`` and ``sb3:`` sources work as in
:data:`torchrl_pcm.policies.POLICY_SPEC_HELP`. The dataset is collected once (``data_seed``); each
seed retrains every model (initialisation, batches, dropout) and reseeds the OPE rollouts.
Nothing here looks at the targets' true values before the metrics.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_pcm.data import TrajectoryDataset, collect, true_value
from torchrl_pcm.evaluation import evaluate
from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.metrics import summarize
from torchrl_pcm.policies import make_policy
from torchrl_pcm.policies.spec import parse_policy_spec
from torchrl_pcm.reporting import plot_estimates
from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model

METHODS = ("PCM", "PAM", "FQE")
METRICS = ("absolute_error", "rank_correlation", "regret@1")

#: Model size used by the CPU presets (the paper's appendix sizes are the WorldModelConfig defaults).
CPU_MODEL = {"hidden_size": 128, "encoder_hidden_size": 64, "embedding_size": 16,
             "decoder_hidden_size": 128}

_ZOO_ENV = os.environ.get("TORCHRL_PCM_ZOO")
_ZOO = Path(_ZOO_ENV) if _ZOO_ENV else Path(__file__).resolve().parents[1].parent / "shared" / "zoo"


@dataclasses.dataclass
class BenchmarkConfig:
    """Everything one benchmark run depends on.

    Args:
        env_id: gymnasium task.
        behaviour: policy specs that collect the dataset.
        targets: held-out policy specs to evaluate (none may also be a behaviour policy).
        policy_dir: directory where bare spec sources (``ppo``) are looked up as ``NAME.json``.
        episodes_per_policy, max_steps, data_seed: the dataset.
        true_value_episodes: simulator episodes per target for the ground truth.
        seeds: training/evaluation seeds (>= 3 for the reported std over seeds).
        methods: subset of ``("PCM", "PAM", "FQE")``.
        max_updates, max_time_s, batch_episodes, lr, action_weight: training (identical for PCM and
            PAM; ``action_weight`` is the paper's lambda, used by PCM only).
        model: WorldModelConfig overrides for both models (e.g. ``{"embedding_size": 16}``).
        rollouts, horizon, gamma: OPE settings; ``horizon=None`` uses ``max_steps``.
        fqe_steps, fqe_batch_size, fqe_lr, fqe_target_update_interval, fqe_hidden: FQE budget,
            the same for every target.
        out_dir: output directory; ``reuse_dir``: a previous run whose dataset and true values
            are reused when their settings match (saves recollecting for ablations).
        progress: progress bars.
    """

    env_id: str = "Hopper-v5"
    behaviour: tuple[str, ...] = ()
    targets: tuple[str, ...] = ()
    policy_dir: str | None = None
    episodes_per_policy: int = 10
    max_steps: int = 1000
    data_seed: int = 0
    true_value_episodes: int = 16
    seeds: tuple[int, ...] = (0, 1, 2)
    methods: tuple[str, ...] = METHODS
    max_updates: int = 600
    max_time_s: float | None = None
    batch_episodes: int = 32
    lr: float = 1e-3
    action_weight: float = 0.01
    model: dict = dataclasses.field(default_factory=lambda: dict(CPU_MODEL))
    rollouts: int = 10
    horizon: int | None = None
    gamma: float = 0.995
    fqe_steps: int = 2500
    fqe_batch_size: int = 256
    fqe_lr: float = 3e-4
    fqe_target_update_interval: int = 5
    fqe_hidden: tuple[int, ...] = (256, 256)
    out_dir: str = "runs/ope-benchmark"
    reuse_dir: str | None = None
    progress: bool = False

    def __post_init__(self):
        unknown = set(self.methods) - set(METHODS)
        if unknown:
            raise ValueError(f"unknown method(s) {sorted(unknown)}; expected a subset of {METHODS}")
        if not self.behaviour or not self.targets:
            raise ValueError("behaviour and targets must each list at least one policy spec")
        if len(self.targets) < 3:
            raise ValueError(f"need at least 3 target policies for rank metrics, got {len(self.targets)}")
        self.behaviour, self.targets = tuple(self.behaviour), tuple(self.targets)
        self.seeds, self.methods = tuple(self.seeds), tuple(self.methods)
        self.fqe_hidden = tuple(self.fqe_hidden)


# ---------------------------------------------------------------------------- presets
def preset(name: str, **overrides) -> BenchmarkConfig:
    """A ready configuration.

    ``hopper-zoo`` / ``halfcheetah-zoo``: the shared zoo (``$TORCHRL_PCM_ZOO`` or ``../shared/zoo``);
    behaviour = three zoo policies, their perturbations and a random policy; targets = the two
    held-out zoo policies (``ppo``, ``a2c_best``) and unseen perturbations.
    ``hopper-builtin`` / ``halfcheetah-builtin``: the package's ARS ladders (no zoo needed).

    Examples:
        >>> preset("hopper-builtin").targets[0]
        'builtin:hopper_ars_040'
    """
    zoo = {
        "hopper-zoo": dict(
            env_id="Hopper-v5", policy_dir=str(_ZOO / "Hopper-v5"),
            behaviour=("a2c", "a2c+gauss=0.3", "sac", "sac+eps=0.5", "trpo", "trpo+gauss=0.6", "random"),
            targets=("ppo", "a2c_best", "ppo+gauss=0.3", "ppo+eps=0.5", "sac+gauss=0.2",
                     "trpo+eps=0.3", "trpo+gauss=0.3", "a2c+eps=0.5"),
        ),
        "halfcheetah-zoo": dict(
            env_id="HalfCheetah-v5", policy_dir=str(_ZOO / "HalfCheetah-v5"),
            behaviour=("trpo", "trpo+gauss=0.5", "a2c", "a2c+eps=0.4", "sac", "sac+gauss=0.6", "random"),
            targets=("ppo", "a2c_best", "ppo+gauss=0.3", "ppo+eps=0.5", "sac+gauss=0.2",
                     "sac+eps=0.3", "trpo+eps=0.5", "a2c+gauss=0.3"),
        ),
        "hopper-builtin": dict(
            env_id="Hopper-v5",
            behaviour=("builtin:hopper_ars_010", "builtin:hopper_ars_100+gauss=0.3",
                       "builtin:hopper_ars_300", "builtin:hopper_ars_160+eps=0.4", "random"),
            targets=("builtin:hopper_ars_040", "builtin:hopper_ars_100", "builtin:hopper_ars_160",
                     "builtin:hopper_ars_300+gauss=0.2", "builtin:hopper_ars_010+gauss=0.3",
                     "builtin:hopper_ars_100+eps=0.2"),
        ),
        "halfcheetah-builtin": dict(
            env_id="HalfCheetah-v5",
            behaviour=("builtin:halfcheetah_ars_005", "builtin:halfcheetah_ars_020+gauss=0.3",
                       "builtin:halfcheetah_ars_100", "builtin:halfcheetah_ars_050+eps=0.4", "random"),
            targets=("builtin:halfcheetah_ars_010", "builtin:halfcheetah_ars_020",
                     "builtin:halfcheetah_ars_050", "builtin:halfcheetah_ars_100+gauss=0.2",
                     "builtin:halfcheetah_ars_005+gauss=0.3", "builtin:halfcheetah_ars_020+eps=0.2"),
        ),
    }
    if name not in zoo:
        raise KeyError(f"unknown preset {name!r}; available: {sorted(zoo)}")
    return BenchmarkConfig(**{**zoo[name], **overrides})


# ---------------------------------------------------------------------------- helpers
def resolve_spec(spec: str, policy_dir: str | None) -> str:
    """Prefix a bare SOURCE with ``policy_dir`` when ``policy_dir/SOURCE.json`` exists.

    Examples:
        >>> resolve_spec("random+gauss=0.1", "/nowhere")
        'random+gauss=0.1'
    """
    if policy_dir is None:
        return spec
    source, _, _ = parse_policy_spec(spec)
    bare = "/" not in source and ":" not in source and not source.startswith(("random", "zero"))
    if bare and (Path(policy_dir) / f"{source}.json").is_file():
        return str(Path(policy_dir) / spec)
    return spec


def make_policies(specs, env_id: str, policy_dir: str | None) -> dict:
    """``{name: module}`` for a list of specs; names must be unique."""
    out = {}
    for spec in specs:
        name, module = make_policy(resolve_spec(spec, policy_dir), env_id)
        if name in out:
            raise ValueError(f"two policy specs give the same name {name!r}; add @NAME to one of them")
        out[name] = module
    return out


def _settings(c: BenchmarkConfig, keys) -> dict:
    return {k: getattr(c, k) for k in keys}


_DATA_KEYS = ("env_id", "behaviour", "policy_dir", "episodes_per_policy", "max_steps", "data_seed")
_TRUTH_KEYS = ("env_id", "targets", "policy_dir", "true_value_episodes", "max_steps", "gamma", "data_seed")


def _jsonable(x):
    return json.loads(json.dumps(x, default=list))


def _load_or_collect(c: BenchmarkConfig, out: Path, behaviour: dict, log) -> TrajectoryDataset:
    want = _jsonable(_settings(c, _DATA_KEYS))
    for base in ([Path(c.reuse_dir)] if c.reuse_dir else []) + [out]:
        manifest = base / "data_settings.json"
        if manifest.is_file() and json.loads(manifest.read_text()) == want:
            log(f"reusing dataset from {base / 'data'}")
            return TrajectoryDataset.load(base / "data")
    dataset = TrajectoryDataset(collect(c.env_id, behaviour, c.episodes_per_policy, c.max_steps,
                                        seed=c.data_seed, progress=c.progress))
    dataset.save(out / "data", overwrite=True)
    (out / "data_settings.json").write_text(json.dumps(want))
    return dataset


def _load_or_measure_truth(c: BenchmarkConfig, out: Path, targets: dict, log) -> dict[str, ValueEstimate]:
    want = _jsonable(_settings(c, _TRUTH_KEYS))
    for base in ([Path(c.reuse_dir)] if c.reuse_dir else []) + [out]:
        path = base / "truth.json"
        if path.is_file():
            saved = json.loads(path.read_text())
            if saved["settings"] == want:
                log(f"reusing true values from {path}")
                return {n: ValueEstimate(**{k: v for k, v in d.items() if k != "mean_length"})
                        for n, d in saved["values"].items()}
    truth = {name: true_value(c.env_id, pol, c.true_value_episodes, gamma=c.gamma,
                              max_steps=c.max_steps, seed=c.data_seed, name=name)
             for name, pol in targets.items()}
    (out / "truth.json").write_text(json.dumps({"settings": want, "values": {n: t.to_dict() for n, t in truth.items()}}))
    return truth


def behaviour_values(dataset: TrajectoryDataset, gamma: float) -> dict[str, float]:
    """Per behaviour policy, the mean discounted return of its episodes in the data
    (a check of the value scale that needs no target information)."""
    ep = dataset.episode_bounds.tolist()
    pids = dataset.episode_policy_ids.tolist()
    rew = dataset.data.get(("next", "reward")).reshape(-1).double()
    out: dict[str, list[float]] = {}
    for (start, length), pid in zip(ep, pids):
        disc = float((rew[start:start + length] * gamma ** torch.arange(length, dtype=torch.float64)).sum())
        out.setdefault(dataset.policy_names[pid], []).append(disc)
    return {k: float(np.mean(v)) for k, v in out.items()}


def _seed_mean_estimate(name: str, values: list[float], gamma: float) -> ValueEstimate:
    n = len(values)
    return ValueEstimate.from_returns(name, values, [math.nan] * n, [0] * n, gamma)


# ---------------------------------------------------------------------------- the job
def run_benchmark(c: BenchmarkConfig) -> dict:
    """Run the benchmark; returns the results dict (also ``out_dir/results.json``).

    Examples:
        >>> res = run_benchmark(preset("hopper-builtin", seeds=(0,), max_updates=50))  # doctest: +SKIP
        >>> res["summary"]["PCM"]["absolute_error"]["mean"]  # doctest: +SKIP
    """
    torch.set_num_threads(1)
    out = Path(c.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    horizon = c.horizon or c.max_steps
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    cpu_all = time.process_time()

    def log(msg):
        print(f"[{time.perf_counter() - t_all:7.1f}s] {msg}", flush=True)

    if "FQE" in c.methods:
        try:
            from torchrl_pcm.baselines.fqe import require_d3rlpy

            require_d3rlpy()
        except ImportError as err:
            raise ImportError(f"{err}; or leave FQE out: methods=('PCM', 'PAM') / --methods PCM PAM") from err
    behaviour = make_policies(c.behaviour, c.env_id, c.policy_dir)
    targets = make_policies(c.targets, c.env_id, c.policy_dir)
    overlap = set(behaviour) & set(targets)
    if overlap:
        raise ValueError(f"target policies must be held out of the data; both sets contain {sorted(overlap)}")

    t = time.perf_counter()
    dataset = _load_or_collect(c, out, behaviour, log)
    timings["collect"] = time.perf_counter() - t
    log(f"dataset: {dataset.num_episodes} episodes, {len(dataset)} transitions")
    t = time.perf_counter()
    truth = _load_or_measure_truth(c, out, targets, log)
    timings["true_values"] = time.perf_counter() - t
    names = list(targets)
    true_v = [truth[n].value for n in names]
    spread = float(np.std(true_v))
    max_se = max(truth[n].stderr for n in names)
    log(f"true values: spread (std over targets) {spread:.1f}, largest stderr {max_se:.1f}")

    per_seed: dict[str, dict[int, dict[str, float]]] = {m: {} for m in c.methods}
    metrics: dict[str, dict[int, dict]] = {m: {} for m in c.methods}
    train_info: dict[str, dict[int, dict]] = {m: {} for m in c.methods}
    for seed in c.seeds:
        for kind in ("PCM", "PAM"):
            if kind not in c.methods:
                continue
            t = time.perf_counter()
            torch.manual_seed(seed)
            model = build_model(dataset, policy_conditioned=kind == "PCM", **c.model)
            tc = TrainingConfig(max_updates=c.max_updates, max_time_s=c.max_time_s, seed=seed,
                               batch_episodes=c.batch_episodes, lr=c.lr,
                               action_weight=c.action_weight if kind == "PCM" else 0.0,
                               eval_every=max(1, min(200, c.max_updates // 4)),
                               patience=10**6, progress=c.progress, logger=None,
                               checkpoint_every=0)
            trainer = WorldModelTrainer(model, dataset, tc, out_dir=None)
            model = trainer.fit()
            model.save(out / f"seed{seed}" / f"{kind.lower()}.pt")
            t_train = time.perf_counter() - t
            t = time.perf_counter()
            est = evaluate(model, targets, num_rollouts=c.rollouts, horizon=horizon, gamma=c.gamma,
                           seed=seed, initial_observations=dataset, env_id=c.env_id, progress=False)
            t_eval = time.perf_counter() - t
            per_seed[kind][seed] = {n: est[n].value for n in names}
            train_info[kind][seed] = {"updates": trainer.updates, "holdout_mse": trainer.best_score,
                                      "train_s": t_train, "evaluate_s": t_eval,
                                      "nonfinite_rollouts": sum(est[n].num_nonfinite for n in names)}
            log(f"seed {seed} {kind}: {trainer.updates} updates in {t_train:.0f} s, holdout MSE "
                f"{trainer.best_score:.4f}, OPE {t_eval:.0f} s")
        if "FQE" in c.methods:
            from torchrl_pcm.baselines.fqe import FQESettings, fqe_evaluate

            t = time.perf_counter()
            fs = FQESettings(n_steps=c.fqe_steps, batch_size=c.fqe_batch_size, learning_rate=c.fqe_lr,
                             target_update_interval=c.fqe_target_update_interval,
                             hidden_units=c.fqe_hidden, seed=seed)
            est = fqe_evaluate(dataset, targets, gamma=c.gamma, settings=fs, progress=False)
            per_seed["FQE"][seed] = {n: est[n].value for n in names}
            train_info["FQE"][seed] = {"steps": c.fqe_steps, "train_s": time.perf_counter() - t}
            log(f"seed {seed} FQE: {len(names)} fits in {time.perf_counter() - t:.0f} s")
        for kind in c.methods:
            if seed in per_seed[kind]:
                metrics[kind][seed] = summarize(true_v, [per_seed[kind][seed][n] for n in names], seed=seed)
                m = metrics[kind][seed]
                log(f"seed {seed} {kind}: abs error {m['absolute_error']:.3f}, Spearman "
                    f"{m['rank_correlation']:.3f}, regret@1 {m['regret@1']:.3f}")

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
        mean_est = [float(np.mean([per_seed[kind][s][n] for s in c.seeds])) for n in names]
        summary[kind]["seed_mean_estimates"] = summarize(true_v, mean_est, seed=0)
    seed_estimates = {kind: {n: _seed_mean_estimate(n, [per_seed[kind][s][n] for s in c.seeds], c.gamma)
                             for n in names} for kind in c.methods}
    plot = plot_estimates({n: truth[n].value for n in names}, seed_estimates, out / "estimates.png",
                          title=f"{c.env_id}: held-out targets (mean over {len(c.seeds)} seeds)")
    timings["total_wall_s"] = time.perf_counter() - t_all
    timings["total_cpu_s"] = time.process_time() - cpu_all
    results = {
        "config": dataclasses.asdict(c),
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "python": sys.version.split()[0], "torch": torch.__version__},
        "dataset": {"episodes": dataset.num_episodes, "transitions": len(dataset),
                    "behaviour_values_in_data": behaviour_values(dataset, c.gamma)},
        "true_values": {n: truth[n].to_dict() for n in names},
        "true_value_spread": spread,
        "estimates": per_seed,
        "metrics": metrics,
        "summary": summary,
        "training": train_info,
        "timings_s": timings,
    }
    (out / "results.json").write_text(json.dumps(results, indent=2, default=float))
    table = markdown_table(results)
    (out / "table.md").write_text(table + "\n")
    print("\n" + table + f"\n\nplot: {plot}\nresults: {out / 'results.json'}", flush=True)
    return results


def markdown_table(results: dict) -> str:
    """Per-policy true value and seed-mean estimates, then each method's metrics.

    Metric cells: ``mean ± std over seeds [bootstrap std over policies]``.
    """
    methods = list(results["summary"])
    truth = results["true_values"]
    names = list(truth)
    lines = ["| policy | true value | " + " | ".join(f"{m} (mean ± std over seeds)" for m in methods) + " |",
             "|---|---|" + "---|" * len(methods)]
    for n in names:
        cells = []
        for m in methods:
            vals = [results["estimates"][m][s][n] for s in results["estimates"][m]]
            cells.append(f"{np.mean(vals):.1f} ± {np.std(vals, ddof=1) if len(vals) > 1 else 0.0:.1f}")
        lines.append(f"| {n} | {truth[n]['value']:.1f} ± {truth[n]['stderr']:.1f} | " + " | ".join(cells) + " |")
    lines += ["", "| method | normalised abs. error | Spearman | regret@1 |", "|---|---|---|---|"]
    for m in methods:
        s = results["summary"][m]
        cells = [f"{s[k]['mean']:.3f} ± {s[k]['seed_std']:.3f} [{s[k]['bootstrap_std']:.3f}]" for k in METRICS]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", help="hopper-zoo, halfcheetah-zoo, hopper-builtin or halfcheetah-builtin")
    p.add_argument("--env", dest="env_id")
    p.add_argument("--policy-dir")
    p.add_argument("--behaviour", nargs="+")
    p.add_argument("--targets", nargs="+")
    p.add_argument("--episodes-per-policy", type=int)
    p.add_argument("--max-steps", type=int)
    p.add_argument("--true-value-episodes", type=int)
    p.add_argument("--seeds", type=int, nargs="+")
    p.add_argument("--methods", nargs="+", choices=METHODS)
    p.add_argument("--max-updates", type=int)
    p.add_argument("--max-time-s", type=float)
    p.add_argument("--action-weight", type=float, help="PCM's lambda (0 disables the decoder loss)")
    p.add_argument("--embedding-size", type=int)
    p.add_argument("--paper-size", action="store_true", help="the paper's model sizes instead of the CPU sizes")
    p.add_argument("--rollouts", type=int)
    p.add_argument("--horizon", type=int)
    p.add_argument("--gamma", type=float)
    p.add_argument("--fqe-steps", type=int)
    p.add_argument("--out", dest="out_dir")
    p.add_argument("--reuse", dest="reuse_dir", help="reuse the dataset and true values of this run dir")
    p.add_argument("--progress", action="store_true")
    return p


def main(argv=None) -> dict:
    """Command-line entry point (see the module docstring)."""
    args = vars(_parser().parse_args(argv))
    name = args.pop("preset")
    paper, emb = args.pop("paper_size"), args.pop("embedding_size")
    overrides = {k: (tuple(v) if isinstance(v, list) else v) for k, v in args.items()
                 if v is not None and v is not False}  # keep 0 and 0.0 (e.g. --action-weight 0)
    if args["progress"]:
        overrides["progress"] = True
    model = {} if paper else dict(CPU_MODEL)
    if emb is not None:
        model["embedding_size"] = emb
    overrides["model"] = model
    config = preset(name, **overrides) if name else BenchmarkConfig(**overrides)
    return run_benchmark(config)


if __name__ == "__main__":
    main()
