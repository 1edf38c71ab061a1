"""make_env and env_action_bounds: the package's real environments."""

from __future__ import annotations

import pytest
import torch

from torchrl_pcm.envs.factory import env_action_bounds, make_env

ENV = "Hopper-v5"


def test_make_env_float32():
    env = make_env(ENV)
    td = env.reset()
    assert td["observation"].dtype == torch.float32 and env.batch_size == torch.Size([])
    env3 = make_env(ENV, num_envs=3, seed=0)
    assert env3.reset()["observation"].shape == (3, 11)
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        make_env(ENV, num_envs=0)


def test_env_action_bounds():
    assert env_action_bounds("Pendulum-v1") == ([-2.0], [2.0])
    with pytest.raises(ValueError, match="No-Such-Env-v0"):
        env_action_bounds("No-Such-Env-v0")
