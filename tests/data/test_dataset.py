"""TrajectoryDataset: validation, episodes, stats, split, layout adapters (save/load: test_storage.py)."""

from __future__ import annotations

import json
import re
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer

from tests.data.helpers import d4rl_layout, minari_layout, transitions
from torchrl_pcm.data import DatasetInfo, TrajectoryDataset, collect

LENGTHS = [4, 7, 2, 5, 3]


@pytest.fixture
def td():
    return transitions(LENGTHS, terminated_last=[True, False, True, False, True], policy_ids=[0, 0, 1, 1, 1])


@pytest.fixture
def ds(td):
    return TrajectoryDataset(td, info=DatasetInfo(env_id="Synthetic-v0", policy_names=["a", "b"]))


def test_episode_views(ds, td):
    assert len(ds) == sum(LENGTHS) and ds.num_episodes == 5
    starts = torch.cumsum(torch.tensor([0] + LENGTHS[:-1]), 0)
    assert ds.episode_bounds.tolist() == [[int(s), n] for s, n in zip(starts, LENGTHS)]
    torch.testing.assert_close(ds.initial_observations, td["observation"][starts])
    assert ds.episode_policy_ids.tolist() == [0, 0, 1, 1, 1]
    assert ds.data["pcm", "valid_next"].all()


def test_episodes_padding_and_mask(ds, td):
    b = ds.episodes([1, 2])
    assert b.batch_size == torch.Size([2, 7])
    mask = b["pcm", "mask"]
    assert mask.dtype == torch.bool and mask.sum(-1).tolist() == [7, 2]
    assert not mask[1, 2:].any()
    rows = td[td["episode"] == 2]
    torch.testing.assert_close(b["observation"][1, :2], rows["observation"])
    torch.testing.assert_close(b["next", "reward"][1, :2], rows["next", "reward"])
    assert (b["observation"][1, 2:] == 0).all()
    for key in ("action", ("next", "observation"), ("next", "terminated"), ("pcm", "valid_next"), "policy_id"):
        assert key in b.keys(include_nested=True)
    assert b["policy_id"][1, 0].item() == 1
    assert ds.episodes([2]).batch_size == torch.Size([1, 2])  # padded only to the longest selected
    assert ds.episodes().batch_size == torch.Size([5, 7])


def test_stats_match_independent_computation(ds, td):
    s = ds.stats
    obs = td["observation"].double()
    torch.testing.assert_close(s.obs_mean, obs.mean(0).float())
    torch.testing.assert_close(s.obs_std, obs.std(0, unbiased=False).float())
    delta = (td["next", "observation"] - td["observation"]).double()
    torch.testing.assert_close(s.delta_mean, delta.mean(0).float())
    torch.testing.assert_close(s.reward_std, td["next", "reward"].double().std(0, unbiased=False).float())
    seen = torch.cat([td["observation"], td["next", "observation"]])  # every state in the data
    torch.testing.assert_close(s.obs_min, seen.min(0).values)
    torch.testing.assert_close(s.obs_max, seen.max(0).values)
    # constant feature: std floored at eps, not zero
    td2 = td.clone()
    td2["observation"][:, 0] = 1.0
    assert TrajectoryDataset(td2).stats.obs_std[0].item() == pytest.approx(1e-6)
    assert json.loads(json.dumps(s.to_dict()))["eps"] == s.eps


def test_split_by_episode_seeded(td):
    big = transitions([3] * 20, seed=1)
    ds = TrajectoryDataset(big)
    train, hold = ds.split(0.25, seed=0)
    assert (train.num_episodes, hold.num_episodes) == (15, 5)
    tr, ho = set(train.episode_ids.tolist()), set(hold.episode_ids.tolist())
    assert tr.isdisjoint(ho) and tr | ho == set(range(20))
    assert len(train) + len(hold) == len(ds)
    assert hold.episode_ids.tolist() == ds.split(0.25, seed=0)[1].episode_ids.tolist()
    assert hold.episode_ids.tolist() != ds.split(0.25, seed=1)[1].episode_ids.tolist()
    small = TrajectoryDataset(transitions([2, 2], seed=2))
    a, b = small.split(0.01)
    assert (a.num_episodes, b.num_episodes) == (1, 1)
    with pytest.raises(ValueError, match="at least 2 episodes"):
        TrajectoryDataset(transitions([2])).split()


