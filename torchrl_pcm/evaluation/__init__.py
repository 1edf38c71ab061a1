"""Off-policy evaluation, policy selection and their metrics."""

from torchrl_pcm.evaluation.metrics import (
    DegenerateMetricError,
    absolute_error,
    bootstrap_metric,
    pearson_correlation,
    rank_correlation,
    regret_at_k,
    summarize,
)
from torchrl_pcm.evaluation.ope import evaluate, rollout_returns, starting_observations
from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.evaluation.selection import SelectionResult, select

__all__ = [
    "DegenerateMetricError",
    "SelectionResult",
    "ValueEstimate",
    "absolute_error",
    "bootstrap_metric",
    "evaluate",
    "pearson_correlation",
    "rank_correlation",
    "regret_at_k",
    "rollout_returns",
    "select",
    "starting_observations",
    "summarize",
]
