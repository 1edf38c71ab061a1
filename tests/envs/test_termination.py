"""Termination rules vs the real gymnasium MuJoCo envs' ``terminated`` flags."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchrl_pcm.envs import termination
from torchrl_pcm.envs.termination import (
    TerminationRule,
    register_termination_fn,
    supported_env_ids,
    termination_fn,
)

# qvel index of the torso's vertical velocity, for "launch" scenarios that push the torso
# up or down after each reset so both height bounds are crossed.
_VERTICAL_DOF = {"Hopper": 1, "Walker2d": 1, "Ant": 2, "Humanoid": 2}


def _make(env_id: str) -> gym.Env:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # v4 deprecation notices
        return gym.make(env_id)


def _rollout(env_id: str, mode: str, steps: int, seed: int = 0):
    """Step the real env; return next observations [T, d] (float64), terminated [T], extras."""
    env = _make(env_id)
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    base = env_id.split("-")[0]

    def reset(s):
        obs, _ = env.reset(seed=s)
        if mode == "launch":
            u = env.unwrapped
            qvel = u.data.qvel.copy()
            qvel[_VERTICAL_DOF[base]] = rng.uniform(-4.0, 10.0)
            u.set_state(u.data.qpos.copy(), qvel)
        return obs

    reset(seed)
    next_obs, terminated, tip = [], [], []
    for t in range(steps):
        if mode == "zero":
            action = np.zeros(env.action_space.shape)
        else:
            action = env.action_space.sample()
        obs, _, term, trunc, _ = env.step(action)
        next_obs.append(obs)
        terminated.append(term)
        if base == "InvertedDoublePendulum":
            tip.append(env.unwrapped.data.site_xpos[0][2])
        if term or trunc:
            reset(seed + t + 1)
    env.close()
    return np.stack(next_obs), np.array(terminated), np.array(tip)


# (env_id, mode, steps, min number of terminations the data must contain)
CASES = [
    ("Hopper-v5", "zero", 300, 2),  # stands ~140 steps, then falls
    ("Hopper-v5", "random", 300, 5),
    ("Hopper-v5", "launch", 200, 3),
    ("Walker2d-v5", "zero", 300, 2),
    ("Walker2d-v5", "random", 300, 5),
    ("Walker2d-v5", "launch", 200, 3),
    ("Ant-v5", "launch", 300, 3),
    ("Humanoid-v5", "random", 150, 3),
    ("Humanoid-v5", "launch", 150, 3),
    ("InvertedPendulum-v5", "random", 300, 10),
    ("HalfCheetah-v5", "random", 200, 0),
    ("Swimmer-v5", "random", 200, 0),
    ("Hopper-v4", "random", 200, 3),
    ("Walker2d-v4", "launch", 200, 3),
    ("Ant-v4", "launch", 200, 3),
    ("InvertedPendulum-v4", "random", 200, 10),
]


@pytest.mark.parametrize("env_id,mode,steps,min_terms", CASES)
def test_rule_matches_env_on_every_transition(env_id, mode, steps, min_terms):
    next_obs, terminated, _ = _rollout(env_id, mode, steps)
    rule = termination_fn(env_id)
    for dtype in (torch.float64, torch.float32):
        pred = rule(torch.as_tensor(next_obs, dtype=dtype))
        assert pred.shape == (steps, 1) and pred.dtype == torch.bool
        mismatch = np.flatnonzero(pred.squeeze(-1).numpy() != terminated)
        assert mismatch.size == 0, (
            f"{env_id} ({mode}, {dtype}): rule disagrees with env at steps {mismatch[:10]}; "
            f"obs[:2] there: {next_obs[mismatch[:3], :2]}"
        )
    assert terminated.sum() >= min_terms, f"{env_id}: too few terminations to test the rule"
    if min_terms:
        assert (~terminated).sum() > terminated.sum(), "no surviving transitions"


@pytest.mark.parametrize(
    "env_id,upper", [("Walker2d-v5", 2.0), ("Ant-v5", 1.0), ("Humanoid-v5", 2.0)]
)
def test_launch_crosses_upper_height_bound(env_id, upper):
    # the launch data exercises the upper z bound, not only falling
    next_obs, terminated, _ = _rollout(env_id, "launch", 150)
    assert (terminated & (next_obs[:, 0] >= upper)).any()
    assert termination_fn(env_id)(torch.as_tensor(next_obs))[next_obs[:, 0] >= upper].all()


@pytest.mark.parametrize("env_id", ["InvertedDoublePendulum-v5", "InvertedDoublePendulum-v4"])
def test_inverted_double_pendulum_tip_height(env_id):
    next_obs, terminated, tip = _rollout(env_id, "random", 300)
    s1, s2, c1, c2 = next_obs[:, 1:5].T
    derived = 0.6 * (c1 + c1 * c2 - s1 * s2)
    # MuJoCo's site position comes from the last RK4 stage, not the final qpos: ~1e-4 apart
    assert np.abs(derived - tip).max() < 1e-3
    pred = termination_fn(env_id)(torch.as_tensor(next_obs)).squeeze(-1).numpy()
    clear = np.abs(tip - 1.0) > 1e-3  # away from the threshold the flags must agree
    assert (pred[clear] == terminated[clear]).all()
    assert (pred == terminated).mean() > 0.99
    assert terminated.sum() >= 10


# ---------------------------------------------------------------- hand-built observations


def _obs(dim, **entries):
    x = torch.zeros(len(next(iter(entries.values()))), dim, dtype=torch.float64)
    for idx, values in entries.items():
        x[:, int(idx[1:])] = torch.tensor(values, dtype=torch.float64)
    return x


def test_hopper_height_bounds():
    rule = termination_fn("Hopper-v5")
    z = [1.25, 0.71, 0.7, 0.69, 0.3, -1.0, 5.0, 1e6, math.inf, math.nan]
    expected = [False, False, True, True, True, True, False, False, True, True]
    assert rule(_obs(11, i0=z)).squeeze(-1).tolist() == expected
    # float32: 0.7 and 0.69 still terminate, 0.71 does not
    assert rule(_obs(11, i0=[0.71, 0.7, 0.69]).float()).squeeze(-1).tolist() == [
        False, True, True,
    ]  # fmt: skip


def test_hopper_angle_and_state_bounds():
    rule = termination_fn("Hopper-v5")
    n = 7
    x = _obs(11, i0=[1.25] * n, i1=[0.0, 0.19, -0.19, 0.2, -0.2, 0.21, -0.5])
    assert rule(x).squeeze(-1).tolist() == [False, False, False, True, True, True, True]
    # any of obs[1:] must be inside (-100, 100); velocities are clipped to 10 in real data
    x = _obs(11, i0=[1.25] * 4, i3=[99.0, 100.0, -100.0, -150.0])
    assert rule(x).squeeze(-1).tolist() == [False, True, True, True]


def test_hopper_rule_matches_is_healthy_on_set_states():
    # independent check: gymnasium's own is_healthy on states set by hand
    env = _make("Hopper-v5")
    env.reset(seed=0)
    u = env.unwrapped
    rule = termination_fn("Hopper-v5")
    for z in (0.5, 0.69, 0.7 + 1e-9, 0.75, 1.25, 3.0):
        for angle in (-0.3, -0.2, -0.1999, 0.0, 0.15, 0.2001):
            qpos = u.init_qpos.copy()
            qpos[1], qpos[2] = z, angle
            u.set_state(qpos, u.init_qvel.copy())
            pred = rule(torch.as_tensor(u._get_obs())).item()
            assert pred == (not u.is_healthy), (z, angle)
    env.close()


def test_walker2d_bounds():
    rule = termination_fn("Walker2d-v5")
    x = _obs(17, i0=[1.25, 0.81, 0.8, 0.79, 1.99, 2.0, 2.5, 1.25, 1.25, 1.25])
    x[7:, 1] = torch.tensor([0.99, -1.0, 1.01], dtype=torch.float64)
    expected = [False, False, True, True, False, True, True, False, True, True]
    assert rule(x).squeeze(-1).tolist() == expected


def test_ant_humanoid_bounds():
    ant = termination_fn("Ant-v5")
    x = _obs(105, i0=[0.55, 0.2, 0.19, 1.0, 1.01, 0.55])
    x[5, 50] = math.nan  # non-finite anywhere terminates
    assert ant(x).squeeze(-1).tolist() == [False, False, True, False, True, True]
    hum = termination_fn("Humanoid-v5")
    assert hum(_obs(348, i0=[1.4, 1.0, 0.9, 2.0, 1.99])).squeeze(-1).tolist() == [
        False, True, True, True, False,
    ]  # fmt: skip


def test_pendulum_bounds():
    ip = termination_fn("InvertedPendulum-v5")
    x = _obs(4, i1=[0.0, 0.2, -0.2, 0.21, -0.21, 0.0])
    x[5, 3] = math.inf
    assert ip(x).squeeze(-1).tolist() == [False, False, False, True, True, True]
    idp = termination_fn("InvertedDoublePendulum-v5")
    t1 = torch.tensor([0.0, 0.6, 0.5, 0.3], dtype=torch.float64)
    t2 = torch.tensor([0.0, 0.0, 0.0, -0.6], dtype=torch.float64)
    # tip heights 0.6 (cos t1 + cos(t1 + t2)): 1.2, 0.990, 1.053, 1.173
    x = torch.zeros(4, 9, dtype=torch.float64)
    x[:, 1], x[:, 2], x[:, 3], x[:, 4] = t1.sin(), t2.sin(), t1.cos(), t2.cos()
    assert idp(x).squeeze(-1).tolist() == [False, True, False, False]


def test_never_terminating_tasks():
    for env_id, dim in (("HalfCheetah-v5", 17), ("Swimmer-v5", 8)):
        x = torch.randn(3, 5, dim) * 1e3
        x[0, 0, 0] = math.nan
        out = termination_fn(env_id)(x)
        assert out.shape == (3, 5, 1) and out.dtype == torch.bool and not out.any()


# ---------------------------------------------------------------- shapes, devices, errors


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5", "Ant-v5", "InvertedPendulum-v5"])
def test_batch_dims_and_device(env_id):
    rule = termination_fn(env_id)
    dim = rule.obs_dims[0]
    x = torch.randn(4, 6, dim, dtype=torch.float64) * 0.3
    x[..., 0] += 1.0
    flat = rule(x.reshape(-1, dim))
    assert rule(x).shape == (4, 6, 1)
    assert torch.equal(rule(x).reshape(-1, 1), flat)
    assert rule(x[0, 0]).shape == (1,)
    # no host synchronisation or CPU-only ops: runs on the meta device
    meta = rule(torch.empty(2, 3, dim, device="meta"))
    assert meta.device.type == "meta" and meta.shape == (2, 3, 1) and meta.dtype == torch.bool
    if torch.cuda.is_available():
        assert torch.equal(rule(x.cuda()).cpu(), rule(x))
    # obs/action are accepted and ignored
    assert torch.equal(rule(x, obs=x, action=torch.zeros(4, 6, 3)), rule(x))


def test_errors():
    with pytest.raises(ValueError, match="Hopper-v3.*Hopper-v4, Hopper-v5.*Supported ids"):
        termination_fn("Hopper-v3")
    with pytest.raises(ValueError, match="'Pendulum-v1'.*Supported ids: Ant-v4"):
        termination_fn("Pendulum-v1")
    rule = termination_fn("Hopper-v5")
    with pytest.raises(ValueError, match=r"shape \(5, 12\).*\(11,\).*exclude_current_positions"):
        rule(torch.zeros(5, 12))
    with pytest.raises(TypeError, match="floating"):
        rule(torch.zeros(5, 11, dtype=torch.long))
    with pytest.raises(ValueError, match="scalar"):
        rule(torch.tensor(1.0))


def test_registry():
    ids = supported_env_ids()
    for task in ("Hopper", "Walker2d", "Ant", "HalfCheetah", "Swimmer", "InvertedPendulum",
                 "InvertedDoublePendulum", "Humanoid"):  # fmt: skip
        assert f"{task}-v5" in ids and f"{task}-v4" in ids
    assert isinstance(termination_fn("Hopper-v5"), TerminationRule)
    try:
        r = register_termination_fn("TestTask-v0", lambda x: x[..., 0] > 0, (2,), overwrite=True)
        assert termination_fn("TestTask-v0") is r
        assert r(torch.tensor([[1.0, 0.0], [-1.0, 0.0]])).squeeze(-1).tolist() == [True, False]
        with pytest.raises(ValueError, match="already registered"):
            register_termination_fn("TestTask-v0", lambda x: x[..., 0] > 0)
    finally:
        termination._RULES.pop("TestTask-v0", None)  # keep the global registry clean
