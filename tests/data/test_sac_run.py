"""A SAC training run recorded as a dataset (``torchrl_pcm.data.sac_run``) and its ``replay:sac`` spec."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from tests.data.test_collect import check_layout
from torchrl_pcm import benchmark_store
from torchrl_pcm.benchmark import BenchmarkConfig
from torchrl_pcm.data import DatasetInfo, TrajectoryDataset
from torchrl_pcm.data.replay_run import parse_replay_spec, record_training_run
from torchrl_pcm.data.sac_run import SAC_DEFAULTS, collect_sac_run

# 100 uniform steps, then 3 collector batches of 100 with 100 updates after each; 70-step
# episodes, so 5 whole ones and the 50 steps the run stops in
PENDULUM = dict(steps=400, random_steps=100, hidden=16, batch_size=32, frames_per_batch=100, max_steps=70,
                seed=0, progress=False)


@pytest.fixture(scope="module")
def pendulum():
    return collect_sac_run("Pendulum-v1", **PENDULUM)


def pendulum_reward(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Gymnasium's Pendulum-v1 cost, by hand: -(theta^2 + 0.1 theta_dot^2 + 0.001 u^2)."""
    theta = torch.atan2(obs[:, 1], obs[:, 0])
    return -(theta**2 + 0.1 * obs[:, 2] ** 2 + 0.001 * action.squeeze(-1).clamp(-2, 2) ** 2)


def test_layout_episodes_and_metadata(pendulum):
    check_layout(pendulum, 6, 1)  # collect's layout; each episode its own policy id
    ds = TrajectoryDataset(pendulum)
    assert ds.episode_lengths.tolist() == [70] * 5 + [50]
    # every episode ends at the step limit, the last one where the run stops; Pendulum never terminates
    assert ds.data["next", "truncated"].sum() == 6 and not ds.data["next", "terminated"].any()
    info = ds.info
    assert info.env_id == "Pendulum-v1" and info.source == "training_run" and info.max_steps == 70
    assert info.policy_names == [f"sac_000{k}" for k in range(6)]
    assert info.extra["algorithm"] == "SAC" and info.extra["start_step"] == [0, 70, 140, 210, 280, 350]
    assert info.extra["settings"] == {**SAC_DEFAULTS, **{k: v for k, v in PENDULUM.items() if k in SAC_DEFAULTS}}
    returns = ds.padded["next", "reward"].squeeze(-1).sum(-1)
    assert torch.allclose(torch.tensor(info.extra["return"]), returns)


def test_rewards_are_the_simulator_s_for_the_recorded_actions(pendulum):
    """The reward of every transition is Pendulum's cost of its observation and recorded action,
    computed by hand: the recorded actions are the executed ones."""
    expected = pendulum_reward(pendulum["observation"], pendulum["action"])
    assert torch.allclose(pendulum["next", "reward"].squeeze(-1), expected, atol=1e-4)
    assert pendulum["action"].abs().max() <= 2.0  # within Pendulum's action box


def test_the_policy_is_trained_between_batches(pendulum):
    """With a learning rate of 0 the uniform steps are the same, and what the policy does after
    the first updates is not: the updates change the policy that collects the data."""
    frozen = collect_sac_run("Pendulum-v1", **{**PENDULUM, "lr": 0.0})
    assert torch.equal(frozen["action"][:100], pendulum["action"][:100])
    assert not torch.allclose(frozen["action"][200:300], pendulum["action"][200:300], atol=1e-3)


def test_same_seed_same_data_other_seed_other_data_global_rng_untouched(pendulum):
    state = torch.random.get_rng_state()
    again = collect_sac_run("Pendulum-v1", **PENDULUM)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert (again == pendulum).all()
    assert DatasetInfo.from_tensordict(again) == DatasetInfo.from_tensordict(pendulum)
    other = collect_sac_run("Pendulum-v1", **{**PENDULUM, "seed": 3})
    assert not torch.equal(other["observation"][0], pendulum["observation"][0])


def test_bad_settings_name_what_is_wrong():
    with pytest.raises(ValueError, match=r"random_steps must be in \[0, steps=50\), got 50"):
        collect_sac_run("Pendulum-v1", steps=50, random_steps=50, progress=False)
    with pytest.raises(ValueError, match=r"steps \(250\) and random_steps \(100\) must be multiples of frames_per_batch \(100\)"):
        collect_sac_run("Pendulum-v1", steps=250, random_steps=100, frames_per_batch=100, progress=False)
    with pytest.raises(ValueError, match="hidden must be >= 1, got 0"):
        collect_sac_run("Pendulum-v1", steps=50, random_steps=10, hidden=0, progress=False)


def test_replay_sac_specs_parse_and_errors_name_the_problem():
    assert parse_replay_spec("replay:sac,steps=2000,lr=1e-3") == {"algorithm": "sac", "steps": 2000, "lr": 1e-3}
    assert parse_replay_spec("replay:sac", "HalfCheetah-v5") == {"algorithm": "sac", **SAC_DEFAULTS}
    with pytest.raises(ValueError, match="KEY one of .*'random_steps'.*got 'iterations=3'"):
        parse_replay_spec("replay:sac,iterations=3")
    with pytest.raises(ValueError, match="unknown algorithm 'td3'"):
        parse_replay_spec("replay:td3")
    with pytest.raises(ValueError, match="hidden must be a int, got '1.5'"):
        BenchmarkConfig(behaviour=("replay:sac,hidden=1.5",), targets=("a", "b", "c"))


