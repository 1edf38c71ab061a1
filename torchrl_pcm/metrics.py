"""Off-policy evaluation metrics over a set of policies (DOPE conventions).

Given true values ``V`` and estimates ``W`` of the same policies (same order):

- :func:`absolute_error`: normalise both with the *true* range,
  ``v = (V - min V) / (max V - min V)``, ``w = (W - min V) / (max V - min V)``, and return
  ``mean |w - v|``; :func:`normalised_errors` gives each policy's signed ``w - v``.
- :func:`rank_correlation`: Spearman correlation of ``(V, W)`` (:func:`scipy.stats.spearmanr`,
  average ranks for ties). :func:`pearson_correlation` is offered separately and never under
  the rank-correlation name.
- :func:`regret_at_k`: ``max_i v_i - max_{j in top-k by W} v_j`` on the normalised true values.
  Ties in ``W`` are broken pessimistically by default (see :func:`regret_at_k`).
- :func:`bootstrap_metric`: mean and std of a metric over bootstrap resamples of the policies.
- :func:`summarize`: all of the above in one flat dict.
- :func:`calibration`: how honest a method's intervals are over seeds (coverage, width) and,
  for ensembles, the members' own error and how correlated their errors are.

Every metric is called as ``f(true_values, estimates)`` with 1-D sequences, numpy arrays or
torch tensors (any dtype/device; computed in float64 on the CPU).

Degenerate inputs raise :class:`DegenerateMetricError` (a ``ValueError``): constant true values
(every metric normalises by or correlates with them) and, for the two correlations, constant
estimates. :func:`bootstrap_metric` skips resamples that raise it; :func:`summarize` reports
``nan`` for a correlation whose full-sample value is degenerate.
"""

from __future__ import annotations

import inspect
import math
import warnings
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from scipy import stats

if TYPE_CHECKING:  # an annotation only: the metrics take any sequences and need no evaluation code
    from torchrl_pcm.evaluation.results import ValueEstimate

__all__ = [
    "DegenerateMetricError",
    "absolute_error",
    "bootstrap_metric",
    "calibration",
    "normalised_errors",
    "pearson_correlation",
    "rank_correlation",
    "regret_at_k",
    "summarize",
]

ArrayLike = Sequence[float] | np.ndarray | torch.Tensor

_TIES = ("pessimistic", "optimistic", "first")


class DegenerateMetricError(ValueError):
    """The metric is undefined for these inputs (constant true values or constant estimates).

    Examples:
        >>> try:
        ...     absolute_error([1.0, 1.0], [0.0, 2.0])
        ... except DegenerateMetricError as err:
        ...     print(type(err).__name__)
        DegenerateMetricError
    """


