"""Tables and plots of value estimates, for people rather than programs; strict JSON output."""

from __future__ import annotations

import errno
import json
import math
import os
import uuid
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.evaluation.support import policy_yardstick


def json_safe(obj):
    """``obj`` with every non-finite float (NaN, +-inf) as ``None``, ready for strict JSON.

    Also turns tuples into lists and NumPy scalars and arrays into Python numbers and lists.
    JSON has no NaN: ``json.dumps`` writes a bare ``NaN`` that strict parsers (``jq``,
    JavaScript, ``json.loads(..., parse_constant=...)``) reject.

    Examples:
        >>> json_safe({"value": float("nan"), "ci": (1.0, float("inf")), "n": 3})
        {'value': None, 'ci': [1.0, None], 'n': 3}
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "tolist") and type(obj).__module__ == "numpy":  # NumPy scalar or array
        return json_safe(obj.tolist())
    return obj


def write_json(path: str | os.PathLike, payload, indent: int | None = 2) -> Path:
    """Write ``payload`` as strict JSON (non-finite floats as ``null``), atomically.

    The text goes to a temporary file beside ``path``, which is then renamed over it, so a
    failed write (a full disk) never leaves a truncated file. Files are created with the
    user's umask (``tempfile.mkstemp`` would make them ``0600``).

    Raises:
        IsADirectoryError: ``path`` is a directory.
        OSError: the write failed; the error names ``path``.
    """
    path = Path(path)
    text = json.dumps(json_safe(payload), indent=indent, allow_nan=False) + "\n"
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a directory, not a file", str(path))
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        if err.filename in (None, str(tmp)):
            raise OSError(err.errno, err.strerror or str(err), str(path)) from err
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def confidence_label(estimates) -> str:
    """The interval level of ``estimates`` as a column label: ``"95%"``, or ``"CI"`` if they differ."""
    levels = {round(float(e.confidence), 6) for e in estimates}
    return f"{100 * levels.pop():g}%" if len(levels) == 1 else "CI"


def interval(low: float | None, high: float | None, digits: int = 2) -> str:
    """``"[low, high]"`` with ``digits`` decimals; ``"-"`` when there is none (``None``)."""
    if low is None or high is None:
        return "-"
    return f"[{low:.{digits}f}, {high:.{digits}f}]"


def value_table(results: Mapping[str, ValueEstimate]) -> str:
    """A markdown table of value estimates (value, stderr, interval, undiscounted, length).

    When any estimate comes from an ensemble, the epistemic (model error) and total intervals
    follow the rollout interval (``-`` for single-model rows); when any has a
    ``support_distance``, a last column gives it.

    Examples:
        >>> est = ValueEstimate.from_returns("pi", [1.0, 3.0], [2.0, 4.0], [10, 10], gamma=0.99)
        >>> print(value_table({"pi": est}).splitlines()[2])
        | pi | 2.00 | 1.00 | [1.00, 3.00] | 3.00 | 10.0 |
        >>> ens = ValueEstimate.from_returns("pi", [1.0, 3.0, 2.0, 4.0], [0.0] * 4, [10] * 4, gamma=0.99,
        ...                                  members=[0, 0, 1, 1])
        >>> print(value_table({"pi": ens}).splitlines()[0])
        | policy | value | stderr | 95% interval | 95% epistemic | 95% total | undiscounted | mean length |
    """
    level = confidence_label(results.values()) if results else "95%"
    ensemble = any(r.member_values is not None for r in results.values())
    support = any(r.support_distance is not None for r in results.values())
    extra = f" {level} epistemic | {level} total |" if ensemble else ""
    lines = [f"| policy | value | stderr | {level} interval |{extra} undiscounted | mean length |"
             + (" support |" if support else ""),
             "|---|---|---|---|" + ("---|---|" if ensemble else "") + "---|---|" + ("---|" if support else "")]
    for name, r in results.items():
        cells = f" {interval(r.epistemic_low, r.epistemic_high)} | {interval(r.total_low, r.total_high)} |" \
            if ensemble else ""
        far = (" - |" if r.support_distance is None else f" {r.support_distance:.2f} |") if support else ""
        lines.append(f"| {name} | {r.value:.2f} | {r.stderr:.2f} | {interval(r.ci_low, r.ci_high)} |{cells} "
                     f"{r.undiscounted:.2f} | {r.mean_length:.1f} |{far}")
    return "\n".join(lines)


def benchmark_table(results: Mapping) -> str:
    """Markdown tables of a benchmark's results (:func:`torchrl_pcm.benchmark.run_benchmark`).

    First one row per target policy: its true value and each method's estimate, then one row
    per method with its metrics. With one seed every cell is ``value ± std``: the estimate's
    standard error over rollouts, the metric's bootstrap std over policies. With several, the
    estimates are ``mean ± std over seeds`` and the metrics
    ``mean ± std over seeds [bootstrap std over policies]``.

    Examples:
        >>> t = {n: {"value": v, "stderr": 0.5} for n, v in [("a", 1.0), ("b", 2.0)]}
        >>> est = {"PCM": {0: {"a": {"value": 1.5, "stderr": 0.1}, "b": {"value": 2.5, "stderr": 0.2}}}}
        >>> m = {"PCM": {0: {"absolute_error": 0.5, "absolute_error_std": 0.0, "rank_correlation": 1.0,
        ...                  "rank_correlation_std": 0.0, "regret@1": 0.0, "regret@1_std": 0.0}}}
        >>> print(benchmark_table({"true_values": t, "estimate_details": est, "metrics": m}))
        | policy | true value | PCM estimate |
        |---|---|---|
        | a | 1.0 ± 0.5 | 1.5 ± 0.1 |
        | b | 2.0 ± 0.5 | 2.5 ± 0.2 |
        <BLANKLINE>
        | model | absolute error | rank correlation | regret@1 |
        |---|---|---|---|
        | PCM | 0.500 ± 0.000 | 1.000 ± 0.000 | 0.000 ± 0.000 |
    """
    metrics = ("absolute_error", "rank_correlation", "regret@1")
    details = results["estimate_details"]
    methods = list(details)
    truth = results["true_values"]
    names = list(truth)
    lines = []
    if all(len(by_seed) == 1 for by_seed in details.values()):
        est = {m: next(iter(details[m].values())) for m in methods}
        lines += ["| policy | true value | " + " | ".join(f"{m} estimate" for m in methods) + " |",
                  "|---|---|" + "---|" * len(methods)]
        for n in names:
            cells = " | ".join(f"{est[m][n]['value']:.1f} ± {est[m][n]['stderr']:.1f}" for m in methods)
            lines.append(f"| {n} | {truth[n]['value']:.1f} ± {truth[n]['stderr']:.1f} | {cells} |")
        lines += ["", "| model | absolute error | rank correlation | regret@1 |", "|---|---|---|---|"]
        for m in methods:
            s = next(iter(results["metrics"][m].values()))
            lines.append(f"| {m} | " + " | ".join(f"{s[k]:.3f} ± {s[k + '_std']:.3f}" for k in metrics) + " |")
        return "\n".join(lines + _length_table(truth, details) + _support_table(results))
    lines += ["| policy | true value | " + " | ".join(f"{m} (mean ± std over seeds)" for m in methods) + " |",
              "|---|---|" + "---|" * len(methods)]
    for n in names:
        cells = []
        for m in methods:
            vals = [by_name[n]["value"] for by_name in details[m].values()]
            cells.append(f"{np.mean(vals):.1f} ± {np.std(vals, ddof=1) if len(vals) > 1 else 0.0:.1f}")
        lines.append(f"| {n} | {truth[n]['value']:.1f} ± {truth[n]['stderr']:.1f} | " + " | ".join(cells) + " |")
    lines += ["", "| method | normalised abs. error | Spearman | regret@1 |", "|---|---|---|---|"]
    for m in methods:
        s = results["summary"][m]
        cells = [f"{s[k]['mean']:.3f} ± {s[k]['seed_std']:.3f} [{s[k]['bootstrap_std']:.3f}]" for k in metrics]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    calibrated = [m for m in methods if "member_absolute_error" in results["summary"][m].get("calibration", {})]
    if calibrated:
        level = f"{100 * results['config'].get('confidence', 0.9):g}%"
        lines += ["", f"| method | coverage of the {level} total interval | mean width / value range | "
                      "members' own abs. error | members' error correlation |", "|---|---|---|---|---|"]
        for m in calibrated:
            cal = results["summary"][m]["calibration"]
            lines.append(f"| {m} | {cal['coverage']:.2f} ({', '.join(f'{x:.2f}' for x in cal['coverage_per_seed'])}) "
                         f"| {cal['width']:.2f} | {cal['member_absolute_error']:.3f} | "
                         f"{cal['member_error_correlation']:.2f} |")
    return "\n".join(lines + _length_table(truth, details) + _support_table(results))


def _per_target_means(details: Mapping, names: list, key: str, present) -> dict[str, dict[str, float]]:
    """``{method: {target: mean over seeds of key}}``, methods whose every value passes ``present``."""
    return {m: {n: float(np.mean([by_name[n][key] for by_name in by_seed.values()])) for n in names}
            for m, by_seed in details.items()
            if all(present(by_name[n].get(key)) for by_name in by_seed.values() for n in names)}


def _support_table(results: Mapping) -> list[str]:
    """Each rollout method's imagined states' median distance to the data per target (mean over
    seeds), beside the data's own held-out episodes', as lines; none for runs without them."""
    names = list(results["true_values"])
    means = _per_target_means(results["estimate_details"], names, "support_distance", lambda d: d is not None)
    yardstick, by_policy = (results.get("dataset", {}).get(k) for k in ("heldout_support_distance",
                                                                       "heldout_policy_support_distances"))
    if not means or yardstick is None:
        return []
    policies = f"; a held-out behaviour policy's: {policy_yardstick(by_policy):.2f}" if by_policy else ""
    lines = ["", f"Imagined states' median distance to the nearest data state, in the data's standard deviations "
                 f"(the data's own held-out episodes: {yardstick:.2f}{policies}; far beyond it the model extrapolates):",
             "", "| policy | " + " | ".join(f"{m} support" for m in means) + " |", "|---|" + "---|" * len(means)]
    return lines + [f"| {n} | " + " | ".join(f"{means[m][n]:.2f}" for m in means) + " |" for n in names]


def _length_table(truth: Mapping, details: Mapping) -> list[str]:
    """Real against imagined mean episode lengths per target (rollout methods only), as lines.

    Imagined episodes that end far earlier than real ones point at compounding model error
    reaching the termination rule (terminating tasks such as Hopper).
    """
    names = list(truth)
    means = _per_target_means(details, names, "mean_length", lambda length: (length or 0) > 0)
    if not means or any("mean_length" not in truth[n] for n in names):
        return []
    lines = ["", "| policy | real episode length | " + " | ".join(f"{m} imagined length" for m in means) + " |",
             "|---|---|" + "---|" * len(means)]
    for n in names:
        lines.append(f"| {n} | {truth[n]['mean_length']:.0f} | " + " | ".join(f"{means[m][n]:.0f}" for m in means) + " |")
    return lines


_MARKERS = "osD^vP*X"
_CARET_UP, _CARET_DOWN = 10, 11  # matplotlib's CARETUPBASE / CARETDOWNBASE: off-scale estimates


def estimates_figure(true_values: Mapping[str, float],
                     estimates: Mapping[str, Mapping[str, ValueEstimate]],
                     title: str = "Estimated vs true value"):
    """The figure :func:`plot_estimates` saves (a ``matplotlib.figure.Figure``, no pyplot state).

    Every policy gets a number: each of its points is labelled with that number (placed so that
    no two labels overlap and each is nearest its own point, else joined to it by a leader
    line), its points (one per model, all at its true value) are joined by a grey line that
    starts at the identity line (the truth), and a key beside the axes lists number, name, true
    value and every model's estimate. Points whose estimate is not finite are left out of the axes but listed in the key.
    An estimate further from the true values than their own range (a diverged FQE fit can be
    off by 1e8) would squash every other point into one spot: it is drawn as a caret at the
    edge of the axes instead (pointing the way it is off), its value in the key.

    Examples:
        >>> est = ValueEstimate.from_returns("pi", [1.0, 3.0], [2.0, 4.0], [10, 10], gamma=0.99)
        >>> fig = estimates_figure({"pi": 1.5}, {"PCM": {"pi": est}})
        >>> [t.get_text() for t in fig.axes[0].texts]
        ['1']
    """
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    names = list(true_values)
    models = list(estimates)
    n = len(names)
    fig = Figure(figsize=(9.5, max(5.0, 1.6 + 0.2 * n)))
    ax, key_ax = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.4, 1.0]})
    colors = [f"C{i % 10}" for i in range(len(models))]
    finite = [v for v in true_values.values() if math.isfinite(v)]
    floor, ceiling = _drawn_range(finite)
    off_scale = False
    points = []  # (label, x, y, colour, left first)
    for i, name in enumerate(names, start=1):
        x = true_values[name]
        ys = [min(max(estimates[m][name].value, floor), ceiling) for m in models]
        span = [v for v in (x, *ys) if math.isfinite(v)]
        if math.isfinite(x) and len(span) > 1:
            ax.plot([x, x], [min(span), max(span)], color="0.6", lw=1, zorder=1)
        for j, model in enumerate(models):
            r = estimates[model][name]
            if not (math.isfinite(x) and math.isfinite(r.value)):
                continue
            if not floor <= r.value <= ceiling:
                off_scale = True
                edge = ys[j]  # clamped to the drawn range above
                finite.append(edge)
                ax.plot([x], [edge], marker=_CARET_UP if r.value > ceiling else _CARET_DOWN, color=colors[j],
                        ls="none", markersize=9, zorder=3)
                points.append((str(i), x, edge, colors[j], j % 2 == 1))
                continue
            finite.append(r.value)
            ci_low, ci_high = r.interval()  # an ensemble's total interval, else the rollout CI
            low = r.value - ci_low if math.isfinite(ci_low) else 0.0
            high = ci_high - r.value if math.isfinite(ci_high) else 0.0
            ax.errorbar([x], [r.value], yerr=[[max(low, 0.0)], [max(high, 0.0)]],
                        fmt=_MARKERS[j % len(_MARKERS)], color=colors[j], capsize=3, zorder=3)
            # first choice: odd models label to the left, so coinciding points keep both labels
            points.append((str(i), x, r.value, colors[j], j % 2 == 1))
    lo, hi = (min(finite), max(finite)) if finite else (0.0, 1.0)
    pad = 0.05 * (hi - lo or 1.0)
    ax.plot([lo - pad, hi + pad], [lo - pad, hi + pad], "k--", lw=1, zorder=0)
    # the legend: one entry per model, the identity line and the joining line
    handles = [Line2D([], [], marker=_MARKERS[j % len(_MARKERS)], color=colors[j], ls="none", label=m)
               for j, m in enumerate(models)]
    handles += [Line2D([], [], color="k", ls="--", lw=1, label="estimate = truth"),
                Line2D([], [], color="0.6", lw=1, label="one policy (number in the key)")]
    if off_scale:
        handles.append(Line2D([], [], marker=_CARET_UP, color="0.4", ls="none", markersize=9,
                              label="off the scale (value in the key)"))
    ax.legend(handles=handles, fontsize=8, loc="best")
    ax.set_xlabel("true value (simulator)")
    ax.set_ylabel("estimated value (model)")
    ax.set_title(title)

    width = max([len(name) for name in names] + [6])
    header = f"{'#':>2}  {'policy':<{width}}  {'true':>8}" + "".join(f"  {m[:8]:>8}" for m in models)
    rows = [f"{i:>2}  {name:<{width}}  {true_values[name]:>8.1f}"
            + "".join(f"  {estimates[m][name].value:>8.1f}" for m in models)
            for i, name in enumerate(names, start=1)]
    key_ax.axis("off")
    key_ax.text(0.0, 1.0, "\n".join([header, *rows]), transform=key_ax.transAxes, va="top", ha="left",
                family="monospace", fontsize=max(5.0, min(8.0, 520.0 / (len(header) + 8))))
    fig.tight_layout()
    ax.set_xlim(ax.get_xlim())  # freeze the limits: the labels are placed in display space
    ax.set_ylim(ax.get_ylim())
    _place_labels(fig, ax, points)
    return fig


def _drawn_range(true_values: list[float]) -> tuple[float, float]:
    """Estimates are drawn inside the true values' range widened by that range on each side."""
    if not true_values:
        return -math.inf, math.inf
    lo, hi = min(true_values), max(true_values)
    width = hi - lo or max(abs(hi), 1.0)
    return lo - width, hi + width