def test_split_by_policies_holds_out_whole_policies():
    # 12 episodes of 4 policies with 6, 3, 2 and 1 episodes
    ids = [0] * 6 + [1] * 3 + [2] * 2 + [3]
    ds = TrajectoryDataset(transitions([3] * 12, seed=4, policy_ids=ids))
    for seed in range(6):
        train, hold = ds.split(0.25, seed=seed, by="policies")
        held = set(hold.episode_policy_ids.tolist())
        assert held.isdisjoint(train.episode_policy_ids.tolist())  # no policy on both sides
        assert train.num_episodes + hold.num_episodes == 12
        assert hold.num_episodes == sum(ids.count(p) for p in held)  # every episode of each held policy
        # policies are added until they reach 3 episodes: without the last one added it falls short
        assert hold.num_episodes >= 3 and any(hold.num_episodes - ids.count(p) < 3 for p in held)
    # a fraction no policy subset below all of them reaches still leaves one policy to train on
    train, hold = ds.split(0.95, seed=0, by="policies")
    assert len(set(train.episode_policy_ids.tolist())) == 1
    # one episode per policy: the same episodes as the random split of the same seed
    one_each = TrajectoryDataset(transitions([3] * 10, seed=5, policy_ids=list(range(10))))
    assert (one_each.split(0.3, seed=2, by="policies")[1].episode_ids.tolist()
            == one_each.split(0.3, seed=2)[1].episode_ids.tolist())
    with pytest.raises(ValueError, match="at least 2 behaviour policies"):
        TrajectoryDataset(transitions([3] * 4, seed=6)).split(by="policies")


def test_split_latest_is_the_last_episodes_for_every_seed():
    ds = TrajectoryDataset(transitions([3, 4, 2, 5, 3, 2, 4, 3, 3, 2], seed=7))
    train, hold = ds.split(0.2, seed=0, by="latest")
    assert hold.episode_ids.tolist() == [8, 9] and train.episode_ids.tolist() == list(range(8))
    assert ds.split(0.2, seed=5, by="latest")[1].episode_ids.tolist() == [8, 9]
    torch.testing.assert_close(hold.data["observation"], ds.data["observation"][-5:])
    with pytest.raises(ValueError, match=r"by=\) must be one of .*'latest'.*got 'last'"):
        ds.split(0.2, by="last")


def test_collect_info_survives_constructor_and_save(tmp_path):
    from tests.data.helpers import linear_policy
    from torchrl_pcm.data import collect

    td = collect("Pendulum-v1", {"p": linear_policy(3, 1, seed=0)}, num_episodes=2, max_steps=6, seed=3, progress=False)
    ds = TrajectoryDataset(td)
    assert ds.info.env_id == "Pendulum-v1" and ds.info.seed == 3 and ds.info.source == "collect"
    ds.save(tmp_path / "d")
    info = TrajectoryDataset.load(tmp_path / "d").info
    assert (info.env_id, info.policy_names, info.episodes_per_policy, info.max_steps, info.seed) == ("Pendulum-v1", ["p"], 2, 6, 3)
    assert json.loads((tmp_path / "d" / "dataset.json").read_text())["info"]["env_id"] == "Pendulum-v1"


# ---------------------------------------------------------------- validation errors
def test_error_empty():
    with pytest.raises(ValueError, match="empty"):
        TrajectoryDataset(transitions([3])[:0])


@pytest.mark.parametrize("key", ["action", ("next", "reward"), ("next", "observation")])
def test_error_missing_key(td, key):
    with pytest.raises(KeyError, match=repr(key) if isinstance(key, tuple) else f"'{key}'"):
        TrajectoryDataset(td.exclude(key))


def test_error_missing_done(td):
    with pytest.raises(KeyError, match="terminated"):
        TrajectoryDataset(td.exclude(("next", "terminated"), ("next", "done")))


def test_error_obs_shape_mismatch(td):
    bad = td.clone()
    bad["next"] = bad["next"].exclude("observation")
    bad["next", "observation"] = torch.zeros(len(td), 4)
    with pytest.raises(ValueError, match=r"\('next', 'observation'\) has shape \[21, 4\].*\[21, 3\]"):
        TrajectoryDataset(bad)


def test_error_nonfinite(td):
    bad = td.clone()
    bad["action"][6, 1] = float("nan")
    bad["action"][9, 0] = float("inf")
    bad["action"][9, 1] = float("inf")
    with pytest.raises(ValueError, match=r"'action' has 3 non-finite.*2 transition.*first at index 6"):
        TrajectoryDataset(bad)
    bad = td.clone()
    bad["next", "reward"][3] = float("nan")
    with pytest.raises(ValueError, match=r"\('next', 'reward'\).*first at index 3"):
        TrajectoryDataset(bad)


