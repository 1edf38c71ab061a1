import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from torchrl_pcm.policies import (
    POLICY_SPEC_HELP,
    EpsilonRandom,
    GaussianNoise,
    ParameterNoise,
    RandomPolicy,
    ZeroPolicy,
    load_builtin_policy,
    load_policy,
    make_policy,
    parse_policy_spec,
)

from ._helpers import write_policy

ENV = "Hopper-v5"


def act(policy, obs):
    return policy(TensorDict(observation=obs, batch_size=obs.shape[:-1]))["action"]


@pytest.fixture()
def hopper_file(tmp_path):
    return write_policy(tmp_path, name="mine", obs_dim=11, act_dim=3, env_id=ENV)


def test_parse():
    assert parse_policy_spec("a/b/ppo.json") == ("a/b/ppo.json", [], None)
    assert parse_policy_spec("builtin:x+gauss=0.2,seed=3+eps=0.5@nm") == (
        "builtin:x", [("gauss", 0.2, 3), ("eps", 0.5, 0)], "nm")
    # '@' inside a directory name is not a name separator
    assert parse_policy_spec("runs/a@b/pol.json") == ("runs/a@b/pol.json", [], None)


def test_zoo_path_source(hopper_file):
    obs = torch.randn(5, 11)
    for spec in (str(hopper_file), str(hopper_file.with_suffix("")), str(hopper_file.with_suffix(".npz"))):
        name, policy = make_policy(spec, ENV)
        assert name == "mine"
        assert torch.equal(act(policy, obs), act(load_policy(hopper_file), obs))


def test_builtin_source_and_perturbations(hopper_file):
    obs = torch.randn(50, 11)
    name, policy = make_policy("builtin:hopper_ars_300", ENV)
    assert name == "hopper_ars_300"
    assert torch.equal(act(policy, obs), act(load_builtin_policy(ENV, "hopper_ars_300"), obs))

    name, policy = make_policy(f"{hopper_file}+gauss=0.3,seed=2+eps=0.5@noisy", ENV)
    assert name == "noisy"
    assert isinstance(policy, EpsilonRandom) and policy.epsilon == 0.5 and policy.seed == 0
    assert isinstance(policy.policy, GaussianNoise) and policy.policy.sigma == 0.3 and policy.policy.seed == 2
    ref = GaussianNoise(load_policy(hopper_file), 0.3, -1.0, 1.0, seed=2)
    ref = EpsilonRandom(ref, 0.5, -1.0, 1.0, seed=0)
    assert torch.equal(act(policy, obs), act(ref, obs))

    name, policy = make_policy(f"{hopper_file}+param=0.05,seed=7", ENV)
    assert name == "mine+param=0.05,seed=7"
    assert isinstance(policy, ParameterNoise)
    assert torch.equal(act(policy, obs), act(ParameterNoise(load_policy(hopper_file), 0.05, seed=7), obs))


def test_random_and_zero():
    name, policy = make_policy("random", ENV, action_low=-0.5, action_high=0.5)
    assert name == "random" and isinstance(policy, RandomPolicy) and policy.act_dim == 3
    a = act(policy, torch.zeros(100, 11))
    assert a.shape == (100, 3) and a.abs().max() <= 0.5
    name, p2 = make_policy("random,seed=4", ENV)
    assert name == "random_s4" and p2.seed == 4
    name, policy = make_policy("zero+gauss=0.1", ENV)
    assert name == "zero+gauss=0.1"
    assert isinstance(policy.policy, ZeroPolicy)
    assert act(policy, torch.zeros(7, 11)).shape == (7, 3)


class Doubler(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(11, 3)

    def forward(self, obs):
        return torch.tanh(self.lin(obs))


def test_torch_saved_modules(tmp_path):
    obs = torch.randn(4, 11)
    net = Doubler()
    torch.save(net, tmp_path / "plain.pt")
    name, policy = make_policy(str(tmp_path / "plain.pt") + "+eps=0", ENV)
    assert name == "plain+eps=0"
    assert isinstance(policy.policy, TensorDictModule)
    assert torch.allclose(act(policy, obs), net(obs))

    tdm = TensorDictModule(net, in_keys=["observation"], out_keys=["action"])
    torch.save(tdm, tmp_path / "tdm.pth")
    name, policy = make_policy(str(tmp_path / "tdm.pth"), ENV)
    assert name == "tdm" and isinstance(policy, TensorDictModuleBase)
    assert torch.allclose(act(policy, obs), net(obs))

    torch.save(net.state_dict(), tmp_path / "sd.pt")
    with pytest.raises(ValueError, match=r"sd\.pt holds a state_dict.*factory"):
        make_policy(str(tmp_path / "sd.pt"), ENV)


@pytest.mark.parametrize("spec,exc,pattern", [
    ("builtin:hopper_ars_300+noise=0.1", ValueError, r"unknown perturbation 'noise=0.1'"),
    ("builtin:hopper_ars_300+gauss", ValueError, r"unknown perturbation 'gauss'"),
    ("builtin:hopper_ars_300+gauss=abc", ValueError, r"gauss \(sigma\) must be a number, got 'abc'"),
    ("builtin:hopper_ars_300+gauss=0.1,seed=x", ValueError, r"seed must be an integer, got 'x'"),
    ("builtin:hopper_ars_300+gauss=0.1,foo=1", ValueError, r"unknown option 'foo=1'"),
    ("builtin:hopper_ars_300+eps=2", ValueError, r"epsilon must be <= 1"),
    ("builtin:hopper_ars_300+gauss=-1", ValueError, r"sigma must be >= 0"),
    ("builtin:nope", KeyError, r"unknown built-in policy 'nope'.*hopper_ars_010"),
    ("does/not/exist.json", FileNotFoundError, r"does/not/exist\.json"),
    ("missing.pt", FileNotFoundError, r"missing\.pt"),
    ("sb3:missing.zip", FileNotFoundError, r"missing\.zip"),
    ("", ValueError, r"non-empty"),
    ("+gauss=0.1", ValueError, r"missing SOURCE"),
])
def test_errors(spec, exc, pattern):
    with pytest.raises(exc, match=pattern):
        make_policy(spec, ENV)


def test_env_mismatch(hopper_file):
    with pytest.raises(ValueError, match=r"made for 'Hopper-v5', not for 'HalfCheetah-v5'"):
        make_policy(str(hopper_file), "HalfCheetah-v5")


def test_help_mentions_every_form():
    for token in ("builtin:", "random", "zero", ".pt", "sb3:", "gauss=", "eps=", "param=", "seed=", "@NAME"):
        assert token in POLICY_SPEC_HELP


def test_at_name_is_taken_whole(tmp_path):
    # the name the package derives by default ("ppo+gauss=0.3") is a valid @NAME, '+' and all
    path = write_policy(tmp_path, name="ppo", obs_dim=11, act_dim=3, env_id=ENV)
    derived, plain = make_policy(f"{path}+gauss=0.3", ENV)
    assert parse_policy_spec(f"{path}+gauss=0.3@{derived}") == (str(path), [("gauss", 0.3, 0)], derived)
    name, named = make_policy(f"{path}+gauss=0.3@{derived}", ENV)
    assert name == derived == "ppo+gauss=0.3"
    obs = torch.randn(20, 11)
    assert torch.equal(act(named, obs), act(plain, obs))
    # every piece after the last '@' belongs to the name, perturbation-like or not
    assert parse_policy_spec("zero+eps=0.1@a+b,c=1")[2] == "a+b,c=1"
