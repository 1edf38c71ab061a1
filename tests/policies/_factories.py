"""Factories that build TorchRL actors, named as ``tests.policies._factories:NAME`` in the tests
of state_dict checkpoints (the way a project's own ``make_actor`` is named in practice)."""

from __future__ import annotations

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor, TanhNormal

DIMS = {"Hopper-v5": (11, 3), "HalfCheetah-v5": (17, 6)}


def make_actor(obs_dim: int = 11, act_dim: int = 3, hidden: int = 32) -> ProbabilisticActor:
    """A SAC-style TorchRL actor: MLP -> (loc, scale) -> TanhNormal on [-1, 1]."""
    net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, 2 * act_dim),
                        NormalParamExtractor())
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action"],
                              distribution_class=TanhNormal,
                              distribution_kwargs={"low": -torch.ones(act_dim), "high": torch.ones(act_dim)})


def make_actor_for(env_id):
    """A factory that takes the env id (positionally)."""
    return make_actor(*DIMS[env_id])


def make_actor_kw(*, env_id=None):
    """A factory that takes ``env_id`` as a keyword."""
    return make_actor(*DIMS[env_id])


def make_mlp():
    """A plain ``nn.Module`` observation -> action."""
    return nn.Sequential(nn.Linear(11, 3), nn.Tanh())


NOT_CALLABLE = 3
