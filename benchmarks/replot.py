"""Redraw a finished ``torchrl-pcm benchmark`` run's estimates plot from its ``results.json``.

    PYTHONPATH=. python benchmarks/replot.py /tmp/cal/hopper_replay [--out docs/img/ope-hopper-replay.png]

The plot is the one the run drew (each method's estimate averaged over the seeds, their spread
as the error bar; one seed: that seed's estimates, without their rollout intervals), drawn with this checkout's
:func:`torchrl_pcm.reporting.plot_estimates`: for runs made before a change to the plot.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.reporting import plot_estimates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the benchmark's output folder (holds results.json)")
    parser.add_argument("--out", type=Path, default=None, help="the PNG to write (default RUN/estimates.png)")
    args = parser.parse_args()
    results = json.loads((args.run / "results.json").read_text())
    config, details = results["config"], results["estimate_details"]
    names = list(config["targets"])
    truth = {n: results["true_values"][n]["value"] for n in names}
    gamma, seeds = config["gamma"], [str(s) for s in config["seeds"]]
    plotted = {}
    for method, by_seed in details.items():
        values = {n: [by_seed[s][n]["value"] for s in seeds] for n in names}
        plotted[method] = {n: ValueEstimate.from_returns(n, v, [math.nan] * len(v), [0] * len(v), gamma)
                           for n, v in values.items()}
    many = f" (mean over {len(seeds)} seeds)" if len(seeds) > 1 else ""
    path = plot_estimates(truth, plotted, args.out or args.run / "estimates.png",
                          title=f"{config['env_id']}: held-out targets{many}")
    print(path)


if __name__ == "__main__":
    main()
