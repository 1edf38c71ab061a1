"""collect_training_run: an ARS run recorded as a multi-policy dataset, checked against plain
gymnasium replays, the built-in ladders it trained, and the benchmark that builds data with it."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from tests.data.test_collect import check_layout
from torchrl_pcm import benchmark_store
from torchrl_pcm.benchmark import BenchmarkConfig
from torchrl_pcm.data import DatasetInfo, TrajectoryDataset, collect_training_run
from torchrl_pcm.data.ars import ARS, training_run_settings
from torchrl_pcm.data.replay_run import parse_replay_spec

REPO = Path(__file__).resolve().parents[2]
# Swimmer: linear policies learn it within a few iterations; no termination, so fixed lengths
SWIMMER = dict(iterations=8, directions=4, max_steps=100, seed=0, progress=False)


@pytest.fixture(scope="module")
def swimmer():
    return collect_training_run("Swimmer-v5", **SWIMMER)


def returns_by_iteration(td) -> list[float]:
    ds = TrajectoryDataset(td)
    returns = ds.padded["next", "reward"].squeeze(-1).sum(-1)
    iteration = torch.tensor(ds.info.extra["iteration"])
    return [float(returns[iteration == i].mean()) for i in sorted(set(iteration.tolist()))]


def test_layout_one_policy_per_rollout_and_metadata(swimmer):
    episodes = SWIMMER["iterations"] * 2 * SWIMMER["directions"]
    check_layout(swimmer, episodes, 1)  # collect's layout; every rollout is its own policy
    ds = TrajectoryDataset(swimmer)
    assert ds.num_episodes == episodes and (ds.episode_lengths == 100).all()
    info = ds.info
    assert info.env_id == "Swimmer-v5" and info.source == "training_run" and len(info.policy_names) == episodes
    assert info.policy_names[:3] == ["ars_000_0+", "ars_000_0-", "ars_000_1+"]
    assert info.policy_names[-1] == "ars_007_3-"
    assert info.extra["iteration"] == [i // 8 for i in range(episodes)]
    assert info.extra["settings"] == training_run_settings("Swimmer-v5", directions=4)
    seeds = info.extra["reset_seeds"]
    assert seeds[0::2] == seeds[1::2]  # the + and - rollouts of a direction share a reset seed
    # the step limit is recorded as a truncation, never as a termination
    assert swimmer["next", "truncated"].sum() == episodes and not swimmer["next", "terminated"].any()


def test_returns_rise_over_the_iterations(swimmer):
    r = returns_by_iteration(swimmer)
    assert np.mean(r[4:]) > np.mean(r[:4]) + 5.0, r  # -2.3 .. 14.7


def test_same_seed_same_data_other_seed_other_data(swimmer):
    again = collect_training_run("Swimmer-v5", **SWIMMER)
    assert (again == swimmer).all()
    assert DatasetInfo.from_tensordict(again) == DatasetInfo.from_tensordict(swimmer)
    other = collect_training_run("Swimmer-v5", **{**SWIMMER, "seed": 4})
    assert not torch.equal(other["action"][:100], swimmer["action"][:100])


def test_record_every_keeps_some_iterations_of_the_same_run(swimmer):
    sparse = collect_training_run("Swimmer-v5", **SWIMMER, record_every=2)
    info = DatasetInfo.from_tensordict(sparse)
    assert sorted(set(info.extra["iteration"])) == [0, 2, 4, 6]
    keep = torch.tensor([i % 2 == 0 for i in DatasetInfo.from_tensordict(swimmer).extra["iteration"]])
    rows = keep[swimmer["episode"]]
    for key in ("observation", "action", ("next", "reward")):
        assert torch.equal(sparse[key], swimmer[key][rows])
    assert info.policy_names[8] == "ars_002_0+" and sparse["policy_id"].max() == 31


def test_every_episode_is_the_env_s_own(swimmer):
    """A plain gymnasium replay of each recorded episode (its reset seed, its actions) gives the
    same observations, rewards and flags, on Swimmer (time limit) and Hopper (terminations)."""
    hopper = collect_training_run("Hopper-v5", iterations=2, directions=2, max_steps=60, seed=0, progress=False)
    assert hopper["next", "terminated"].any()  # some of these early Hopper policies fall
    for env_id, td, episodes in (("Swimmer-v5", swimmer, [0, 1, 63]), ("Hopper-v5", hopper, range(8))):
        env = gym.make(env_id)
        info = DatasetInfo.from_tensordict(td)
        for k in episodes:
            ep = td[td["episode"] == k]
            obs, _ = env.reset(seed=info.extra["reset_seeds"][k])
            for t in range(ep.batch_size[0]):
                np.testing.assert_allclose(ep["observation"][t].numpy(), obs, rtol=1e-5, atol=1e-5)
                obs, reward, term, trunc, _ = env.step(ep["action"][t].numpy().astype(np.float64))
                np.testing.assert_allclose(ep["next", "observation"][t].numpy(), obs, rtol=1e-4, atol=1e-4)
                assert abs(float(ep["next", "reward"][t]) - reward) < 1e-4
                assert bool(ep["next", "terminated"][t]) == term
                last = t + 1 == ep.batch_size[0]
                assert bool(ep["next", "done"][t]) == last
            assert term or ep.batch_size[0] == info.max_steps


def _script():
    spec = importlib.util.spec_from_file_location("train_builtin_policies",
                                                  REPO / "scripts" / "train_builtin_policies.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_ROUND_OFF = dict(rtol=1e-4, atol=1e-6)


def test_the_script_on_the_package_s_ars_still_trains_the_builtin_ladder(tmp_path):
    """scripts/train_builtin_policies.py trains with torchrl_pcm.data.ars.ARS: its first
    Hopper snapshot is the committed built-in policy, and its defaults are those of
    collect_training_run (so a recorded run with seed 0 is the run that trained the ladder).

    Equal to float32 round-off, not bit for bit: mujoco's and numpy's sums differ in their last
    bits from one CPU to another (seen: 1e-7 relative after 10 iterations). Another seed or
    setting moves every weight by far more than the tolerance."""
    _script().main(["--env", "Hopper-v5", "--prefix", "hopper_ars", "--iterations", "10",
                    "--eval-episodes", "1", "--out", str(tmp_path)])
    builtin = REPO / "torchrl_pcm" / "policies" / "builtin_data" / "Hopper-v5"
    made, committed = np.load(tmp_path / "hopper_ars_010.npz"), np.load(builtin / "hopper_ars_010.npz")
    assert set(made.files) == set(committed.files)
    for key in committed.files:
        np.testing.assert_allclose(made[key], committed[key], **_ROUND_OFF, err_msg=key)
    assert json.loads((tmp_path / "hopper_ars_010.json").read_text())["training"] == \
        json.loads((builtin / "hopper_ars_010.json").read_text())["training"]
    # collect_training_run's defaults are the ladders' settings: the package's ARS with them
    # makes the same snapshot (HalfCheetah's: the flags in builtin_data/README.md)
    ars = ARS(11, 3, seed=0, **training_run_settings("Hopper-v5"))
    env = gym.make("Hopper-v5")
    for _ in range(10):
        ars.iterate(env, 1000)
    np.testing.assert_allclose(ars.weight.astype(np.float32), committed["layer0.weight"], **_ROUND_OFF)
    np.testing.assert_allclose(ars.obs_var.astype(np.float32), committed["obs_norm.var"], **_ROUND_OFF)
    readme = (REPO / "torchrl_pcm" / "policies" / "builtin_data" / "README.md").read_text()
    assert "--env HalfCheetah-v5 --prefix halfcheetah_ars --iterations 5,10,20,50,100 --alive-bonus 0 " \
           "--step-size 0.02 --noise 0.03 --seed 0" in readme
    assert training_run_settings("HalfCheetah-v5") == dict(directions=8, top=4, step_size=0.02, noise=0.03,
                                                           alive_bonus=0.0)


def test_replay_specs_parse_and_errors_name_the_problem():
    assert parse_replay_spec("replay:ars") == {}
    full = parse_replay_spec("replay:ars,iterations=7,noise=0.1", "Hopper-v5")
    assert full == {"iterations": 7, "record_every": 1, "directions": 8, "top": 4, "step_size": 0.01,
                    "noise": 0.1, "alive_bonus": 1.0}
    with pytest.raises(ValueError, match="unknown algorithm 'td3'"):
        parse_replay_spec("replay:td3")
    with pytest.raises(ValueError, match="'iters=3'"):
        parse_replay_spec("replay:ars,iters=3")
    with pytest.raises(ValueError, match="iterations must be a int, got 'x'"):
        parse_replay_spec("replay:ars,iterations=x")
    with pytest.raises(ValueError, match="only behaviour spec"):
        BenchmarkConfig(behaviour=("replay:ars", "random"), targets=("a", "b", "c"))
    with pytest.raises(ValueError, match="iters"):
        BenchmarkConfig(behaviour=("replay:ars,iters=3",), targets=("a", "b", "c"))
    with pytest.raises(ValueError, match="top <= directions"):
        collect_training_run("Swimmer-v5", iterations=1, directions=2, top=3, progress=False)


def test_benchmark_data_from_a_run_is_keyed_by_the_run(tmp_path):
    logs = []
    c = BenchmarkConfig(env_id="Swimmer-v5", behaviour=("replay:ars,iterations=2,directions=2",),
                        targets=("zero", "random,seed=1", "random,seed=2"), max_steps=20, out_dir=str(tmp_path / "a"))
    ds = benchmark_store.load_or_collect(c, Path(c.out_dir), {}, logs.append)
    assert ds.num_episodes == 8 and ds.info.source == "training_run" and not logs
    settings = json.loads((tmp_path / "a" / "data_settings.json").read_text())
    assert settings["training_run"]["iterations"] == 2 and settings["training_run"]["step_size"] == 0.01
    again = benchmark_store.load_or_collect(c, Path(c.out_dir), {}, logs.append)  # same run: reused
    assert logs == [f"reusing dataset from {tmp_path / 'a' / 'data'}"] and again.num_episodes == 8
    longer = BenchmarkConfig(**{**c.__dict__, "behaviour": ("replay:ars,iterations=3,directions=2",),
                                "out_dir": str(tmp_path / "b"), "reuse_dir": str(tmp_path / "a")})
    assert benchmark_store.load_or_collect(longer, Path(longer.out_dir), {}, logs.append).num_episodes == 12
    assert len(logs) == 1  # another run: not reused
    # a policy-collected dataset's key has no training_run entry (older runs' keys stay valid)
    plain = BenchmarkConfig(behaviour=("random",), targets=("zero", "random,seed=1", "random,seed=2"))
    assert benchmark_store.replay_run(plain) is None
