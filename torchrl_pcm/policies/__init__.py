"""Policies for torchrl_pcm: the ``mlp-policy/1`` zoo loader, TorchRL ``state_dict`` files with
their factory, seeded perturbations, built-in policies, command-line policy specs and
Stable-Baselines3 / RL-Zoo import (safe: no code from the files runs, SB3 is not needed).

Every policy is a ``tensordict.nn.TensorDictModuleBase`` reading ``"observation"`` (and
``"step_count"`` when it has a time feature) and writing ``"action"`` (float32, any leading
batch dims).
"""

from .builtin import builtin_env_ids, builtin_policy_names, builtin_policy_path, load_builtin_policy
from .perturbations import EpsilonRandom, GaussianNoise, ParameterNoise, RandomPolicy, ZeroPolicy
from .sb3 import load_sb3
from .spec import POLICY_SPEC_HELP, make_policy, parse_policy_spec
from .torch_file import load_torch_policy
from .zoo import MLPPolicyNet, load_policy

__all__ = [
    "load_policy",
    "MLPPolicyNet",
    "GaussianNoise",
    "EpsilonRandom",
    "ParameterNoise",
    "RandomPolicy",
    "ZeroPolicy",
    "builtin_env_ids",
    "builtin_policy_names",
    "builtin_policy_path",
    "load_builtin_policy",
    "POLICY_SPEC_HELP",
    "make_policy",
    "parse_policy_spec",
    "load_sb3",
    "load_torch_policy",
]