def _to_numpy(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        arr = x.detach().to("cpu", torch.float64).numpy()
    else:
        try:
            arr = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise TypeError(
                f"{name} must be a sequence of numbers, got {type(x).__name__}"
            ) from err
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D (one value per policy), got shape {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ValueError(
            f"{name} must be finite; non-finite value {arr[bad[0]]} at index {int(bad[0])}"
            + (f" (and {bad.size - 1} more)" if bad.size > 1 else "")
        )
    return arr


def _validate(true_values: ArrayLike, estimates: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    v = _to_numpy(true_values, "true_values")
    w = _to_numpy(estimates, "estimates")
    if v.shape != w.shape:
        raise ValueError(
            f"true_values and estimates must have the same length, got {v.shape[0]} and {w.shape[0]}"
        )
    if v.shape[0] < 2:
        raise ValueError(f"need at least 2 policies, got {v.shape[0]}")
    if np.ptp(v) == 0:
        raise DegenerateMetricError(
            f"true_values are constant (all {float(v[0])!r}): the true range is zero, so normalised "
            "metrics and correlations are undefined"
        )
    return v, w


def _normalise(v: np.ndarray, w: np.ndarray, value_range=None) -> tuple[np.ndarray, np.ndarray]:
    low, high = (v.min(), v.max()) if value_range is None else map(float, value_range)
    if not high > low:
        raise ValueError(f"value_range must have high > low, got {value_range!r}")
    span = high - low
    return (v - low) / span, (w - low) / span


def normalised_errors(true_values: ArrayLike, estimates: ArrayLike, value_range=None) -> np.ndarray:
    """Each policy's signed error ``w - v`` in units of the true range (overestimates positive);
    arguments as :func:`absolute_error`'s.

    Examples:
        >>> normalised_errors([0.0, 10.0, 20.0], [5.0, 10.0, 15.0]).tolist()
        [0.25, 0.0, -0.25]
    """
    v, w = _validate(true_values, estimates)
    vn, wn = _normalise(v, w, value_range)
    return wn - vn


def absolute_error(true_values: ArrayLike, estimates: ArrayLike, value_range=None) -> float:
    """Normalised absolute error: ``mean |w - v|`` of :func:`normalised_errors` (true-range units).

    Args:
        true_values: true value of each policy, shape ``[n]``, ``n >= 2``, not all equal.
        estimates: estimated value of each policy, shape ``[n]``.
        value_range: ``(min V, max V)`` to normalise with instead of these values' own range
            (:func:`bootstrap_metric` passes the full policy set's range).

    Returns:
        The mean absolute error in units of ``max V - min V``.

    Examples:
        >>> absolute_error([0.0, 10.0, 20.0], [5.0, 10.0, 15.0])  # (5 + 0 + 5) / 20 / 3
        0.16666666666666666
    """
    return float(np.mean(np.abs(normalised_errors(true_values, estimates, value_range))))


def _correlation(true_values, estimates, fn, label: str) -> float:
    v, w = _validate(true_values, estimates)
    if np.ptp(w) == 0:
        raise DegenerateMetricError(
            f"estimates are constant (all {float(w[0])!r}): {label} correlation is undefined"
        )
    return float(fn(v, w)[0])


def rank_correlation(true_values: ArrayLike, estimates: ArrayLike) -> float:
    """Spearman rank correlation of true values and estimates (ties get average ranks).

    Args:
        true_values: true value of each policy, shape ``[n]``, not all equal.
        estimates: estimated value of each policy, shape ``[n]``, not all equal.

    Returns:
        A correlation in ``[-1, 1]``.

    Examples:
        >>> rank_correlation([1.0, 2.0, 3.0], [10.0, 30.0, 20.0])  # 1 - 6 * 2 / (3 * 8)
        0.5
    """
    return _correlation(true_values, estimates, stats.spearmanr, "Spearman")


def pearson_correlation(true_values: ArrayLike, estimates: ArrayLike) -> float:
    """Pearson (linear) correlation of true values and estimates.

    Not a rank correlation: use :func:`rank_correlation` for DOPE's "rank correlation".

    Args:
        true_values: true value of each policy, shape ``[n]``, not all equal.
        estimates: estimated value of each policy, shape ``[n]``, not all equal.

    Returns:
        A correlation in ``[-1, 1]``.

    Examples:
        >>> round(pearson_correlation([1.0, 2.0, 3.0], [2.0, 4.0, 7.0]), 4)
        0.9934
    """
    return _correlation(true_values, estimates, stats.pearsonr, "Pearson")


def regret_at_k(
    true_values: ArrayLike, estimates: ArrayLike, k: int = 1, ties: str = "pessimistic",
    value_range=None,
) -> float:
    """Normalised regret@k: ``max_i v_i - max_{j in top-k by estimate} v_j``.

    ``v`` is the true value scaled to ``[0, 1]`` by the true range, so the result is in
    ``[0, 1]`` (0: the best policy is among the top ``k`` by estimate).

    Args:
        true_values: true value of each policy, shape ``[n]``, not all equal.
        estimates: estimated value of each policy, shape ``[n]``.
        k: how many top-estimated policies are selected, ``1 <= k <= n``.
        ties: how policies with equal estimates are ordered when choosing the top ``k``:
            ``"pessimistic"`` (default: worst true value first, the largest regret any tie
            order could give), ``"optimistic"`` (best true value first) or ``"first"``
            (lower index first).
        value_range: ``(min V, max V)`` to normalise with instead of these values' own range.

    Returns:
        The regret as a fraction of the true range.

    Examples:
        The best policy is index 2 (v = 1); the top-1 by estimate is index 1 (v = 0.5):

        >>> regret_at_k([0.0, 5.0, 10.0], [1.0, 3.0, 2.0])
        0.5
        >>> regret_at_k([0.0, 5.0, 10.0], [1.0, 3.0, 2.0], k=2)
        0.0
    """
    v, w = _validate(true_values, estimates)
    n = v.shape[0]
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= n:
        raise ValueError(f"k must be an integer in [1, {n}] (number of policies), got {k!r}")
    if ties not in _TIES:
        raise ValueError(f"ties must be one of {_TIES}, got {ties!r}")
    vn, _ = _normalise(v, w, value_range)
    # np.lexsort sorts by the last key first: estimate descending, then the tie key.
    secondary = {"pessimistic": vn, "optimistic": -vn, "first": np.arange(n)}[ties]
    order = np.lexsort((secondary, -w))
    return float(vn.max() - vn[order[:k]].max())


def bootstrap_metric(
    metric: Callable[..., float],
    true_values: ArrayLike,
    estimates: ArrayLike,
    n_resamples: int = 1000,
    seed: int = 0,
    **kwargs: Any,
) -> tuple[float, float]:
    """Bootstrap a metric over policies: resample policy indices with replacement.

    Each resample draws ``n`` indices (``n`` = number of policies) with replacement and
    evaluates ``metric(true_values[idx], estimates[idx], **kwargs)``. Metrics that normalise
    (those taking ``value_range``) use the full policy set's true range, so a resample that
    happens to draw near-equal policies does not blow the normalised error up. Resamples on which the metric is undefined (it raises
    :class:`DegenerateMetricError`: constant true values, e.g. one policy drawn ``n`` times, or
    constant estimates for a correlation) are skipped. A ``RuntimeWarning`` is issued when more
    than half are skipped.

    Args:
        metric: e.g. :func:`absolute_error`; called as ``metric(true, est, **kwargs)``.
        true_values: true value of each policy, shape ``[n]``.
        estimates: estimated value of each policy, shape ``[n]``.
        n_resamples: number of bootstrap resamples (>= 2).
        seed: seed of the numpy generator drawing the indices.
        **kwargs: passed to ``metric`` (e.g. ``k=2`` for :func:`regret_at_k`).

    Returns:
        ``(mean, std)`` over the valid resamples (``std`` with ``ddof=1``).

    Raises:
        ValueError: invalid inputs, or fewer than 2 valid resamples.

    Examples:
        >>> mean, std = bootstrap_metric(absolute_error, [0.0, 1.0, 2.0, 3.0], [0.5, 1.0, 2.5, 3.0])
        >>> 0.0 < mean < 0.5 and std > 0.0
        True
    """
    v, w = _validate(true_values, estimates)
    if (
        isinstance(n_resamples, bool)
        or not isinstance(n_resamples, (int, np.integer))
        or n_resamples < 2
    ):
        raise ValueError(f"n_resamples must be an integer >= 2, got {n_resamples!r}")
    rng = np.random.default_rng(seed)
    n = v.shape[0]
    indices = rng.integers(0, n, size=(n_resamples, n))
    if "value_range" in inspect.signature(metric).parameters and "value_range" not in kwargs:
        kwargs = {**kwargs, "value_range": (float(v.min()), float(v.max()))}
    values = []
    for idx in indices:
        try:
            values.append(metric(v[idx], w[idx], **kwargs))
        except DegenerateMetricError:
            continue
    name = getattr(metric, "__name__", repr(metric))
    if len(values) < 2:
        raise ValueError(
            f"bootstrap of {name}: only {len(values)} of {n_resamples} resamples were "
            f"non-degenerate ({n} policies); need at least 2"
        )
    if len(values) < n_resamples / 2:
        warnings.warn(
            f"bootstrap of {name}: {n_resamples - len(values)} of {n_resamples} resamples were "
            "degenerate (constant true values or estimates) and skipped",
            RuntimeWarning,
            stacklevel=2,
        )
    arr = np.asarray(values, dtype=np.float64)
    return float(arr.mean()), float(arr.std(ddof=1))


def summarize(
    true_values: ArrayLike,
    estimates: ArrayLike,
    k: int | Sequence[int] = 1,
    n_resamples: int = 1000,
    seed: int = 0,
) -> dict[str, float]:
    """All metrics with their bootstrap standard deviation, as a flat dict.

    Keys: ``absolute_error``, ``rank_correlation``, ``pearson_correlation``, ``regret@<k>`` for
    each ``k`` (full-sample values), each with a ``<name>_std`` (bootstrap std over policies,
    see :func:`bootstrap_metric`), plus ``num_policies``. A correlation that is undefined on the
    full sample (constant estimates) is reported as ``nan`` with ``nan`` std.

    Args:
        true_values: true value of each policy, shape ``[n]``, not all equal.
        estimates: estimated value of each policy, shape ``[n]``.
        k: one ``k`` or several for regret@k.
        n_resamples: bootstrap resamples per metric.
        seed: bootstrap seed (the same resampled indices are used for every metric).

    Returns:
        Dict of floats.

    Raises:
        DegenerateMetricError: constant true values.

    Examples:
        >>> s = summarize([0.0, 5.0, 10.0, 20.0], [1.0, 3.0, 2.0, 30.0], n_resamples=200)
        >>> s["regret@1"], round(s["rank_correlation"], 6)
        (0.0, 0.8)
    """
    v, w = _validate(true_values, estimates)
    ks = [k] if isinstance(k, (int, np.integer)) else list(k)
    metrics: dict[str, tuple[Callable[..., float], dict[str, Any]]] = {
        "absolute_error": (absolute_error, {}),
        "rank_correlation": (rank_correlation, {}),
        "pearson_correlation": (pearson_correlation, {}),
    }
    for kk in ks:
        metrics[f"regret@{kk}"] = (regret_at_k, {"k": kk})
    out: dict[str, float] = {}
    for name, (fn, kwargs) in metrics.items():
        try:
            out[name] = fn(v, w, **kwargs)
        except DegenerateMetricError:
            out[name], out[f"{name}_std"] = math.nan, math.nan
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            try:
                _, out[f"{name}_std"] = bootstrap_metric(
                    fn, v, w, n_resamples=n_resamples, seed=seed, **kwargs
                )
            except ValueError:
                out[f"{name}_std"] = math.nan
    out["num_policies"] = v.shape[0]
    return out


def calibration(true_values: list[float], estimates_by_seed: Sequence[Sequence[ValueEstimate]]) -> dict:
    """How honest the intervals are, over seeds: coverage (fraction of targets whose true value
    lies inside the total interval, or the rollout interval of a single model), the interval's
    mean width in units of the true values' spread, and for ensembles the members' own
    normalised absolute error and the mean pairwise correlation of members' errors over targets.

    Examples:
        >>> from torchrl_pcm.evaluation import ValueEstimate
        >>> est = [ValueEstimate.from_returns(n, [v, v, v + 2, v + 2], [0.0] * 4, [1] * 4, 0.9,
        ...        members=[0, 0, 1, 1], confidence=0.9) for n, v in (("a", 0.0), ("b", 5.0), ("c", 9.0))]
        >>> cal = calibration([0.5, 5.0, 30.0], [est])  # 30 lies outside c's [-1.5, 21.5]
        >>> round(cal["coverage"], 3), round(cal["width"], 3), round(cal["member_absolute_error"], 3)
        (0.667, 0.782, 0.249)
    """
    true = np.asarray(true_values, dtype=np.float64)
    spread = float(np.ptp(true)) or 1.0
    cover, width, member_err, corr = [], [], [], []
    for ests in estimates_by_seed:
        ensemble = ests[0].member_values is not None
        low, high = np.array([e.interval() for e in ests]).T
        cover.append(float(np.mean((low <= true) & (true <= high))))
        width.append(float(np.mean(high - low)) / spread)
        if ensemble:
            members = np.array([e.member_values for e in ests])  # [targets, K]
            member_err.append(float(np.mean([absolute_error(true, m) for m in members.T])))
            errors = members - true[:, None]
            c = np.corrcoef(errors.T)
            corr.append(float(np.nanmean(c[np.triu_indices_from(c, 1)])))
    out = {"coverage": float(np.mean(cover)), "coverage_per_seed": cover, "width": float(np.mean(width))}
    if member_err:
        out.update(member_absolute_error=float(np.mean(member_err)), member_error_correlation=float(np.mean(corr)))
    return out
