"""Tables and plots of value estimates, for people rather than programs."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from torchrl_pcm.evaluation.results import ValueEstimate


def value_table(results: Mapping[str, ValueEstimate]) -> str:
    """A markdown table of value estimates (value, stderr, interval, undiscounted, length).

    Examples:
        >>> est = ValueEstimate.from_returns("pi", [1.0, 3.0], [2.0, 4.0], [10, 10], gamma=0.99)
        >>> print(value_table({"pi": est}).splitlines()[2])
        | pi | 2.00 | 1.00 | [1.00, 3.00] | 3.00 | 10.0 |
    """
    lines = ["| policy | value | stderr | 95% interval | undiscounted | mean length |",
             "|---|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r.value:.2f} | {r.stderr:.2f} | [{r.ci_low:.2f}, {r.ci_high:.2f}] "
                     f"| {r.undiscounted:.2f} | {r.mean_length:.1f} |")
    return "\n".join(lines)


def plot_estimates(true_values: Mapping[str, float], estimates: Mapping[str, Mapping[str, ValueEstimate]],
                   path: str | Path, title: str = "Estimated vs true value") -> Path:
    """Scatter of estimated against true value, one colour per model, with the identity line.

    Args:
        true_values: policy name -> true value.
        estimates: model name (e.g. ``"PCM"``) -> policy name -> :class:`ValueEstimate`.
        path: the PNG to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5))
    names = list(true_values)
    xs = [true_values[n] for n in names]
    lo, hi = min(xs), max(xs)
    for model_name, results in estimates.items():
        ys = [results[n].value for n in names]
        err = [[results[n].value - results[n].ci_low for n in names],
               [results[n].ci_high - results[n].value for n in names]]
        ax.errorbar(xs, ys, yerr=err, fmt="o", capsize=3, label=model_name)
        lo, hi = min(lo, *ys), max(hi, *ys)
    pad = 0.05 * (hi - lo or 1.0)
    ax.plot([lo - pad, hi + pad], [lo - pad, hi + pad], "k--", lw=1, label="estimate = truth")
    for n, x in zip(names, xs):
        ax.annotate(n, (x, true_values[n]), fontsize=7, alpha=0.7, xytext=(3, -9), textcoords="offset points")
    ax.set_xlabel("true value (simulator)")
    ax.set_ylabel("estimated value (model)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
