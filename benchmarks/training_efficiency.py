"""Holdout quality and OPE error against CPU-seconds, for training settings side by side.

    # train: one JSON per (setting, method, seed) under OUT; run several at once, one per core
    PYTHONPATH=. python benchmarks/training_efficiency.py train --run /tmp/cal/hopper --out /tmp/eff/hopper \\
        --setting episodes --set max_updates=15000 --methods PCM --seeds 0 1 2
    PYTHONPATH=. python benchmarks/training_efficiency.py train --run /tmp/cal/hopper --out /tmp/eff/hopper \\
        --setting streams --set max_updates=5000 batch_composition=streams --methods PCM --seeds 0 1 2
    # report: a markdown table and OUT/efficiency.png
    PYTHONPATH=. python benchmarks/training_efficiency.py report /tmp/eff/hopper
    # cost: CPU ms per update of every setting under OUT, timed in one process in alternating rounds;
    # writes OUT/cost.json, and `report` then prices every run's updates with it
    PYTHONPATH=. python benchmarks/training_efficiency.py cost --run /tmp/cal/hopper /tmp/eff/hopper
    PYTHONPATH=. python benchmarks/training_efficiency.py report /tmp/eff/hopper --budgets 100 200 300

``--run`` is a finished ``torchrl-pcm benchmark`` run: its saved dataset and true values
(``data/``, ``truth.json``) are reused, so every setting sees the same data and truth. Models are
the benchmark's CPU sizes; no early stopping (the whole curve is recorded). At each of ``--marks``
updates, the weights with the best holdout dynamics MSE so far are evaluated on the run's targets
(normalised absolute error, Spearman, regret@1), with the CPU-seconds spent to get there. The
true values only score the estimates; nothing is chosen on them.

CPU-seconds of runs that ran at different times compare only as well as the machine's load
allowed (a loaded 2-core machine inflates a process's CPU time); ``cost`` times every setting's
updates side by side in one process, the figure to compare settings at equal CPU time by.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks._tables import cell, save_figure, sd
from torchrl_pcm.benchmark import CPU_MODEL, make_policies
from torchrl_pcm.data import TrajectoryDataset
from torchrl_pcm.evaluation import evaluate
from torchrl_pcm.metrics import absolute_error, rank_correlation, regret_at_k
from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model

#: `cost`'s name for the encoder warm-up phase of a setting with ``encoder_warmup`` (its own price)
_WARMUP = " warm-up"


def _recorded_config(record: dict) -> dict:
    """The TrainingConfig fields a record ran with (records from before encoder_warmup existed ran
    without one; the oldest kept only the overrides of the defaults of their time)."""
    return {"encoder_warmup": 0, **record.get("config", record["overrides"])}


def _warmup(record: dict) -> int:
    """The updates of a record's encoder warm-up (0 for PAM, which has none)."""
    if record["method"] != "PCM":
        return 0
    fields = {k: v for k, v in _recorded_config(record).items() if k in TrainingConfig.__dataclass_fields__}
    return TrainingConfig(**{"logger": None, **fields}).warmup_updates


def _pairs(items: list[str]) -> dict:
    """``["a=1", "b=x"]`` -> ``{"a": 1, "b": "x"}``."""
    return {k: _value(v) for k, v in (kv.split("=", 1) for kv in items)}


def _value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False, "none": None}.get(text.lower(), text)


class _MarkingTrainer(WorldModelTrainer):
    """Keeps a copy of the best-so-far weights (and the CPU time) at each mark."""

    def __init__(self, *args, marks=(), **kwargs):
        super().__init__(*args, **kwargs)
        self.marks, self.snapshots = set(marks), {}

    def _evaluate(self) -> bool:
        stop = super()._evaluate()
        if self.updates in self.marks:
            # before any kept check (a warm-up's marks, which the report leaves out): the current weights
            best = self.best_state if self.best_state is not None else self.model.state_dict()
            self.snapshots[self.updates] = (copy.deepcopy(best), self.history[-1]["cpu_s"])
        return stop


