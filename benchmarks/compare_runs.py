"""PCM against PAM (and FQE) across finished benchmark runs: at equal updates and at equal CPU time.

    PYTHONPATH=. python benchmarks/compare_runs.py /tmp/rep/hopper-pcm-8000 /tmp/rep/hopper-pam-8000 \
        /tmp/rep/hopper-pam-equal --plot docs/img/replay-hopper-budgets.png

Reads each ``torchrl-pcm benchmark --out DIR`` folder's ``results.json`` (the runs must share
their targets and true values, e.g. via ``--reuse``) and prints one row per run and method; a
run given as ``DIR,DIR2,...`` is one setting whose seeds were run into several folders (e.g.
``--seeds 3 4`` added later), its row over all their seeds:
updates, training CPU-s and wall-s per model (``train_cpu_s``, kept since the benchmark records
it), best holdout MSE, the OPE metrics (mean ± std over seeds) and the imagined episode length
of the target that lives longest in the real env. ``--plot`` draws the OPE error against the
training CPU-s, one point per seed (PCM and PAM). An FQE row gives its steps per target and
the CPU time of all its fits (one per target, and those that chose its settings with
``--fqe-grid``), with no holdout or imagined length; a chosen setting is shown per seed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmarks._tables import cell, folders, fqe_setting, label, save_figure, sd


def _fqe_budget(fits: list[dict], config: dict) -> str:
    """FQE's steps per target and its lr:interval, each seed's when ``--fqe-grid`` chose them."""
    settings = [fqe_setting(f, config) for f in (fits if "selection" in fits[0] else fits[:1])]
    shown = ", ".join(f"{lr:g}:{interval}" for lr, interval in settings)
    return f"{fits[0]['steps']} steps, {'chosen ' if 'selection' in fits[0] else ''}{shown}"


# config fields that say which seeds and methods a run ran and where its files went, not how a
# model was trained or scored: the folders of one setting's seeds may differ in them
_BOOKKEEPING = {"seeds", "methods", "out_dir", "reuse_dir", "progress", "training_logs"}
# the fields of the data and its truth, which every method reads
_DATA = {"env_id", "behaviour", "targets", "policy_dir", "episodes_per_policy", "max_steps", "data_seed",
         "true_value_episodes", "gamma", "eval_max_steps"}
# PCM-only fields: PAM has no encoder, decoder or action term
_PCM_ONLY = {"action_weight", "encoder_warmup", "embedding_dropout", "rollout_encoder", "action_stride"}


def settings(config: dict, kind: str) -> dict:
    """The fields of a run's ``config`` that shape method ``kind``'s estimates: the seeds of one
    setting must agree on them.

    Examples:
        >>> settings({"seeds": [0], "encoder_warmup": 0.6, "lr": 1e-3, "fqe_steps": 2500}, "PAM")
        {'lr': 0.001}
    """
    if kind == "FQE":
        return {k: v for k, v in config.items() if k in _DATA or k.startswith("fqe_")}
    unread = _BOOKKEEPING | (_PCM_ONLY if kind == "PAM" else set())
    return {k: v for k, v in config.items() if k not in unread and not k.startswith("fqe_")}


def rows(run: Path) -> list[dict]:
    """One record per method of a run, each measure a list over seeds."""
    results = json.loads((run / "results.json").read_text())
    truth = results["true_values"]
    longest = max(truth, key=lambda n: truth[n]["mean_length"])
    out = []
    for kind, by_seed in results["training"].items():
        seeds = list(by_seed)
        if any("train_cpu_s" not in by_seed[s] for s in seeds):
            raise SystemExit(f"{run}: no train_cpu_s for {kind} in results.json (a run made before the "
                             "benchmark kept it)")
        summary = results["summary"][kind]
        fqe = kind == "FQE"  # no model: fitted steps per target, no holdout, no imagined episodes
        out.append({
            "run": run.name, "method": kind, "targets": sorted(truth), "seeds": seeds, "folders": [run] * len(seeds),
            "settings": settings(results["config"], kind),
            "updates": _fqe_budget([by_seed[s] for s in seeds], results["config"]) if fqe else by_seed[seeds[0]]["updates"],
            "cpu_s": [by_seed[s]["train_cpu_s"] for s in seeds], "wall_s": [by_seed[s]["train_s"] for s in seeds],
            "holdout": None if fqe else [by_seed[s]["holdout_mse"] for s in seeds],
            "error": summary["absolute_error"]["per_seed"], "spearman": summary["rank_correlation"]["per_seed"],
            "regret": summary["regret@1"]["per_seed"],
            "longest": longest, "real_length": truth[longest]["mean_length"],
            "imagined_length": None if fqe else [results["estimate_details"][kind][s][longest]["mean_length"]
                                                 for s in seeds],
        })
    return out


_PER_SEED = ("seeds", "folders", "cpu_s", "wall_s", "holdout", "error", "spearman", "regret", "imagined_length")


def setting_rows(spec: str) -> list[dict]:
    """:func:`rows` of one setting whose seeds lie in the comma-separated folders of ``spec``."""
    merged: dict[str, dict] = {}
    for folder in folders(spec):
        for r in rows(folder):
            first = merged.setdefault(r["method"], r)
            if first is r:
                continue
            if r["updates"] != first["updates"] or r["targets"] != first["targets"]:
                raise SystemExit(f"{folder}: {r['method']} differs from {first['run']} in updates or targets: "
                                 "join only the seeds of one setting")
            shared = r["settings"].keys() & first["settings"].keys()  # a field newer than one run is not compared
            differ = sorted(k for k in shared if r["settings"][k] != first["settings"][k])
            if differ:
                raise SystemExit(f"{folder}: {r['method']} differs from {first['run']} in "
                                 + ", ".join(f"{k} ({first['settings'][k]!r} there, {r['settings'][k]!r} here)"
                                             for k in differ) + ": join only the seeds of one setting")
            if set(r["seeds"]) & set(first["seeds"]):
                raise SystemExit(f"{folder}: {r['method']} seeds {sorted(set(r['seeds']) & set(first['seeds']))} "
                                 f"are in {first['run']} too: each seed once")
            for key in _PER_SEED:
                first[key] = None if first[key] is None else first[key] + r[key]
    for r in merged.values():
        r["run"] = label(spec)
    return list(merged.values())


def optional(xs, fmt) -> str:
    return "-" if xs is None else cell(xs, fmt)


def plot(records: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for i, r in enumerate(r for r in records if r["method"] != "FQE"):  # FQE's diverged fits are off any scale
        marker = "o" if r["method"] == "PCM" else "s"
        ax.errorbar(np.mean(r["cpu_s"]), np.mean(r["error"]), xerr=sd(r["cpu_s"]), yerr=sd(r["error"]),
                    fmt=marker, color=f"C{i}", capsize=3, label=f"{r['run']} ({r['method']}, {r['updates']} updates)")
        ax.scatter(r["cpu_s"], r["error"], marker=marker, color=f"C{i}", s=12, alpha=0.5)
    ax.set(xlabel="training CPU-s per model", ylabel="normalised abs. error (targets)", ylim=(0, None))
    ax.legend(fontsize=8)
    save_figure(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="finished benchmark --out folders on the same targets "
                        "(DIR,DIR2: one setting's seeds in several folders)")
    parser.add_argument("--plot", type=Path, help="write the figure here")
    args = parser.parse_args()
    records = [r for spec in args.runs for r in setting_rows(spec)]
    if len({tuple(r["targets"]) for r in records}) > 1:
        raise SystemExit("the runs have different targets: compare runs made with --reuse of one run")
    r0 = records[0]
    print(f"\n| run | method | updates | training CPU-s | training wall-s | best holdout MSE | OPE abs. error "
          f"| Spearman | regret@1 | `{r0['longest']}` imagined steps (real {r0['real_length']:.0f}) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in records:
        print(f"| {r['run']} | {r['method']} | {r['updates']} | {cell(r['cpu_s'], '.0f')} | {cell(r['wall_s'], '.0f')} "
              f"| {optional(r['holdout'], '.4f')} | {cell(r['error'])} | {cell(r['spearman'])} | {cell(r['regret'])} "
              f"| {optional(r['imagined_length'], '.0f')} |")
    if args.plot:
        plot(records, args.plot)


if __name__ == "__main__":
    main()
