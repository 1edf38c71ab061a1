"""TorchRL checkpoints as saved in practice: a state_dict file plus the code that builds the
module (a factory), through ``load_policy``, policy specs and the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_pcm.policies import load_policy, make_policy
from torchrl_pcm.policies.torch_file import resolve_factory

from . import _factories

REPO = Path(__file__).resolve().parents[2]
FACTORY = "tests.policies._factories:make_actor"


def _act(policy, obs):
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy(TensorDict(observation=obs, batch_size=obs.shape[:-1]))["action"]


@pytest.fixture
def saved_actor(tmp_path):
    torch.manual_seed(3)
    actor = _factories.make_actor()
    path = tmp_path / "actor.pt"
    torch.save(actor.state_dict(), path)
    return actor, path


def test_state_dict_with_factory_acts_like_the_original(saved_actor):
    actor, path = saved_actor
    obs = torch.randn(64, 11) * 3
    expected = _act(actor, obs)
    assert expected.abs().max() <= 1.0 and expected.std() > 0.05
    for factory in (FACTORY, "tests.policies._factories.make_actor", _factories.make_actor):
        policy = load_policy(path, factory=factory)
        assert policy.name == "actor" and policy.path == str(path)
        assert torch.equal(_act(policy, obs), expected)
        # deterministic by default (ProbabilisticActor's default interaction), as rollouts use it
        with torch.no_grad():
            assert torch.equal(policy(TensorDict(observation=obs, batch_size=[64]))["action"], expected)
    # {"state_dict": ...} checkpoints (a dict with more entries) load as well
    torch.save({"state_dict": actor.state_dict(), "step": 10}, path.with_name("ckpt.pt"))
    assert torch.equal(_act(load_policy(path.with_name("ckpt.pt"), factory=FACTORY), obs), expected)


def test_factories_taking_env_id(tmp_path):
    torch.manual_seed(0)
    actor = _factories.make_actor(17, 6)
    torch.save(actor.state_dict(), tmp_path / "cheetah.pt")
    obs = torch.randn(5, 17)
    for name in ("make_actor_for", "make_actor_kw"):
        policy = load_policy(tmp_path / "cheetah.pt", factory=f"tests.policies._factories:{name}",
                             env_id="HalfCheetah-v5")
        assert torch.equal(_act(policy, obs), _act(actor, obs))
    # a plain nn.Module from the factory is wrapped to read "observation" and write "action"
    mlp = _factories.make_mlp()
    torch.save(mlp.state_dict(), tmp_path / "mlp.pt")
    policy = load_policy(tmp_path / "mlp.pt", factory="tests.policies._factories:make_mlp")
    assert policy.in_keys == ["observation"] and policy.out_keys == ["action"]
    assert torch.equal(_act(policy, obs[:, :11]), mlp(obs[:, :11]))


def test_spec_suffix_and_default_factory(saved_actor):
    actor, path = saved_actor
    obs = torch.randn(8, 11)
    name, policy = make_policy(f"{path},factory={FACTORY}+param=0@noisy", "Hopper-v5")
    assert name == "noisy" and torch.equal(_act(policy, obs), _act(actor, obs))
    name, policy = make_policy(str(path), "Hopper-v5", factory=FACTORY)
    assert name == "actor" and torch.equal(_act(policy, obs), _act(actor, obs))
    # the spec's own factory wins over the default
    name, policy = make_policy(f"{path},factory={FACTORY}", "Hopper-v5", factory="tests.policies._factories:make_mlp")
    assert torch.equal(_act(policy, obs), _act(actor, obs))


def test_errors(saved_actor, tmp_path):
    _, path = saved_actor
    with pytest.raises(ValueError, match=r"actor\.pt holds a state_dict.*pass the code that builds the module.*factory="):
        load_policy(path)
    with pytest.raises(ValueError, match="does not fit the factory's module"):
        load_policy(path, factory="tests.policies._factories:make_mlp")
    with pytest.raises(ImportError, match="cannot import 'no_such_pkg.nets'"):
        load_policy(path, factory="no_such_pkg.nets:make_actor")
    with pytest.raises(ValueError, match="has no attribute 'nope'"):
        resolve_factory("tests.policies._factories:nope")
    with pytest.raises(ValueError, match="is not callable"):
        resolve_factory("tests.policies._factories:NOT_CALLABLE")
    with pytest.raises(ValueError, match="unknown option 'factroy=x'"):
        make_policy(f"{path},factroy=x", "Hopper-v5")
    torch.save(nn.Linear(11, 3), tmp_path / "whole.pt")  # a whole module: no factory wanted
    with pytest.raises(ValueError, match="whole pickled module.*drop the factory"):
        load_policy(tmp_path / "whole.pt", factory=FACTORY)
    with pytest.raises(ValueError, match="factory= applies to .pt/.pth"):
        load_policy(tmp_path / "p.json", factory=FACTORY)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "torchrl_pcm.cli", *args], capture_output=True,
                          text=True, cwd=str(REPO))


def test_cli_policy_factory(saved_actor, tmp_path):
    _, path = saved_actor
    res = _cli("true-value", "--env", "Hopper-v5", "--policy", str(path), "--episodes", "1",
               "--max-steps", "20", "--quiet")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "holds a state_dict" in res.stderr and "--policy-factory" in res.stderr
    out = tmp_path / "tv.json"
    res = _cli("true-value", "--env", "Hopper-v5", "--policy", str(path), "--policy-factory", FACTORY,
               "--episodes", "1", "--max-steps", "20", "--quiet", "--json", str(out))
    assert res.returncode == 0, res.stderr
    assert json.loads(out.read_text())["actor"]["lengths"][0] >= 1


def test_a_pt_path_with_commas(tmp_path):
    # only ",factory=" splits a PATH.pt spec: commas elsewhere belong to the path
    torch.manual_seed(5)
    actor = _factories.make_actor()
    folder = tmp_path / "run,seed=1"
    folder.mkdir()
    path = folder / "actor,final.pt"
    torch.save(actor.state_dict(), path)
    obs = torch.randn(6, 11)
    name, policy = make_policy(f"{path},factory={FACTORY}", "Hopper-v5")
    assert name == "actor,final" and torch.equal(_act(policy, obs), _act(actor, obs))
    name, policy = make_policy(f"{path}+param=0@a", "Hopper-v5", factory=FACTORY)
    assert name == "a" and torch.equal(_act(policy, obs), _act(actor, obs))
    torch.save(nn.Linear(11, 3), folder / "whole,1.pt")  # a whole module: no factory at all
    name, policy = make_policy(str(folder / "whole,1.pt"), "Hopper-v5")
    assert name == "whole,1" and policy(TensorDict(observation=obs, batch_size=[6]))["action"].shape == (6, 3)
    with pytest.raises(ValueError, match="unexpected 'seed=2' after factory="):
        make_policy(f"{path},factory={FACTORY},seed=2", "Hopper-v5")


def _random_bytes(seed: int, header: bytes = b"") -> bytes:
    import random

    rng = random.Random(seed)
    data = bytes(rng.randrange(256) for _ in range(512))
    return header + data[len(header):]


# random bytes, and random bytes behind the legacy torch.save header (b"\x80\x02", a pickle of
# protocol 2): these seeds make torch.load raise UnpicklingError, ValueError, IndexError,
# OverflowError and UnicodeDecodeError (the CLI used to show a traceback for some of them)
RANDOM_FILES = [(seed, b"") for seed in (0, 8, 15, 33)] + [(seed, b"\x80\x02") for seed in (0, 1, 6, 33, 42)]


@pytest.mark.parametrize("seed,header", RANDOM_FILES, ids=[f"{h.hex() or 'raw'}-{s}" for s, h in RANDOM_FILES])
def test_a_pt_of_random_bytes_is_one_clear_line(seed, header, tmp_path, capsys):
    from torchrl_pcm.cli import main

    path = tmp_path / "random.pt"
    path.write_bytes(_random_bytes(seed, header))
    for spec in (str(path), f"{path},factory={FACTORY}"):
        rc = main(["true-value", "--env", "Hopper-v5", "--policy", spec, "--episodes", "1", "--max-steps", "5",
                   "--quiet"])
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip()]
        assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
        assert str(path) in lines[0] and "corrupt or not a torch.save file" in lines[0], lines[0]
