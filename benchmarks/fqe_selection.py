"""How well FQE's data-only settings check predicts its error on the targets.

    PYTHONPATH=. python benchmarks/fqe_selection.py /tmp/fqe/hopper-grid /tmp/cal/hopper-fqe /tmp/fqe/hopper-fixed-*

The first folder is a ``torchrl-pcm benchmark --methods FQE --fqe-grid ...`` run: per seed, each
candidate's error on the behaviour policies' values in the data (what chose its settings) and
the targets' error of the chosen one. The other folders are FQE runs at one fixed setting each
(a single ``--fqe-grid`` candidate, or the defaults), on the same data, truth and seeds: they
give every candidate's error on the targets, which no choice may look at. One row per
candidate: both errors (mean ± std over seeds), how often the check chose it, and whether its
fits diverged (normalised error above 1). The last lines give the rank correlation, within
each seed, of the two errors over the candidates, and how the chosen settings did against the
best candidate in hindsight. ``--plot`` draws one against the other, a point per candidate and
seed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmarks._tables import cell, fqe_setting, save_figure
from torchrl_pcm.metrics import rank_correlation


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("grid", type=Path, help="the --fqe-grid run")
    parser.add_argument("fixed", type=Path, nargs="+", help="FQE runs at one fixed setting each")
    parser.add_argument("--plot", type=Path, help="write the figure here")
    args = parser.parse_args()
    grid = json.loads((args.grid / "results.json").read_text())
    seeds = sorted(grid["training"]["FQE"], key=int)
    chosen = {s: fqe_setting(grid["training"]["FQE"][s], grid["config"]) for s in seeds}
    behaviour = {}  # candidate -> per-seed behaviour-value error
    for s in seeds:
        for score in grid["training"]["FQE"][s]["selection"]:
            behaviour.setdefault(fqe_setting(score, grid["config"]), []).append(score["absolute_error"])
    targets, diverged = {}, {}  # candidate -> per-seed target error; seeds with a diverged fit
    for run in args.fixed:
        res = json.loads((run / "results.json").read_text())
        if sorted(res["training"]["FQE"], key=int) != seeds or res["true_values"] != grid["true_values"]:
            raise SystemExit(f"{run}: not the grid run's seeds and true values (run both with --reuse on one folder)")
        key = fqe_setting(res["training"]["FQE"][seeds[0]], res["config"])
        targets[key] = res["summary"]["FQE"]["absolute_error"]["per_seed"]
        diverged[key] = sum(e > 1.0 for e in targets[key])  # normalised error above 1: off the values' range
    print("| lr : target update interval | behaviour-value error (chooses) | target error (only scores) "
          "| chosen in seeds | seeds with error > 1 |")
    print("|---|---|---|---|---|")
    for key in sorted(behaviour):
        target = cell(targets[key]) if key in targets else "-"
        times = sum(chosen[s] == key for s in seeds)
        print(f"| {key[0]:g} : {key[1]} | {cell(behaviour[key])} | {target} | {times} of {len(seeds)} | "
              f"{diverged.get(key, '-')} |")
    picked = grid["summary"]["FQE"]["absolute_error"]["per_seed"]
    complete = [k for k in behaviour if k in targets]
    if len(complete) > 2:
        within = [rank_correlation([behaviour[k][i] for k in complete], [targets[k][i] for k in complete])
                  for i in range(len(seeds))]
        print(f"\nrank correlation of the two errors over the candidates, per seed: "
              f"{', '.join(f'{r:.2f}' for r in within)}")
    if complete:
        best = min(complete, key=lambda k: np.mean(targets[k]))
        print(f"chosen per seed: {cell(picked)}; best single setting in hindsight {best[0]:g} : {best[1]} "
              f"{cell(targets[best])}")
    if args.plot:
        _plot(behaviour, targets, chosen, seeds, args.plot, title=grid["config"]["env_id"])


def _plot(behaviour: dict, targets: dict, chosen: dict, seeds: list, path: Path, title: str) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for j, key in enumerate(k for k in sorted(behaviour) if k in targets):
        ax.scatter(behaviour[key], targets[key], color=f"C{j}", label=f"lr {key[0]:g}, every {key[1]}")
        picked = [i for i, s in enumerate(seeds) if chosen[s] == key]
        ax.scatter([behaviour[key][i] for i in picked], [targets[key][i] for i in picked], s=160,
                   facecolors="none", edgecolors="k")
    ax.set(xlabel="error on the behaviour policies' values (chooses)", ylabel="error on the targets (only scores)",
           xscale="log", yscale="log", title=f"{title}: FQE settings, a point per seed (circled: chosen)")
    ax.legend(fontsize=8)
    save_figure(fig, path)


if __name__ == "__main__":
    main()