def test_error_float64_overflow_is_reported():
    td = minari_layout(transitions([3, 3]))
    td["observation"][4, 0] = 1e300
    with pytest.raises(ValueError, match="'observation'.*index 4.*float32"):
        TrajectoryDataset.from_minari(td)


def test_error_episode_without_end(td):
    bad = td.clone()
    last_of_ep1 = 4 + 7 - 1
    bad["next", "truncated"][last_of_ep1] = False
    bad["next", "done"][last_of_ep1] = False
    with pytest.raises(ValueError, match=r"without an end.*episode id\(s\) 1\b.*truncate_unfinished=True"):
        TrajectoryDataset(bad)
    ok = TrajectoryDataset(bad, truncate_unfinished=True)
    assert ok.data["next", "truncated"][last_of_ep1].item() and ok.data["next", "done"][last_of_ep1].item()
    assert ok.num_episodes == 5


def test_error_done_inside_episode(td):
    bad = td.clone()
    bad["next", "terminated"][1] = True
    bad["next", "done"][1] = True
    with pytest.raises(ValueError, match="episode 0 has done=True at a step that is not its last"):
        TrajectoryDataset(bad)


# ---------------------------------------------------------------- layouts
def test_d4rl_layout(td):
    d4 = d4rl_layout(td)
    ds = TrajectoryDataset.from_d4rl(d4)
    assert ds.info.source == "d4rl" and ds.num_episodes == 5
    assert ds.episode_lengths.tolist() == LENGTHS
    valid = ds.data["pcm", "valid_next"]
    done = td["next", "done"].squeeze(-1)
    assert torch.equal(valid, ~done)
    # the zeroed next observations are excluded from the delta statistics
    delta = (td["next", "observation"] - td["observation"])[~done].double()
    torch.testing.assert_close(ds.stats.delta_mean, delta.mean(0).float())
    assert ds.episodes([0])["pcm", "valid_next"][0].tolist() == [True, True, True, False]
    assert torch.equal(ds.data["next", "terminated"], td["next", "terminated"])
    # a dataset cut mid-episode: the last episode is marked truncated by default
    cut = TrajectoryDataset.from_d4rl(d4[:-1])
    assert cut.num_episodes == 5 and cut.data["next", "truncated"][-1].item()
    assert cut.data["pcm", "valid_next"][-1].item()  # its next observation is real


def test_minari_layout(td):
    mi = minari_layout(td)
    ds = TrajectoryDataset.from_minari(mi)
    assert ds.info.source == "minari"
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        assert ds.data[key].dtype == torch.float32
    torch.testing.assert_close(ds.data["observation"], td["observation"])
    assert ds.data["pcm", "valid_next"].all()
    assert "info" not in ds.data.keys() and "index" not in ds.data.keys()
    assert ds.episode_ids.tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(KeyError, match="episode"):
        TrajectoryDataset.from_minari(mi.exclude("episode"))


def test_episode_key_groups_interleaved_rows():
    a = transitions([3, 3], episode_ids=[7, 9], seed=4)
    order = torch.tensor([0, 3, 1, 4, 2, 5])  # two envs written alternately
    ds = TrajectoryDataset(a[order])
    assert ds.episode_ids.tolist() == [7, 9] and ds.episode_lengths.tolist() == [3, 3]
    torch.testing.assert_close(ds.data["observation"], a["observation"])


def test_replay_buffer_adapters(td):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
    rb.extend(td)
    ds = TrajectoryDataset.from_replay_buffer(rb)
    assert ds.info.source == "replay_buffer" and ds.num_episodes == 5
    torch.testing.assert_close(ds.data["observation"], td["observation"])
    rb2 = ReplayBuffer(storage=LazyTensorStorage(100))
    rb2.extend(td.exclude("episode"))
    assert TrajectoryDataset.from_replay_buffer(rb2).episode_lengths.tolist() == LENGTHS
    # a ring buffer that wrapped around is read oldest first
    ring = TensorDictReplayBuffer(storage=LazyTensorStorage(15))
    ring.extend(td)
    got = TrajectoryDataset.from_replay_buffer(ring, truncate_unfinished=True)
    assert len(got) == 15
    torch.testing.assert_close(got.data["observation"], td["observation"][-15:])
    with pytest.raises(ValueError, match="empty"):
        TrajectoryDataset.from_replay_buffer(TensorDictReplayBuffer(storage=LazyTensorStorage(10)))


