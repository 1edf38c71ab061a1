"""The result type shared by model-based estimates and real-env ground truth."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from scipy import stats


@dataclasses.dataclass
class ValueEstimate:
    """The value of one policy, estimated from a set of rollouts.

    The same type is returned by :func:`~torchrl_pcm.evaluation.true_value.true_value` (real
    simulator) and by :func:`torchrl_pcm.evaluate` (learned model), so the two line up field by
    field.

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

    Examples:
        >>> est = ValueEstimate.from_returns("pi", [1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [5, 5, 5], gamma=0.99)
        >>> round(est.value, 3), round(est.stderr, 3)
        (2.0, 0.577)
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
    ) -> ValueEstimate:
        """Summarise per-rollout returns: mean, standard error and a bootstrap interval."""
        r = np.asarray(returns, dtype=np.float64)
        if r.ndim != 1 or r.size == 0:
            raise ValueError(f"returns must be a non-empty 1-D sequence, got shape {r.shape}")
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
        return cls(
            name=name, value=value, stderr=stderr, ci_low=ci_low, ci_high=ci_high,
            undiscounted=float(np.mean(undiscounted_returns)),
            returns=r.tolist(),
            undiscounted_returns=[float(x) for x in undiscounted_returns],
            lengths=[int(x) for x in lengths], gamma=float(gamma),
            num_nonfinite=int(num_nonfinite),
        )

    def to_dict(self) -> dict:
        """A JSON-ready dict with every field plus ``mean_length``."""
        out = dataclasses.asdict(self)
        out["mean_length"] = self.mean_length
        return out
