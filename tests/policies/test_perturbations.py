import copy
import io

import pytest
import torch
from tensordict import TensorDict

from torchrl_pcm.policies import (
    EpsilonRandom,
    GaussianNoise,
    ParameterNoise,
    RandomPolicy,
    ZeroPolicy,
    load_policy,
)

from ._helpers import write_policy


@pytest.fixture()
def base(tmp_path):
    return load_policy(write_policy(tmp_path, obs_dim=4, act_dim=2, activations=("tanh", "tanh")))


def obs_td(n=64, obs_dim=4, seed=1):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, obs_dim, generator=g)
    return TensorDict(observation=obs, batch_size=[n])


def act(policy, td):
    return policy(td.clone())["action"]


def base_act(base, td):
    return act(base, td)


def fresh(cls, base, *args, seed=0):
    return cls(base, *args, seed=seed)


@pytest.mark.parametrize("make", [
    lambda b, s: GaussianNoise(b, 0.3, -1.0, 1.0, seed=s),
    lambda b, s: EpsilonRandom(b, 0.5, -1.0, 1.0, seed=s),
    lambda b, s: ParameterNoise(b, 0.2, seed=s),
    lambda b, s: RandomPolicy(2, -1.0, 1.0, seed=s),
])
def test_reproducible_and_seed_dependent(base, make):
    td = obs_td()
    p1, p2, p3 = make(base, 0), make(base, 0), make(base, 1)
    seq1 = [act(p1, td) for _ in range(3)]
    torch.manual_seed(123)  # the global RNG must not matter
    seq2 = [act(p2, td) for _ in range(3)]
    for a, b in zip(seq1, seq2):
        assert torch.equal(a, b)
    assert not torch.equal(seq1[0], act(p3, td))
    assert seq1[0].shape == (64, 2) and seq1[0].dtype == torch.float32


def test_stochastic_wrappers_draw_fresh_noise_and_reset(base):
    td = obs_td()
    for p in (GaussianNoise(base, 0.3, -1.0, 1.0), EpsilonRandom(base, 0.5, -1.0, 1.0), RandomPolicy(2)):
        a1, a2 = act(p, td), act(p, td)
        assert not torch.equal(a1, a2)
        p.reset_rng()
        assert torch.equal(act(p, td), a1)


def test_gaussian_noise_bounds_and_statistics(base):
    td = obs_td(n=4000)
    low = torch.tensor([-0.5, -1.0])
    high = torch.tensor([0.5, 0.2])
    a = act(GaussianNoise(base, 2.0, low, high, seed=0), td)
    assert (a >= low).all() and (a <= high).all()
    assert (a == low).any() and (a == high).any()  # clipping happened
    # unclipped: the noise has the requested std
    wide = act(GaussianNoise(base, 0.1, -100.0, 100.0, seed=0), td)
    noise = wide - base_act(base, td)
    assert abs(noise.std().item() - 0.1) < 0.005 and abs(noise.mean().item()) < 0.005


def test_sigma_zero_and_epsilon_zero_equal_base(base):
    td = obs_td()
    ref = base_act(base, td)
    assert torch.equal(act(GaussianNoise(base, 0.0, -1.0, 1.0), td), ref)
    assert torch.equal(act(EpsilonRandom(base, 0.0, -1.0, 1.0), td), ref)
    assert torch.equal(act(ParameterNoise(base, 0.0), td), ref)


def test_epsilon_one_never_base_and_fraction(base):
    td = obs_td(n=2000)
    ref = base_act(base, td)
    a = act(EpsilonRandom(base, 1.0, -1.0, 1.0, seed=3), td)
    assert not (a == ref).all(-1).any()
    assert (a >= -1).all() and (a <= 1).all()
    a = act(EpsilonRandom(base, 0.25, -1.0, 1.0, seed=3), td)
    random_rows = ~(a == ref).all(-1)
    assert abs(random_rows.float().mean().item() - 0.25) < 0.04
    # a random row is random in every coordinate, uniform on the bounds
    lo, hi = torch.tensor([0.0, -3.0]), torch.tensor([1.0, -2.0])
    a = act(EpsilonRandom(base, 1.0, lo, hi, seed=0), td)
    assert (a >= lo).all() and (a <= hi).all()
    assert torch.allclose(a.mean(0), (lo + hi) / 2, atol=0.03)


