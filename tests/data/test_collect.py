"""collect against the real env and independent plain-gymnasium loops."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.data.helpers import linear_policy, plain_episode
from torchrl_pcm.data import DatasetInfo, TrajectoryDataset, collect, collect_seeds

ENV = "Hopper-v5"


@pytest.fixture(scope="module")
def load_policy():
    try:
        from torchrl_pcm.policies import load_policy
    except ImportError as err:
        pytest.skip(f"torchrl_pcm.policies.load_policy not importable yet: {err}")
    return load_policy


@pytest.fixture(scope="module")
def two_linear():
    return {"lin_a": linear_policy(11, 3, seed=1, scale=0.3), "lin_b": linear_policy(11, 3, seed=2, scale=0.3)}


@pytest.fixture(scope="module")
def collected(two_linear):
    return collect(ENV, two_linear, num_episodes=3, max_steps=40, seed=5, progress=False, num_envs=2)


def check_layout(td, num_policies, episodes_per_policy):
    n = td.batch_size[0]
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        assert td[key].dtype == torch.float32, key
    assert td["next", "reward"].shape == (n, 1)
    for key in ("terminated", "truncated", "done"):
        assert td["next", key].dtype == torch.bool and td["next", key].shape == (n, 1)
    assert torch.equal(td["next", "done"], td["next", "terminated"] | td["next", "truncated"])
    assert td["episode"].dtype == torch.int64 and td["policy_id"].dtype == torch.int64
    ep = td["episode"]
    ids, counts = torch.unique_consecutive(ep, return_counts=True)
    # each episode is one contiguous block, ids 0..E-1, and ends with exactly one done
    assert ids.tolist() == list(range(num_policies * episodes_per_policy))
    assert torch.equal(torch.unique(ep), ids)
    done = td["next", "done"].squeeze(-1)
    ends = torch.cumsum(counts, 0) - 1
    assert done[ends].all() and int(done.sum()) == len(ids)
    # policy ids: episodes k*E..(k+1)*E-1 belong to policy k
    assert torch.equal(td["policy_id"], ep // episodes_per_policy)
    # within an episode, next.observation is the following step's observation
    same = ep[1:] == ep[:-1]
    assert torch.equal(td["next", "observation"][:-1][same], td["observation"][1:][same])


def test_collect_layout_and_metadata(collected):
    check_layout(collected, 2, 3)
    info = DatasetInfo.from_tensordict(collected)
    assert info.policy_names == ["lin_a", "lin_b"] and info.env_id == ENV
    assert (info.episodes_per_policy, info.max_steps, info.seed) == (3, 40, 5)
    ds = TrajectoryDataset(collected)
    assert ds.num_episodes == 6 and ds.info == info


def test_collect_matches_plain_gymnasium(collected, two_linear):
    """Every episode equals a plain gymnasium episode with seed ``seed + k`` (no reset garbage)."""
    seeds = collect_seeds(5, 6)
    for k in range(6):
        pol = two_linear["lin_a" if k < 3 else "lin_b"]
        ref = plain_episode(pol, seeds[k], 40)
        sub = collected[collected["episode"] == k]
        assert sub.batch_size[0] == len(ref), k
        np.testing.assert_allclose(sub["observation"].numpy(), np.stack([r[0] for r in ref]), atol=1e-5)
        np.testing.assert_allclose(sub["action"].numpy(), np.stack([r[1] for r in ref]), atol=1e-5)
        np.testing.assert_allclose(sub["next", "reward"].squeeze(-1).numpy(), [r[3] for r in ref], rtol=1e-4, atol=1e-4)
        assert sub["next", "terminated"][-1].item() == ref[-1][4]
        assert sub["next", "truncated"][-1].item() == (ref[-1][5] and not ref[-1][4])


def test_truncation_at_max_steps():
    # a small-gain policy keeps Hopper up for more than 15 steps: every episode is cut by max_steps
    pol = linear_policy(11, 3, seed=0, scale=0.01)
    td = collect(ENV, {"p": pol}, num_episodes=3, max_steps=15, seed=0, progress=False)
    assert td.batch_size[0] == 45
    last = torch.arange(14, 45, 15)
    assert td["next", "truncated"][last].all() and td["next", "done"][last].all()
    assert not td["next", "terminated"].any()
    assert int(td["next", "done"].sum()) == 3


def test_collect_reproducible(two_linear, collected):
    again = collect(ENV, two_linear, num_episodes=3, max_steps=40, seed=5, progress=False, num_envs=3)
    # same seed, different batching: identical data
    for key in ("observation", "action", ("next", "observation"), ("next", "reward"), "episode"):
        torch.testing.assert_close(again[key], collected[key], rtol=1e-5, atol=1e-5)
    other = collect(ENV, two_linear, num_episodes=3, max_steps=40, seed=6, progress=False)
    assert not torch.equal(other["observation"][:1], collected["observation"][:1])


def test_zoo_collect_two_policies(zoo_dir, load_policy):
    pols = {"ppo": load_policy(zoo_dir / ENV / "ppo.json"), "sac": load_policy(zoo_dir / ENV / "sac.json")}
    td = collect(ENV, pols, num_episodes=2, max_steps=50, seed=0, progress=False)
    check_layout(td, 2, 2)
    assert DatasetInfo.from_tensordict(td).policy_names == ["ppo", "sac"]
    again = collect(ENV, pols, num_episodes=2, max_steps=50, seed=0, progress=False)
    assert torch.equal(again["observation"], td["observation"]) and torch.equal(again["action"], td["action"])


def test_seeded_random_policies_reproducible():
    try:
        from torchrl_pcm.policies import RandomPolicy
    except ImportError as err:
        pytest.skip(f"torchrl_pcm.policies not importable yet: {err}")
    pols = {"rand": RandomPolicy(3, -1.0, 1.0, seed=0)}
    a = collect(ENV, pols, num_episodes=3, max_steps=20, seed=0, progress=False)
    b = collect(ENV, pols, num_episodes=3, max_steps=20, seed=0, progress=False)
    assert torch.equal(a["action"], b["action"]) and torch.equal(a["observation"], b["observation"])
    assert (a["action"].abs() <= 1).all()


def test_old_keyword_still_works_with_a_deprecation_warning(two_linear, collected):
    with pytest.warns(DeprecationWarning, match=r"episodes_per_policy=.*num_episodes="):
        old = collect(ENV, two_linear, episodes_per_policy=3, max_steps=40, seed=5, progress=False, num_envs=2)
    assert torch.equal(old["observation"], collected["observation"])
    with pytest.raises(TypeError, match="both"):
        collect(ENV, two_linear, 3, episodes_per_policy=3, num_episodes=3)


def test_data_package_does_not_import_evaluation():
    """``torchrl_pcm.data`` sits below ``evaluation``: none of its modules imports it."""
    import ast
    from pathlib import Path

    import torchrl_pcm.data

    offenders = []
    for path in Path(torchrl_pcm.data.__file__).parent.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.name}: {n}" for n in names if n.startswith("torchrl_pcm.evaluation")]
    assert not offenders, offenders


def test_moved_names_still_importable_from_data():
    import importlib

    from torchrl_pcm.envs import env_action_bounds, make_env
    from torchrl_pcm.evaluation import true_value

    factory = importlib.import_module("torchrl_pcm.envs.factory")
    tv = importlib.import_module("torchrl_pcm.evaluation.true_value")

    assert make_env is factory.make_env and env_action_bounds is factory.env_action_bounds
    assert true_value is tv.true_value


# ---------------------------------------------------------------------------- actions outside the bounds
def _fn_policy(fn):
    from tensordict.nn import TensorDictModule

    return TensorDictModule(fn, in_keys=["observation"], out_keys=["action"])


def _hundred(obs):
    return torch.full((*obs.shape[:-1], 3), 100.0)


def _mixed(obs):  # some entries inside [-1, 1], some outside
    return 2.0 * torch.tanh(5.0 * obs[..., :3])


def test_out_of_bounds_actions_are_stored_as_executed():
    """Issue #13: the data holds the executed (clipped) actions, the real env's next
    observations are those of the clipped actions, and the clipping is counted and reported."""
    import gymnasium as gym

    from torchrl_pcm.data.collect import ClippedActionsWarning

    fns = {"hundred": _hundred, "mixed": _mixed}
    with pytest.warns(ClippedActionsWarning) as caught:
        td = collect(ENV, {k: _fn_policy(f) for k, f in fns.items()}, num_episodes=2, max_steps=25, seed=3,
                     progress=False, num_envs=2)
    env = gym.make(ENV)
    low, high = env.action_space.low, env.action_space.high
    assert (td["action"] >= torch.as_tensor(low)).all() and (td["action"] <= torch.as_tensor(high)).all()
    seeds = collect_seeds(3, 4)
    expected = {}
    for pid, (name, fn) in enumerate(fns.items()):
        outside = total = 0
        for j in range(2):
            k = pid * 2 + j
            sub = td[td["episode"] == k]
            obs, _ = env.reset(seed=seeds[k])
            for t in range(sub.batch_size[0]):
                raw = fn(torch.as_tensor(obs, dtype=torch.float32)).numpy()
                outside += int(((raw < low) | (raw > high)).sum())
                total += raw.size
                executed = np.clip(raw, low, high)
                np.testing.assert_array_equal(sub["action"][t].numpy(), executed)
                obs, reward, term, trunc, _ = env.step(executed)
                np.testing.assert_array_equal(sub["next", "observation"][t].numpy(), obs.astype(np.float32))
                assert sub["next", "reward"][t].item() == pytest.approx(reward, rel=1e-6)
        expected[name] = {"entries": outside, "of": total, "fraction": outside / total}
    env.close()
    assert DatasetInfo.from_tensordict(td).extra["clipped_actions"] == expected
    assert expected["hundred"]["fraction"] == 1.0 and 0 < expected["mixed"]["fraction"] < 1
    # one warning per policy, one line each, naming the policy and the fraction
    messages = [str(w.message) for w in caught if issubclass(w.category, ClippedActionsWarning)]
    assert len(messages) == 2 and all("\n" not in m for m in messages)
    for name, m in zip(fns, messages):
        assert f"{name!r}" in m and f"{100 * expected[name]['fraction']:.3g}%" in m


def test_in_bounds_policies_are_not_warned_about(two_linear, collected):
    import warnings

    from torchrl_pcm.data.collect import ClippedActionsWarning

    with warnings.catch_warnings():
        warnings.simplefilter("error", ClippedActionsWarning)
        collect(ENV, two_linear, num_episodes=1, max_steps=5, seed=5, progress=False)
    report = DatasetInfo.from_tensordict(collected).extra["clipped_actions"]
    n = {name: int((collected["policy_id"] == i).sum()) * 3 for i, name in enumerate(two_linear)}
    assert report == {name: {"entries": 0, "of": n[name], "fraction": 0.0} for name in two_linear}


def test_collect_command_reports_clipping_in_one_line(tmp_path, capsys):
    from torch import nn

    from torchrl_pcm.cli import main

    lin = nn.Linear(11, 3)
    with torch.no_grad():
        lin.weight.zero_()
        lin.bias.fill_(100.0)
    torch.save(lin, tmp_path / "hundred.pt")  # a whole module: actions of 100 for every state
    out = tmp_path / "data"
    assert main(["collect", "--env", ENV, "--policy", str(tmp_path / "hundred.pt"), "--policy", "zero",
                 "--episodes", "1", "--max-steps", "5", "--out", str(out), "--quiet"]) == 0
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("torchrl-pcm collect: warning: "), lines
    assert "'hundred'" in lines[0] and "100%" in lines[0] and "'zero'" not in lines[0]
    ds = TrajectoryDataset.load(out)
    assert float(ds.data["action"].abs().max()) <= 1.0
    assert ds.info.extra["clipped_actions"]["hundred"]["fraction"] == 1.0
