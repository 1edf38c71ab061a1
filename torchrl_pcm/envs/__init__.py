"""Environments: the imagined-rollout env :class:`PCMEnv` and rule-based termination."""

from torchrl_pcm.envs.pcm_env import NONFINITE_KEY, STEP_COUNT_KEY, PCMEnv, observations_from_env
from torchrl_pcm.envs.termination import (
    TerminationRule,
    register_termination_fn,
    supported_env_ids,
    termination_fn,
)

__all__ = [
    "NONFINITE_KEY",
    "STEP_COUNT_KEY",
    "PCMEnv",
    "TerminationRule",
    "observations_from_env",
    "register_termination_fn",
    "supported_env_ids",
    "termination_fn",
]
