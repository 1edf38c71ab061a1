"""Environments: the imagined-rollout env :class:`PCMEnv`, its one step, termination rules."""

from torchrl_pcm.envs.factory import env_action_bounds, make_env
from torchrl_pcm.envs.pcm_env import PCMEnv
from torchrl_pcm.envs.starts import observations_from_env
from torchrl_pcm.envs.step import ImaginedStep
from torchrl_pcm.envs.termination import (
    TerminationRule,
    register_termination_fn,
    supported_env_ids,
    termination_fn,
)
from torchrl_pcm.envs.tracker import EncoderStateTracker

__all__ = [
    "EncoderStateTracker",
    "ImaginedStep",
    "PCMEnv",
    "TerminationRule",
    "env_action_bounds",
    "make_env",
    "observations_from_env",
    "register_termination_fn",
    "supported_env_ids",
    "termination_fn",
]