def train(args) -> None:
    run = args.run
    truth = json.loads((run / "truth.json").read_text())
    settings = truth["settings"]
    names = settings["targets"]
    true_v = [truth["values"][n]["value"] for n in names]
    dataset = TrajectoryDataset.load(run / "data")
    overrides = _pairs(args.set)
    model_overrides = {**CPU_MODEL, **_pairs(args.model)}
    max_updates = overrides.setdefault("max_updates", 5000)
    marks = sorted({m for m in args.marks if m <= max_updates} | {max_updates})
    args.out.mkdir(parents=True, exist_ok=True)
    for method in args.methods:
        for seed in args.seeds:
            path = args.out / f"{args.setting}-{method}-seed{seed}.json"
            if path.exists():
                print(f"{path} exists; skipped", flush=True)
                continue
            model, config = _setting(dataset, method, seed, model_overrides,
                                     {"eval_every": args.eval_every, **overrides})
            trainer = _MarkingTrainer(model, dataset, config, marks=marks)
            wall = time.perf_counter()
            trainer.fit()
            wall = time.perf_counter() - wall
            at_marks = []
            for mark, (state, cpu_s) in sorted(trainer.snapshots.items()):
                model.load_state_dict(state)
                targets = make_policies(names, settings["env_id"], settings["policy_dir"])
                est = evaluate(model.eval(), targets, num_rollouts=10, max_steps=settings["max_steps"],
                               gamma=settings["gamma"], seed=seed, initial_observations=dataset,
                               env_id=settings["env_id"], progress=False)
                values = [est[n].value for n in names]
                at_marks.append({"updates": mark, "cpu_s": cpu_s, "values": values,
                                 "absolute_error": absolute_error(true_v, values),
                                 "spearman": rank_correlation(true_v, values),
                                 "regret@1": regret_at_k(true_v, values, k=1),
                                 "mean_length": [est[n].mean_length for n in names]})
            # every TrainingConfig field, not only the overrides: `cost` re-times exactly this
            # setting even after the library's defaults change
            resolved = {k: v for k, v in dataclasses.asdict(config).items() if k != "logger"}
            record = {"setting": args.setting, "method": method, "seed": seed, "overrides": overrides,
                      "config": resolved, "model": model_overrides,
                      "wall_s": wall, "history": trainer.history, "marks": at_marks,
                      "targets": names, "true_values": true_v,
                      "true_lengths": [truth["values"][n].get("mean_length") for n in names]}
            path.write_text(json.dumps(record, indent=1))
            last = at_marks[-1]
            print(f"{args.setting} {method} seed {seed}: {trainer.updates} updates, {last['cpu_s']:.0f} CPU-s, "
                  f"best holdout {min(h['holdout_mse'] for h in trainer.history):.4f}, "
                  f"OPE error {last['absolute_error']:.3f}", flush=True)


def _setting(dataset, method: str, seed: int, model_overrides: dict, overrides: dict):
    """``(model, TrainingConfig)`` of one setting: no early stopping, logs or checkpoints."""
    torch.manual_seed(seed)
    model = build_model(dataset, policy_conditioned=method == "PCM", **model_overrides)
    config = TrainingConfig(**{"patience": 10**6, "seed": seed, "logger": None, "progress": False,
                               "checkpoint_every": 0, "action_weight": 0.01 if method == "PCM" else 0.0,
                               **overrides})
    return model, config


def time_updates(trainers: dict, updates: int, rounds: int) -> dict:
    """``{key: [CPU ms per update of each round]}``: the trainers take turns, ``updates`` each per
    round, so load on the machine hits them alike."""
    times = {key: [] for key in trainers}
    for _ in range(rounds):
        for key, trainer in trainers.items():
            start = time.process_time()
            for _ in range(updates):
                trainer._update()
            times[key].append((time.process_time() - start) / updates * 1e3)
    return times


def cost(args) -> None:
    """CPU milliseconds per update of every (setting, method) recorded under OUT, in one process:
    rounds of ``--updates`` updates, the settings taking turns, median over rounds."""
    dataset = TrajectoryDataset.load(args.run / "data")
    settings = {}
    for p in sorted(args.out.glob("*-seed*.json")):
        r = json.loads(p.read_text())
        settings.setdefault((r["setting"], r["method"]), r)
    trainers = {}
    for (setting, method), r in settings.items():  # the recorded settings, without evaluations
        # records from before "config" was kept hold the overrides of the defaults of their time
        overrides = {**_recorded_config(r), "max_updates": 10**9, "eval_every": 10**9}
        phases = {method: 0}
        if method == "PCM" and _warmup(r):  # its two phases cost differently: time each
            phases[method + _WARMUP] = 10**9
        for name, warmup in phases.items():
            model, config = _setting(dataset, method, 0, r.get("model", CPU_MODEL),
                                     {**overrides, "encoder_warmup": warmup})
            trainers[(setting, name)] = WorldModelTrainer(model, dataset, config)
    times = time_updates(trainers, args.updates, args.rounds)
    base = np.median(times.get(tuple(args.reference), next(iter(times.values()))))
    print(f"| setting | method | CPU ms / update | relative to {' '.join(args.reference)} |")
    print("|---|---|---|---|")
    for (setting, method), ts in sorted(times.items()):
        print(f"| {setting} | {method} | {np.median(ts):.1f} | {np.median(ts) / base:.2f}x |")
    # what `report` prices every record's updates with
    (args.out / "cost.json").write_text(json.dumps(
        {"ms_per_update": {f"{s} {m}": float(np.median(ts)) for (s, m), ts in times.items()},
         "updates": args.updates, "rounds": args.rounds}, indent=1))
    print(f"\nwritten: {args.out / 'cost.json'}")