def test_record_training_run_runs_the_spec_s_algorithm(pendulum):
    spec = "replay:sac," + ",".join(f"{k}={PENDULUM[k]}" for k in ("steps", "random_steps", "hidden", "batch_size",
                                                                    "frames_per_batch"))
    td = record_training_run("Pendulum-v1", parse_replay_spec(spec, "Pendulum-v1"), seed=0, max_steps=70,
                             progress=False)
    assert (td == pendulum).all()


def test_benchmark_data_from_a_sac_run_is_keyed_by_its_settings(tmp_path):
    logs = []
    c = BenchmarkConfig(env_id="Pendulum-v1", behaviour=("replay:sac,steps=120,random_steps=60,hidden=8,frames_per_batch=60",),
                        targets=("zero", "random,seed=1", "random,seed=2"), max_steps=40, out_dir=str(tmp_path))
    ds = benchmark_store.load_or_collect(c, Path(c.out_dir), {}, logs.append)
    assert len(ds) == 120 and ds.info.extra["algorithm"] == "SAC" and not logs
    key = json.loads((tmp_path / "data_settings.json").read_text())["training_run"]
    assert key == {**SAC_DEFAULTS, "algorithm": "sac", "steps": 120, "random_steps": 60, "hidden": 8,
                   "frames_per_batch": 60}
    assert benchmark_store.load_or_collect(c, Path(c.out_dir), {}, logs.append).num_episodes == ds.num_episodes
    assert logs == [f"reusing dataset from {tmp_path / 'data'}"]


def test_snapshots_are_the_actors_that_collected_each_batch(tmp_path):
    """Each batch's actions are likeliest under the snapshot saved for it (a learning rate high
    enough that the actor changes clearly between batches); the run's data is unchanged."""
    from torchrl_pcm.data.sac_run import sac_actor

    settings = {**PENDULUM, "lr": 1e-2}
    run = collect_sac_run("Pendulum-v1", snapshot_dir=tmp_path, **settings)
    assert (run == collect_sac_run("Pendulum-v1", **settings)).all()
    files = sorted(tmp_path.glob("*.pt"))
    assert [f.name for f in files] == [f"batch_{k:04d}.pt" for k in range(4)]
    actor = sac_actor("Pendulum-v1", hidden=PENDULUM["hidden"])
    batch = PENDULUM["frames_per_batch"]
    likelihood = torch.zeros(3, len(files))  # batches 1-3 (batch 0 is uniform) under each snapshot
    with torch.no_grad():
        for j, f in enumerate(files):
            actor.load_state_dict(torch.load(f, weights_only=True))
            for k in (1, 2, 3):
                rows = run[k * batch:(k + 1) * batch]
                likelihood[k - 1, j] = actor.get_dist(rows.select("observation")).log_prob(rows["action"]).mean()
    assert likelihood.argmax(-1).tolist() == [1, 2, 3]


def hopper_unhealthy(obs: torch.Tensor) -> torch.Tensor:
    """Gymnasium's Hopper-v5 termination, by hand: height <= 0.7, |torso angle| >= 0.2 or a
    position or (clipped) velocity coordinate outside (-100, 100)."""
    return (obs[:, 0] <= 0.7) | (obs[:, 1].abs() >= 0.2) | (obs[:, 1:].abs() >= 100).any(-1)


def test_a_terminating_task_s_run_splits_episodes_where_the_simulator_ended_them():
    """Hopper-v5 (the ``hopper-sac-replay`` preset's task): falls end episodes inside collector
    batches. Each episode ends at the first step whose next state is unhealthy by Gymnasium's own
    rule, steps chain within episodes, and the next episode starts from a fresh reset."""
    run = collect_sac_run("Hopper-v5", steps=300, random_steps=100, hidden=8, batch_size=16, frames_per_batch=100,
                          progress=False)
    ds = TrajectoryDataset(run)
    assert ds.num_episodes > 3 and ds.info.policy_names == [f"sac_{k:04d}" for k in range(ds.num_episodes)]
    assert (run["policy_id"] == run["episode"]).all()
    terminated = run["next", "terminated"].squeeze(-1)
    assert (terminated == hopper_unhealthy(run["next", "observation"])).all()
    last = torch.ones_like(terminated)
    last[:-1] = run["episode"][1:] != run["episode"][:-1]
    assert (last == run["next", "done"].squeeze(-1)).all()  # an episode ends exactly where a step is done
    chained = ~last[:-1]
    assert torch.equal(run["next", "observation"][:-1][chained], run["observation"][1:][chained])
    starts = run["observation"][1:][last[:-1]]  # Hopper resets near its standing pose, noise 0.005
    assert (starts[:, 0] - 1.25).abs().max() < 0.01 and starts[:, 1:].abs().max() < 0.01
    assert ds.info.extra["start_step"] == [0] + (last[:-1].nonzero().flatten() + 1).tolist()
