"""The result type shared by model-based estimates and real-env ground truth."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from scipy import stats


@dataclasses.dataclass
class ValueEstimate:
    """The value of one policy, estimated from a set of rollouts.

    The same type is returned by :func:`~torchrl_pcm.evaluation.true_value.true_value` (real
    simulator) and by :func:`torchrl_pcm.evaluate` (learned model), so the two line up field by
    field.

    The member, epistemic and total fields need an ensemble (``ensemble_size > 1``): a single
    model cannot measure its own error, so for it (and the real env) they are ``None``.

    Attributes:
        name: the policy's name.
        value: mean discounted return over the rollouts.
        stderr: standard error of ``value``.
        ci_low, ci_high: bootstrap confidence interval of ``value`` over the rollouts. For a model
            estimate it covers rollout-to-rollout spread only (start states, sampling), not the
            model's own error: a deterministic model can be confidently wrong.
        undiscounted: mean undiscounted return.
        returns: per-rollout discounted returns.
        undiscounted_returns: per-rollout undiscounted returns.
        lengths: per-rollout number of steps.
        gamma: the discount used.
        num_nonfinite: rollouts stopped by a non-finite model prediction (0 for the real env).
        confidence: the level of every interval here (``ci_*``, ``epistemic_*``, ``total_*``).
        member_values: an ensemble's mean discounted return per member (ascending member id).
        disagreement: std (``ddof=1``) of ``member_values``.
        epistemic_low, epistemic_high: prediction interval of the value another independently
            trained member would give: ``mean(member_values) ± t * sd * sqrt(1 + 1/K)``, ``t``
            Student's quantile with ``K - 1`` degrees of freedom. This is the model-error
            interval the rollout interval lacks.
        total_low, total_high: ``value ± t * sqrt(sd**2 * (1 + 1/K) + stderr**2)``: model error
            plus rollout spread.
        support_distance: with ``evaluate(..., support=...)``, the median distance of the
            imagined states to the nearest training state, in the data's standard deviations
            (:class:`~torchrl_pcm.evaluation.support.StateSupport`); ``None`` otherwise.

    Examples:
        >>> est = ValueEstimate.from_returns("pi", [1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [5, 5, 5], gamma=0.99)
        >>> round(est.value, 3), round(est.stderr, 3), est.epistemic_low
        (2.0, 0.577, None)

        Two ensemble members, three rollouts each:

        >>> est = ValueEstimate.from_returns("pi", [1.0, 2.0, 3.0, 3.0, 4.0, 5.0], [0.0] * 6, [5] * 6,
        ...                                  gamma=0.99, members=[0, 0, 0, 1, 1, 1])
        >>> est.member_values, round(est.disagreement, 3)
        ([2.0, 4.0], 1.414)
        >>> est.epistemic_low < est.value < est.epistemic_high, est.total_low < est.epistemic_low
        (True, True)
    """

    name: str
    value: float
    stderr: float
    ci_low: float
    ci_high: float
    undiscounted: float
    returns: list[float]
    undiscounted_returns: list[float]
    lengths: list[int]
    gamma: float
    num_nonfinite: int = 0
    confidence: float = 0.95
    member_values: list[float] | None = None
    disagreement: float | None = None
    epistemic_low: float | None = None
    epistemic_high: float | None = None
    total_low: float | None = None
    total_high: float | None = None
    support_distance: float | None = None

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths)) if self.lengths else 0.0

    @classmethod
    def from_returns(
        cls,
        name: str,
        returns: Sequence[float],
        undiscounted_returns: Sequence[float],
        lengths: Sequence[int],
        gamma: float,
        num_nonfinite: int = 0,
        confidence: float = 0.95,
        n_resamples: int = 2000,
        seed: int = 0,
        members: Sequence[int] | None = None,
        support_distance: float | None = None,
    ) -> ValueEstimate:
        """Summarise per-rollout returns: mean, standard error and a bootstrap interval.

        ``members`` (one int per rollout: the ensemble member that imagined it) adds the
        ensemble fields; ``None`` or a single distinct member leaves them ``None``.
        """
        r = np.asarray(returns, dtype=np.float64)
        if r.ndim != 1 or r.size == 0:
            raise ValueError(f"returns must be a non-empty 1-D sequence, got shape {r.shape}")
        if not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
        value = float(r.mean())
        stderr = float(r.std(ddof=1) / np.sqrt(r.size)) if r.size > 1 else 0.0
        if r.size > 1 and np.ptp(r) > 0:
            ci = stats.bootstrap(
                (r,), np.mean, confidence_level=confidence, n_resamples=n_resamples,
                method="percentile", random_state=np.random.default_rng(seed),
            ).confidence_interval
            ci_low, ci_high = float(ci.low), float(ci.high)
        else:
            ci_low = ci_high = value
        ensemble = _ensemble_fields(_member_values(r, members), value, stderr, confidence)
        return cls(
            name=name, value=value, stderr=stderr, ci_low=ci_low, ci_high=ci_high,
            undiscounted=float(np.mean(undiscounted_returns)),
            returns=r.tolist(),
            undiscounted_returns=[float(x) for x in undiscounted_returns],
            lengths=[int(x) for x in lengths], gamma=float(gamma),
            num_nonfinite=int(num_nonfinite), confidence=float(confidence), **ensemble,
            support_distance=support_distance,
        )

    def interval(self) -> tuple[float, float]:
        """The interval to trust: the total interval (model error and rollout spread) for an
        ensemble, else the rollout interval ``(ci_low, ci_high)``, which ignores model error."""
        if self.total_low is None:
            return self.ci_low, self.ci_high
        return self.total_low, self.total_high

    def with_member_spread(self, members: ValueEstimate) -> ValueEstimate:
        """This estimate with the member fields of ``members``, an ensemble's estimate of the same
        policy whose rollouts each follow one member (``member_sampling="trajectory"``).

        ``member_values``, ``disagreement`` and the epistemic interval are ``members``'; the
        total interval is centred on this estimate's own ``value`` and widened by its own
        ``stderr``. This is how :func:`~torchrl_pcm.evaluate` gives a ``"mean"`` or ``"step"``
        estimate (whose rollouts mix the members, so they cannot say how far the members
        disagree) its model-error interval.

        Examples:
            >>> point = ValueEstimate.from_returns("pi", [2.5, 3.5], [0.0] * 2, [5] * 2, gamma=0.99)
            >>> spread = ValueEstimate.from_returns("pi", [1.0, 2.0, 3.0, 4.0], [0.0] * 4, [5] * 4,
            ...                                     gamma=0.99, members=[0, 0, 1, 1])
            >>> est = point.with_member_spread(spread)
            >>> est.value, est.member_values, est.total_low < 3.0 < est.total_high
            (3.0, [1.5, 3.5], True)
        """
        if members.member_values is None:
            raise ValueError(f"members must be an ensemble's estimate with member values (member_sampling="
                             f"'trajectory'), got one without for {members.name!r}")
        fields = _ensemble_fields(np.asarray(members.member_values), self.value, self.stderr, self.confidence)
        return dataclasses.replace(self, **fields)

    def to_dict(self) -> dict:
        """A JSON-ready dict with every field plus ``mean_length``."""
        out = dataclasses.asdict(self)
        out["mean_length"] = self.mean_length
        return out


def _member_values(r: np.ndarray, members) -> np.ndarray | None:
    """Each member's mean return (ascending member id), or ``None`` without an ensemble."""
    if members is None:
        return None
    m = np.asarray(members)
    if m.shape != r.shape or (m.size and not np.issubdtype(m.dtype, np.integer)):
        raise ValueError(f"members must hold one int per rollout ({r.size}), got {m.dtype} of shape {m.shape}")
    return np.array([r[m == i].mean() for i in np.unique(m)])


def _ensemble_fields(member_values: np.ndarray | None, value: float, stderr: float, confidence: float) -> dict:
    """The member/epistemic/total fields of a :class:`ValueEstimate` (empty without an ensemble)."""
    if member_values is None or member_values.size < 2:  # one member: no spread between models
        return {}
    k = member_values.size
    center, sd = float(member_values.mean()), float(member_values.std(ddof=1))
    t = float(stats.t.ppf((1.0 + confidence) / 2.0, df=k - 1))
    # sqrt(1 + 1/K): a new member's value varies by sd around the ensemble mean, which is itself
    # uncertain by sd / sqrt(K)
    half = t * sd * math.sqrt(1.0 + 1.0 / k)
    total = t * math.sqrt(sd**2 * (1.0 + 1.0 / k) + stderr**2)
    return {
        "member_values": member_values.tolist(), "disagreement": sd,
        "epistemic_low": center - half, "epistemic_high": center + half,
        "total_low": value - total, "total_high": value + total,
    }
