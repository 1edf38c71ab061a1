"""MPC on the real HalfCheetah-v5 through TorchRL: a tiny PCM, the true simulator, the comparison."""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs import InitTracker

from torchrl_pcm.envs import make_env
from torchrl_pcm.planning import (
    CEMController,
    MujocoDynamics,
    WorldModelDynamics,
    run_mpc_comparison,
)
from torchrl_pcm.policies import RandomPolicy
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

ENV = "HalfCheetah-v5"


def tiny_pcm(policy_conditioned=True):
    torch.manual_seed(0)
    return PolicyConditionedWorldModel(WorldModelConfig(
        obs_dim=17, act_dim=6, policy_conditioned=policy_conditioned, hidden_size=16,
        encoder_hidden_size=8, embedding_size=4, decoder_hidden_size=16, encoder_layers=1,
    ))


def test_rollout_on_real_env_with_tiny_pcm_and_init_tracker():
    model = tiny_pcm()
    env = make_env(ENV, seed=0)
    env.append_transform(InitTracker())
    ctrl = CEMController(WorldModelDynamics(model, env_id=ENV), planning_horizon=3, num_candidates=16,
                         top_k=4, optim_steps=2)
    td = env.rollout(4, ctrl)
    assert td["action"].shape == (4, 6)
    assert bool((td["action"].abs() <= 1).all())
    assert td["is_init"][:, 0].tolist() == [True, False, False, False]
    # a second rollout is a new episode: is_init resets the history, so the final state is the
    # encoder run over this episode's first three real pairs only
    td = env.rollout(4, ctrl)
    _, want = model.sequence(td["observation"][None, :3], td["action"][None, :3])
    assert torch.allclose(ctrl.history["hidden"], want["hidden"], atol=1e-5)


def test_mujoco_dynamics_returns_match_the_real_env():
    real = gym.make(ENV)
    obs, _ = real.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, *_ = real.step(rng.uniform(-1, 1, 6))
    plans = rng.uniform(-1, 1, (3, 8, 6))
    dyn = MujocoDynamics(ENV)
    got = dyn.true_returns(torch.as_tensor(obs, dtype=torch.float32)[None],
                           torch.as_tensor(plans, dtype=torch.float32)[None])[0]
    u = real.unwrapped
    qpos, qvel = u.data.qpos.copy(), u.data.qvel.copy()  # includes the real x position
    for k in range(3):
        u.set_state(qpos, qvel)
        want = sum(u.step(plans[k, t].astype(np.float32))[1] for t in range(8))
        assert got[k].item() == pytest.approx(want, abs=1e-3)
    assert dyn.steps_simulated == 24


def test_true_simulator_mpc_beats_random_actions():
    steps = 20
    env = make_env(ENV)
    env.set_seed(0)
    start = time.perf_counter()
    ctrl = CEMController(MujocoDynamics(ENV), planning_horizon=8, num_candidates=64, top_k=8,
                         optim_steps=3, seed=0)
    mpc = env.rollout(steps, ctrl)["next", "reward"].sum().item()
    elapsed = time.perf_counter() - start
    env.set_seed(0)
    rand = env.rollout(steps, RandomPolicy(6, -1.0, 1.0, seed=0))["next", "reward"].sum().item()
    assert mpc > rand + 10.0, (mpc, rand)
    assert elapsed < 30.0, f"true-dynamics MPC took {elapsed:.1f} s for {steps} steps"


def test_run_mpc_comparison_small():
    res = run_mpc_comparison(
        ENV, {"pcm": tiny_pcm(), "pam": tiny_pcm(False)}, episodes=1, steps=3, planning_horizon=3,
        num_candidates=16, top_k=4, optim_steps=2, regret_every=2, seed=0,
    )
    assert list(res.runs) == ["pcm", "pam", "true"]
    for name, run in res.runs.items():
        assert len(run.rewards) == 1 and len(run.rewards[0]) == 3
        assert run.episode_returns[0] == pytest.approx(sum(run.rewards[0]))
        assert len(run.regrets) == (0 if name == "true" else 1)
    assert len(res.runs["pcm"].regrets[0]) == 2  # steps 0 and 2
    assert all(np.isfinite(res.runs["pam"].regrets[0]))
    assert "mean regret" in res.table() and res.to_dict()["runs"]["true"]["mean_return"] == res.runs["true"].mean_return


def test_runs_in_a_collector():
    from torchrl.collectors import Collector

    env = make_env(ENV, seed=0)
    env.append_transform(InitTracker())
    ctrl = CEMController(WorldModelDynamics(tiny_pcm(), env_id=ENV), planning_horizon=3, num_candidates=16,
                         top_k=4, optim_steps=2)
    collector = Collector(env, ctrl, frames_per_batch=3, total_frames=6, auto_register_policy_transforms=False)
    batches = list(collector)
    collector.shutdown()
    assert [b.numel() for b in batches] == [3, 3]
    assert bool((batches[-1]["action"].abs() <= 1).all())