def _place_labels(fig, ax, points, fontsize: float = 8.0) -> None:
    """Annotate each point with its label where the label is unambiguous.

    Greedy, in display space (points): try positions around the point, nearest first, and keep
    the first whose box stays inside the axes, overlaps no marker and no label placed before,
    and whose centre is closer to its own point than to any other. When no position passes, the
    first free one far enough out is used with a leader line to the point; labels further out
    than a marker's width always get one.
    """
    to_pt = 72.0 / fig.dpi
    xy = [tuple(v * to_pt for v in ax.transData.transform((x, y))) for _, x, y, _, _ in points]
    left, bottom, right, top = (v * to_pt for v in ax.bbox.extents)
    markers = [(px - 4.0, py - 4.0, px + 4.0, py + 4.0) for px, py in xy]
    placed: list[tuple[float, float, float, float]] = []

    def overlaps(a, b):
        return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]

    for k, (text, x, y, color, left_first) in enumerate(points):
        px, py = xy[k]
        w, h = 0.62 * fontsize * len(text) + 2.0, fontsize + 2.0
        directions = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, 1), (1, -1), (-1, -1)]
        if left_first:
            directions = [(-dx, dy) for dx, dy in directions]
        chosen = fallback = None
        for radius in (4.0, 8.0, 13.0, 19.0, 27.0, 37.0):
            for dx, dy in directions:
                norm = math.hypot(dx, dy)
                cx, cy = px + dx / norm * (radius + w / 2), py + dy / norm * (radius + h / 2)
                box = (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
                if box[0] < left or box[2] > right or box[1] < bottom or box[3] > top:
                    continue
                if any(overlaps(box, b) for b in placed + markers):
                    continue
                own = math.hypot(px - cx, py - cy)
                if all(math.hypot(qx - cx, qy - cy) >= own - 0.5 for qx, qy in xy):
                    chosen = (cx, cy, box, radius)
                    break
                if fallback is None and radius >= 8.0:
                    fallback = (cx, cy, box, radius)
            if chosen:
                break
        leader = chosen is None or chosen[3] > 8.0
        cx, cy, box, _ = chosen or fallback or (px + 4.0 + w / 2, py, (0.0, 0.0, 0.0, 0.0), 4.0)
        placed.append(box)
        ax.annotate(text, (x, y), xytext=(cx - px, cy - py), textcoords="offset points",
                    ha="center", va="center", fontsize=fontsize, color=color, fontweight="bold",
                    zorder=4, annotation_clip=False,
                    arrowprops=dict(arrowstyle="-", color=color, lw=0.6, shrinkA=0.0, shrinkB=3.0)
                    if leader else None)


def plot_estimates(true_values: Mapping[str, float], estimates: Mapping[str, Mapping[str, ValueEstimate]],
                   path: str | Path, title: str = "Estimated vs true value") -> Path:
    """Scatter of estimated against true value with the identity line, written as a PNG.

    One colour and marker per model; every point carries its policy's number, the points of one
    policy are joined by a line, and a key lists the numbers (see :func:`estimates_figure`).

    Args:
        true_values: policy name -> true value.
        estimates: model name (e.g. ``"PCM"``) -> policy name -> :class:`ValueEstimate`.
        path: the PNG to write.
        title: the axes title.
    """
    missing = sorted({n for results in estimates.values() for n in true_values if n not in results})
    if missing:
        raise ValueError(f"plot_estimates: no estimate for {missing}")
    fig = estimates_figure(true_values, estimates, title=title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path