def test_generic_without_episode_key_splits_at_done(td):
    plain = td.exclude("episode", "policy_id")
    plain["next"] = plain["next"].exclude("truncated", "terminated")
    ds = TrajectoryDataset(plain)
    assert ds.episode_lengths.tolist() == LENGTHS
    # only `done`: counted as terminated (no way to tell a timeout)
    assert ds.data["next", "terminated"].sum().item() == 5
    assert isinstance(ds.data, TensorDict)


def test_replay_buffer_filled_from_collect_keeps_its_metadata():
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from torchrl_pcm.data import collect
    from torchrl_pcm.policies import ZeroPolicy

    td = collect("Hopper-v5", {"zero": ZeroPolicy(3)}, 2, max_steps=15, progress=False)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
    rb.extend(td)
    ds = TrajectoryDataset.from_replay_buffer(rb)
    assert ds.info.env_id == "Hopper-v5" and ds.policy_names == ["zero"]
    assert ds.info.source == "replay_buffer" and ds.num_episodes == 2


# ---------------------------------------------------------------- issue #13: input safety
@pytest.mark.parametrize("key", [("next", "done"), ("next", "terminated"), ("next", "truncated")])
def test_float_flag_is_rejected_naming_the_key(td, key):
    bad = td.clone()
    bad[key] = bad[key].float() * 0.5  # 0.5 would read as True with .bool()
    with pytest.raises(ValueError, match=re.escape(repr(key)) + r" holds float values"):
        TrajectoryDataset(bad)


def test_integer_flags_must_be_zero_or_one(td):
    ok = td.clone()
    ok["next", "done"] = ok["next", "done"].long()
    assert TrajectoryDataset(ok).num_episodes == 5
    bad = td.clone()
    bad["next", "done"] = bad["next", "done"].long() * 2
    with pytest.raises(ValueError, match=r"\('next', 'done'\) holds values other than 0 and 1"):
        TrajectoryDataset(bad)


def test_replay_buffer_with_d4rl_zeroed_next_observations_marks_them_invalid(td):
    d4 = d4rl_layout(td)  # ("next", "observation") zeroed wherever done, no episode key
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
    rb.extend(d4)
    with pytest.warns(UserWarning, match=r"5 episode-end step\(s\).*all-zero"):
        ds = TrajectoryDataset.from_replay_buffer(rb, info=DatasetInfo(env_id="Synthetic-v0"))
    done = td["next", "done"].squeeze(-1)
    assert torch.equal(ds.data["pcm", "valid_next"], ~done)
    assert ds.episode_lengths.tolist() == LENGTHS
    # the same statistics as the D4RL adapter: the zeros never enter the deltas
    torch.testing.assert_close(ds.stats.delta_mean, TrajectoryDataset.from_d4rl(d4, info=ds.info).stats.delta_mean)
    assert not (d4["next", "observation"][done] != 0).any()  # the input is untouched
    # real next observations: nothing marked, no warning
    rb2 = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
    rb2.extend(td)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert TrajectoryDataset.from_replay_buffer(rb2, info=ds.info).data["pcm", "valid_next"].all()


def test_missing_env_id_warns_once_with_consequence_and_fix(td):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = TrajectoryDataset(td)
        train, hold = ds.split(0.4, seed=0)
        ds.subset([0, 1])
    messages = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert len(messages) == 1, messages
    assert "no env_id" in messages[0] and "termination rule" in messages[0]
    assert "action bounds" in messages[0] and "DatasetInfo(env_id=" in messages[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        TrajectoryDataset(td, info=DatasetInfo(env_id="Synthetic-v0"))


def test_terminal_states_lie_inside_the_clamp_range_so_the_rule_can_fire():
    # a random Hopper falls within a few dozen steps; the fallen states exist only as next observations
    from torchrl_pcm.envs import ImaginedStep, termination_fn
    from torchrl_pcm.policies import RandomPolicy
    from torchrl_pcm.training import build_model

    data = TrajectoryDataset(collect("Hopper-v5", {"r": RandomPolicy(3, -1.0, 1.0, seed=0)},
                                     num_episodes=4, max_steps=200, progress=False))
    terminal = data.data["next", "observation"][data.data["next", "terminated"].squeeze(-1)]
    assert terminal.shape[0] == 4
    step = ImaginedStep(build_model(data, policy_conditioned=False, hidden_size=8), env_id="Hopper-v5",
                        obs_margin=0.0)
    low, high = step.observation_bounds()
    clamped = torch.clamp(terminal, low, high)
    torch.testing.assert_close(clamped, terminal)
    assert bool(termination_fn("Hopper-v5")(clamped).all())