def report(args) -> None:
    records = [json.loads(p.read_text()) for p in sorted(args.out.glob("*-seed*.json"))]
    # an encoder warm-up's marks snapshot its weights unfolded (the model in use reads the untrained
    # encoder's z), and its checks scored them so before 2026-12-22's fold: both left out
    for r in records:
        r["history"] = [h for h in r["history"] if h["updates"] > _warmup(r)]
        r["marks"] = [m for m in r["marks"] if m["updates"] > _warmup(r)]
    groups: dict[tuple, list] = {}
    for r in records:
        groups.setdefault((r["setting"], r["method"]), []).append(r)
    cost_file = args.out / "cost.json"
    if cost_file.is_file():  # CPU time = updates x `cost`'s ms per update, free of the runs' loads
        ms = json.loads(cost_file.read_text())["ms_per_update"]
        for (setting, method), rs in groups.items():
            if f"{setting} {method}" not in ms:
                print(f"note: {setting} {method} is not in {cost_file}: its runs' own CPU-seconds are used")
                continue
            for r in rs:
                warmup = _warmup(r)
                warm_ms = ms.get(f"{setting} {method}{_WARMUP}", 0.0)
                for h in r["history"] + r["marks"]:
                    u = h["updates"]
                    h["cpu_s"] = (min(u, warmup) * warm_ms + max(u - warmup, 0) * ms[f"{setting} {method}"]) / 1e3
        print(f"CPU-s: updates x the ms per update in {cost_file}\n")
    print("| setting | method | seeds | updates | CPU-s | best holdout MSE | OPE abs. error | Spearman | regret@1 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (setting, method), rs in sorted(groups.items()):
        for mark in sorted({m["updates"] for r in rs for m in r["marks"]}):
            rows = [(r, next(m for m in r["marks"] if m["updates"] == mark)) for r in rs
                    if any(m["updates"] == mark for m in r["marks"])]
            best = [min(h["holdout_mse"] for h in r["history"] if h["updates"] <= mark) for r, _ in rows]

            print(f"| {setting} | {method} | {len(rows)} | {mark} | {np.mean([m['cpu_s'] for _, m in rows]):.0f} | "
                  f"{cell(best, '.4f')} | {cell([m['absolute_error'] for _, m in rows])} | "
                  f"{cell([m['spearman'] for _, m in rows])} | {cell([m['regret@1'] for _, m in rows])} |")
    _time_to_reach(groups, args.reference)
    if args.budgets:
        _at_equal_cpu(groups, args.budgets)
    print()
    _plot(groups, args.out / "efficiency.png")


def _time_to_reach(groups: dict, reference: str) -> None:
    """CPU-seconds each setting needs to reach the reference's best holdout MSE at each of its marks,
    seed by seed (the same seed: the same holdout episodes)."""
    print(f"\nCPU-seconds to reach the best holdout MSE of `{reference}` at its marks (same seed):\n")
    print("| method | setting | seed | reference updates | reference CPU-s | setting's updates | setting's CPU-s | speed-up (reference / setting) |")
    print("|---|---|---|---|---|---|---|---|")
    for (setting, method), rs in sorted(groups.items()):
        refs = {r["seed"]: r for r in groups.get((reference, method), [])}
        if setting == reference or not refs:
            continue
        for r in sorted(rs, key=lambda r: r["seed"]):
            ref = refs.get(r["seed"])
            if ref is None:
                continue
            for mark in sorted({m["updates"] for m in ref["marks"]}):
                seen = [h for h in ref["history"] if h["updates"] <= mark]
                level, ref_cpu = min(h["holdout_mse"] for h in seen), seen[-1]["cpu_s"]
                # the updates too: times `cost`'s ms per update, CPU time free of the runs' loads
                reached = next((h for h in r["history"] if h["holdout_mse"] <= level), None)
                print(f"| {method} | {setting} | {r['seed']} | {mark} | {ref_cpu:.0f} | "
                      + (f"{reached['updates']} | {reached['cpu_s']:.0f} | {ref_cpu / reached['cpu_s']:.2f}x |"
                         if reached else "not reached | - | - |"))


def _at_equal_cpu(groups: dict, budgets: list[float]) -> None:
    """Each setting's best holdout MSE within each CPU budget (mean ± std over seeds; "-": a seed's
    run ended before the budget)."""
    print("\nBest holdout MSE within a CPU budget (mean ± std over seeds):\n")
    print("| setting | method | " + " | ".join(f"{b:g} CPU-s" for b in budgets) + " |")
    print("|---|---|" + "---|" * len(budgets))
    for (setting, method), rs in sorted(groups.items()):
        cells = []
        for budget in budgets:
            if any(r["history"][-1]["cpu_s"] < budget for r in rs):
                cells.append("-")
                continue
            best = [min(h["holdout_mse"] for h in r["history"] if h["cpu_s"] <= budget) for r in rs]
            cells.append(cell(best, ".4f"))
        print(f"| {setting} | {method} | " + " | ".join(cells) + " |")


def _plot(groups: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for (setting, method), rs in sorted(groups.items()):
        label = f"{method} {setting} ({len(rs)} seeds)"
        line = None
        for r in rs:  # each seed's running best holdout MSE against CPU-seconds
            cpu = [h["cpu_s"] for h in r["history"]]
            best = np.minimum.accumulate([h["holdout_mse"] for h in r["history"]])
            line = ax1.plot(cpu, best, color=None if line is None else line[0].get_color(), alpha=0.8,
                            label=label if line is None else None)
        marks = sorted({m["updates"] for r in rs for m in r["marks"]})
        xs = [np.mean([m["cpu_s"] for r in rs for m in r["marks"] if m["updates"] == k]) for k in marks]
        ys = [[m["absolute_error"] for r in rs for m in r["marks"] if m["updates"] == k] for k in marks]
        ax2.errorbar(xs, [np.mean(y) for y in ys], yerr=[sd(y) for y in ys], marker="o", capsize=3,
                     color=line[0].get_color(), label=label)
    ax1.set(xlabel="CPU-seconds", ylabel="best holdout dynamics MSE (normalised)", yscale="log",
            title="holdout one-step error")
    ax2.set(xlabel="CPU-seconds", ylabel="normalised absolute OPE error", title="OPE error (mean ± std over seeds)")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    save_figure(fig, path, dpi=120)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train")
    t.add_argument("--run", type=Path, required=True, help="a finished `torchrl-pcm benchmark` run")
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--setting", required=True, help="a name for these TrainingConfig overrides")
    t.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="TrainingConfig overrides")
    t.add_argument("--model", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="WorldModelConfig overrides of the CPU sizes (e.g. encoder_layers=1)")
    t.add_argument("--methods", nargs="+", default=["PCM", "PAM"])
    t.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    t.add_argument("--eval-every", type=int, default=250)
    t.add_argument("--marks", nargs="*", type=int, default=[1000, 2000, 3000, 5000, 10000, 15000])
    t.add_argument("--threads", type=int, default=1)
    r = sub.add_parser("report")
    r.add_argument("out", type=Path)
    r.add_argument("--reference", default="episodes", help="the setting the others are timed against")
    r.add_argument("--budgets", nargs="*", type=float, default=[],
                   help="CPU-seconds at which to compare every setting's best holdout MSE")
    c = sub.add_parser("cost")
    c.add_argument("--run", type=Path, required=True, help="the run whose data the settings trained on")
    c.add_argument("out", type=Path)
    c.add_argument("--updates", type=int, default=50, help="updates per round")
    c.add_argument("--rounds", type=int, default=3)
    c.add_argument("--reference", nargs=2, default=["streams", "PCM"], metavar=("SETTING", "METHOD"))
    args = parser.parse_args()
    if args.command == "train":
        torch.set_num_threads(args.threads)
        train(args)
    elif args.command == "cost":
        torch.set_num_threads(1)
        cost(args)
    else:
        report(args)


if __name__ == "__main__":
    main()
