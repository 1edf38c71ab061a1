"""Why do imagined hoppers fall early? Termination by rule or by a learned head, mean or sampled.

    PYTHONPATH=. python benchmarks/hopper_falls.py --run /tmp/cal/hopper --out /tmp/falls --seeds 0 1 2

``--run`` is a finished ``torchrl-pcm benchmark`` run on Hopper-v5 (its saved dataset and true
values are reused). For each seed a PCM with a learned termination head
(``WorldModelConfig(learned_termination=True)``, the benchmark's CPU sizes, today's training
defaults but no encoder warm-up unless ``--encoder-warmup``, the one-step loss unless
``--rollout-steps`` asks for the multi-step one, ``--updates`` updates, no early stopping) is
trained and saved under ``--out`` (a saved one trained with the same settings is reused), with
its training CPU-s and best holdout score. Each model then estimates every target four ways:
termination by the task's rule or by the learned head, with mean or sampled predictions. The
script prints, per way, the normalised absolute OPE error and Spearman over seeds, then each
target's imagined episode length against the real one, and, for the rule with mean predictions,
which of the rule's conditions ended the imagined episodes (height ``obs[0] <= 0.7``, angle ``|obs[1]| >= 0.2``, a state entry
``|obs[1:]| >= 100``; an episode can break several at once). The true values only score; nothing
is chosen on them.

    PYTHONPATH=. python benchmarks/hopper_falls.py --compare /tmp/falls/one-step /tmp/falls/multistep3 --plot falls.png

compares finished ``--out`` folders (one training setting each, named by the folder): training
CPU-s, best holdout, the rule-and-mean estimates' error and their imagined episode lengths, as a
table and, with ``--plot``, a figure.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks._tables import cell, save_figure, sd
from torchrl_pcm.benchmark import CPU_MODEL, make_policies
from torchrl_pcm.data import TrajectoryDataset
from torchrl_pcm.envs import termination_fn
from torchrl_pcm.evaluation import evaluate
from torchrl_pcm.metrics import absolute_error, rank_correlation
from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model
from torchrl_pcm.world_model import PolicyConditionedWorldModel

WAYS = {"rule, mean": ("rule", False), "rule, sampled": ("rule", True),
        "learned head, mean": ("model", False), "learned head, sampled": ("model", True)}
CAUSES = ("height", "angle", "state range")


class CauseCounter:
    """The Hopper rule, counting which of its conditions each newly terminated row broke."""

    def __init__(self, env_id: str):
        self.rule = termination_fn(env_id)
        self.counts = dict.fromkeys(CAUSES, 0)
        self.ended = 0

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        done = self.rule(obs).reshape(obs.shape[:-1])
        broken = {"height": obs[..., 0] <= 0.7, "angle": obs[..., 1].abs() >= 0.2,
                  "state range": (obs[..., 1:].abs() >= 100).any(-1)}
        # finished rows leave the batch (compact rollouts), so each row is counted once
        self.ended += int(done.sum())
        for cause, mask in broken.items():
            self.counts[cause] += int((done & mask).sum())
        return done


def trained_model(dataset, seed: int, updates: int, warmup, rollout_steps: int,
                  out: Path) -> tuple[PolicyConditionedWorldModel, dict]:
    """The seed's model, its training's CPU-seconds (this process's, load included) and its best
    behaviour-policy holdout score (what chose its kept weights)."""
    path = out / f"pcm-termhead-u{updates}-w{warmup:g}-r{rollout_steps}-seed{seed}.pt"
    record_path = path.with_suffix(".json")
    if path.exists():
        return PolicyConditionedWorldModel.load(path).eval(), json.loads(record_path.read_text())
    torch.manual_seed(seed)
    model = build_model(dataset, policy_conditioned=True, learned_termination=True, **CPU_MODEL)
    config = TrainingConfig(max_updates=updates, patience=10**6, seed=seed, logger=None, checkpoint_every=0,
                            encoder_warmup=warmup, rollout_steps=rollout_steps, progress=False)
    start = time.process_time()
    trainer = WorldModelTrainer(model, dataset, config)
    trainer.fit()
    record = {"train_cpu_s": time.process_time() - start, "holdout": trainer.best_score}
    model.save(path)
    record_path.write_text(json.dumps(record))
    return model.eval(), record


def compare(folders: list[Path], plot: Path | None) -> None:
    """One row per ``--out`` folder (rule, mean predictions), and the figure."""
    runs = {}
    for folder in folders:
        path = folder / "falls.json"
        if not path.is_file():
            raise SystemExit(f"{path} is missing: {folder} is not a finished hopper_falls.py --out folder")
        runs[folder.name] = json.loads(path.read_text())
    print("| setting | training CPU-s | best holdout | OPE abs. error | Spearman | `ppo` imagined steps (real 1000) "
          "| mean abs(imagined / real length - 1) |")
    print("|---|---|---|---|---|---|---|")
    for name, run in runs.items():
        rule = run["results"]["rule, mean"]
        lengths = np.asarray(rule["lengths"])  # seeds x targets
        off = np.abs(lengths / np.asarray(run["true_lengths"]) - 1).mean(1)
        print(f"| {name} | {cell([t['train_cpu_s'] for t in run['training']], '.0f')} "
              f"| {cell([t['holdout'] for t in run['training']], '.4f')} | {cell(rule['error'])} "
              f"| {cell(rule['spearman'])} | {cell(lengths[:, run['targets'].index('ppo')], '.0f')} "
              f"| {cell(off, '.2f')} |")
    if plot is None:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for i, (name, run) in enumerate(runs.items()):
        cpu = [t["train_cpu_s"] for t in run["training"]]
        rule = run["results"]["rule, mean"]
        for ax, ys in ((axes[0], [t["holdout"] for t in run["training"]]), (axes[1], rule["error"])):
            ax.errorbar(np.mean(cpu), np.mean(ys), xerr=sd(cpu), yerr=sd(ys), fmt="o", color=f"C{i}",
                        capsize=3, label=name)
            ax.scatter(cpu, ys, color=f"C{i}", alpha=0.35, s=12)
        ratio = np.mean(np.asarray(rule["lengths"]), 0) / np.asarray(run["true_lengths"])
        x = np.arange(len(ratio))
        axes[2].bar(x + (i - (len(runs) - 1) / 2) * 0.8 / len(runs), ratio, 0.8 / len(runs), color=f"C{i}",
                    label=name)
    axes[0].set(xlabel="training CPU-s", ylabel="best holdout MSE (behaviour policies)",
                title="holdout error (chooses settings)")
    axes[1].set(xlabel="training CPU-s", ylabel="normalised abs. OPE error", title="OPE error (only scores)")
    targets = next(iter(runs.values()))["targets"]
    axes[2].axhline(1.0, color="k", lw=0.8)
    axes[2].set_xticks(np.arange(len(targets)), targets, rotation=35, ha="right", fontsize=8)
    axes[2].set(ylabel="imagined / real episode length", title="episode lengths (rule, mean predictions)")
    axes[0].legend(fontsize=8)
    save_figure(fig, plot)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--compare", type=Path, nargs="+", metavar="OUT",
                        help="compare finished --out folders instead of training")
    parser.add_argument("--plot", type=Path, help="with --compare: write the figure here")
    parser.add_argument("--run", type=Path)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--updates", type=int, default=5000)
    parser.add_argument("--encoder-warmup", type=float, default=0.0,
                        help="TrainingConfig.encoder_warmup (default 0, as the recorded runs)")
    parser.add_argument("--rollout-steps", type=int, default=1,
                        help="TrainingConfig.rollout_steps: 1 (default) the one-step loss, k > 1 the model fed "
                             "its own predictions for k steps")
    args = parser.parse_args()
    if args.compare:
        return compare(args.compare, args.plot)
    if args.run is None or args.out is None:
        parser.error("--run and --out are required (or --compare)")
    torch.set_num_threads(1)
    truth = json.loads((args.run / "truth.json").read_text())
    settings = truth["settings"]
    if not settings["env_id"].startswith("Hopper"):
        raise SystemExit(f"{args.run} is a {settings['env_id']} run; this script reads Hopper's rule")
    names = settings["targets"]
    true_v = [truth["values"][n]["value"] for n in names]
    true_len = [truth["values"][n]["mean_length"] for n in names]
    dataset = TrajectoryDataset.load(args.run / "data")
    args.out.mkdir(parents=True, exist_ok=True)
    results = {way: {"error": [], "spearman": [], "lengths": []} for way in WAYS}
    causes, training = [], []
    for seed in args.seeds:
        model, record = trained_model(dataset, seed, args.updates, args.encoder_warmup, args.rollout_steps, args.out)
        training.append(record)
        for way, (termination, sample) in WAYS.items():
            counter = CauseCounter(settings["env_id"]) if way == "rule, mean" else None
            est = evaluate(model, make_policies(names, settings["env_id"], settings["policy_dir"]),
                           num_rollouts=10, max_steps=settings["max_steps"], gamma=settings["gamma"],
                           seed=seed, initial_observations=dataset, env_id=settings["env_id"],
                           termination=counter or termination, sample=sample, progress=False)
            values = [est[n].value for n in names]
            results[way]["error"].append(absolute_error(true_v, values))
            results[way]["spearman"].append(rank_correlation(true_v, values))
            results[way]["lengths"].append([est[n].mean_length for n in names])
            if counter is not None:
                causes.append({c: n / max(counter.ended, 1) for c, n in counter.counts.items()})
            print(f"seed {seed}, {way}: OPE error {results[way]['error'][-1]:.3f}", flush=True)
    (args.out / "falls.json").write_text(json.dumps({"targets": names, "true_lengths": true_len,
                                                     "results": results, "causes": causes,
                                                     "training": training, "updates": args.updates,
                                                     "encoder_warmup": args.encoder_warmup,
                                                     "rollout_steps": args.rollout_steps}, indent=1))

    print(f"\n{len(args.seeds)} seeds, {args.updates} updates each, rollout_steps={args.rollout_steps}, "
          f"training {cell([r['train_cpu_s'] for r in training], '.0f')} CPU-s per model, best holdout "
          f"{cell([r['holdout'] for r in training], '.4f')}\n")
    print("| termination, predictions | OPE abs. error | Spearman |")
    print("|---|---|---|")
    for way, r in results.items():
        print(f"| {way} | {cell(r['error'])} | {cell(r['spearman'])} |")
    print("\nMean imagined episode length (mean over seeds) against the real one:\n")
    print("| target | real | " + " | ".join(WAYS) + " |")
    print("|---|---|" + "---|" * len(WAYS))
    for i, name in enumerate(names):
        lengths = [np.mean([seed_lengths[i] for seed_lengths in results[way]["lengths"]]) for way in WAYS]
        print(f"| {name} | {true_len[i]:.0f} | " + " | ".join(f"{x:.0f}" for x in lengths) + " |")
    print("\nRule, mean predictions: share of the ended imagined episodes that broke each condition:\n")
    print("| " + " | ".join(CAUSES) + " |")
    print("|" + "---|" * len(CAUSES))
    print("| " + " | ".join(cell([c[k] for c in causes], ".2f") for k in CAUSES) + " |")


if __name__ == "__main__":
    main()
