"""Off-policy evaluation and policy selection (the metrics live in :mod:`torchrl_pcm.metrics`)."""

from torchrl_pcm.evaluation.ope import evaluate, rollout_returns, starting_observations
from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.evaluation.returns import behaviour_values, discounted_return
from torchrl_pcm.evaluation.selection import SelectionResult, select
from torchrl_pcm.evaluation.support import StateSupport, policy_yardstick
from torchrl_pcm.evaluation.true_value import true_value

__all__ = [
    "SelectionResult",
    "StateSupport",
    "ValueEstimate",
    "behaviour_values",
    "discounted_return",
    "evaluate",
    "policy_yardstick",
    "rollout_returns",
    "select",
    "starting_observations",
    "true_value",
]