def test_parameter_noise_changes_actions_not_original(base):
    td = obs_td()
    before = {k: v.clone() for k, v in base.state_dict().items()}
    ref = base_act(base, td)
    p = ParameterNoise(base, 0.1, seed=0)
    a1, a2 = act(p, td), act(p, td)
    assert torch.equal(a1, a2)  # deterministic once constructed
    assert (a1 - ref).abs().max() > 1e-3
    for k, v in base.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert torch.equal(base_act(base, td), ref)
    # the weights of the copy moved by about std
    delta = torch.cat([(a - b).flatten() for a, b in zip(p.policy.parameters(), base.parameters())])
    assert abs(delta.std().item() - 0.1) < 0.03
    # buffers (obs normalisation statistics) untouched
    for a, b in zip(p.policy.buffers(), base.buffers()):
        assert torch.equal(a, b)


def test_batch_dims_and_unbatched(base):
    obs = torch.randn(3, 5, 4)
    td = TensorDict(observation=obs, batch_size=[3, 5])
    for p in (GaussianNoise(base, 0.2, -1.0, 1.0), EpsilonRandom(base, 0.5, -1.0, 1.0),
              ParameterNoise(base, 0.1), RandomPolicy(2), ZeroPolicy(2)):
        assert act(p, td).shape == (3, 5, 2), type(p).__name__
        single = p(TensorDict(observation=torch.randn(4), batch_size=[]))["action"]
        assert single.shape == (2,)


def test_random_and_zero_policies():
    td = obs_td(n=5000, obs_dim=11)
    a = act(RandomPolicy(3, low=torch.tensor([-1.0, 0.0, 2.0]), high=torch.tensor([1.0, 0.5, 3.0])), td)
    assert a.shape == (5000, 3)
    assert (a[:, 0] >= -1).all() and (a[:, 1] >= 0).all() and (a[:, 1] <= 0.5).all() and (a[:, 2] >= 2).all()
    assert torch.allclose(a.mean(0), torch.tensor([0.0, 0.25, 2.5]), atol=0.03)
    z = act(ZeroPolicy(3), td)
    assert z.shape == (5000, 3) and z.dtype == torch.float32 and not z.any()


def test_bounds_are_buffers_and_to_device(base):
    p = GaussianNoise(base, 0.1, torch.tensor([-1.0, -2.0]), 1.0).to("cpu")
    names = dict(p.named_buffers())
    assert "low" in names and "high" in names
    assert act(p, obs_td()).device.type == "cpu"


def test_deepcopy_and_torch_save_roundtrip(base):
    td = obs_td()
    p = GaussianNoise(EpsilonRandom(base, 0.3, -1.0, 1.0, seed=4), 0.2, -1.0, 1.0, seed=5)
    a = act(p, td)
    buf = io.BytesIO()
    torch.save(p, buf)
    buf.seek(0)
    q = torch.load(buf, weights_only=False)
    assert torch.equal(act(q, td), a)  # restarts from the seed
    assert torch.equal(act(copy.deepcopy(p), td), act(GaussianNoise(EpsilonRandom(base, 0.3, -1.0, 1.0, seed=4), 0.2, -1.0, 1.0, seed=5), td))


@pytest.mark.parametrize("make,pattern", [
    (lambda b: GaussianNoise(b, -0.1, -1.0, 1.0), "sigma must be >= 0"),
    (lambda b: GaussianNoise(b, float("nan"), -1.0, 1.0), "sigma must be finite"),
    (lambda b: GaussianNoise(b, "a", -1.0, 1.0), "sigma must be a number"),
    (lambda b: EpsilonRandom(b, 1.5, -1.0, 1.0), "epsilon must be <= 1"),
    (lambda b: EpsilonRandom(b, -0.1, -1.0, 1.0), "epsilon must be >= 0"),
    (lambda b: ParameterNoise(b, -1.0), "std must be >= 0"),
    (lambda b: GaussianNoise(b, 0.1, 1.0, -1.0), "low must be <= high"),
    (lambda b: GaussianNoise(b, 0.1, -1.0, 1.0, seed=-1), "seed must be >= 0"),
    (lambda b: GaussianNoise(b, 0.1, -1.0, 1.0, seed=1.5), "seed must be an integer"),
    (lambda b: GaussianNoise(torch.nn.Linear(4, 2), 0.1, -1.0, 1.0), "TensorDictModuleBase"),
    (lambda b: RandomPolicy(0), "act_dim must be a positive integer"),
    (lambda b: RandomPolicy(3, low=torch.zeros(2), high=torch.ones(2)), "do not fit act_dim=3"),
    (lambda b: ZeroPolicy(2.5), "act_dim must be a positive integer"),
])
def test_argument_validation(base, make, pattern):
    with pytest.raises((ValueError, TypeError), match=pattern):
        make(base)
