"""OPE metrics under their documented name, ``torchrl_pcm.metrics`` (defined in
:mod:`torchrl_pcm.evaluation.metrics`)."""

from torchrl_pcm.evaluation.metrics import (
    DegenerateMetricError,
    absolute_error,
    bootstrap_metric,
    pearson_correlation,
    rank_correlation,
    regret_at_k,
    summarize,
)

__all__ = [
    "DegenerateMetricError",
    "absolute_error",
    "bootstrap_metric",
    "pearson_correlation",
    "rank_correlation",
    "regret_at_k",
    "summarize",
]
