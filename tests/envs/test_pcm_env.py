"""PCMEnv: specs, hidden-state carrying, TorchRL integration, termination and the lean path."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type
from torchrl.modules import (
    CEMPlanner,
    GRUModule,
    MPPIPlanner,
    NormalParamExtractor,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)
from torchrl.objectives.value import TDLambdaEstimator

from torchrl_pcm.envs import PCMEnv
from torchrl_pcm.keys import EMBEDDING as EMBEDDING_KEY
from torchrl_pcm.keys import HIDDEN as HIDDEN_KEY
from torchrl_pcm.keys import NONFINITE as NONFINITE_KEY
from torchrl_pcm.keys import STEP_COUNT
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

OBS, ACT = 11, 3


def tiny_model(policy_conditioned=True, learned_termination=False, **stats):
    cfg = WorldModelConfig(
        OBS, ACT, policy_conditioned=policy_conditioned, hidden_size=32, num_layers=2,
        encoder_hidden_size=16, encoder_layers=2, embedding_size=8, decoder_hidden_size=32,
        decoder_layers=2, learned_termination=learned_termination,
    )
    model = PolicyConditionedWorldModel(cfg)
    if stats:
        base = dict(obs_mean=torch.zeros(OBS), obs_std=torch.ones(OBS), delta_mean=torch.zeros(OBS),
                    delta_std=torch.full((OBS,), 0.05), reward_mean=torch.zeros(1),
                    reward_std=torch.ones(1))
        base.update(stats)
        model.set_normalization(base)
    return model


def hopper_starts(n=6, height=1.25):
    obs = torch.zeros(n, OBS)
    obs[:, 0] = height
    obs[:, 2:] = 0.01 * torch.randn(n, OBS - 2)
    return obs


def linear_policy(seed=0):
    torch.manual_seed(seed)
    return TensorDictModule(nn.Sequential(nn.Linear(OBS, ACT), nn.Tanh()), ["observation"], ["action"])


@pytest.fixture
def env():
    return PCMEnv(tiny_model(), hopper_starts(), env_id="Hopper-v5", termination="none", max_steps=50)


@pytest.mark.parametrize("policy_conditioned", [True, False])
def test_check_env_specs_and_keys(policy_conditioned):
    env = PCMEnv(tiny_model(policy_conditioned), hopper_starts(), termination="none", max_steps=20)
    check_env_specs(env)
    assert env.batch_size == torch.Size([])
    td = env.reset(batch_size=5)
    assert td["observation"].shape == (5, OBS)
    assert (HIDDEN_KEY in td.keys(True)) == policy_conditioned
    assert td[STEP_COUNT].dtype == torch.int64
    assert env.action_spec.space.low.tolist() == [-1.0] * ACT


def test_reset_samples_pool_rows_and_set_state(env):
    pool = env.initial_observations
    td = env.reset(batch_size=(3, 4))
    flat = td["observation"].reshape(-1, OBS)
    assert all(bool((pool == row).all(-1).any()) for row in flat)
    env.set_seed(7)
    a = env.reset(batch_size=10)["observation"]
    env.set_seed(7)
    assert torch.equal(a, env.reset(batch_size=10)["observation"])
    obs = torch.randn(2, OBS)
    given = env.reset(TensorDict(observation=obs.clone(), batch_size=[2]), set_state=True)
    assert torch.equal(given["observation"], obs)
    init = env.model.initial_state((2,))
    assert torch.allclose(given[HIDDEN_KEY], init["hidden"])
    assert torch.equal(env.initial_tensordict(observations=obs)["observation"], obs)
    with pytest.raises(ValueError, match="expected"):
        env.reset(TensorDict(observation=torch.zeros(2, 5), batch_size=[2]), set_state=True)


def test_no_initial_observations_error():
    env = PCMEnv(tiny_model(), termination="none")
    with pytest.raises(RuntimeError, match="initial_observations"):
        env.reset(batch_size=2)
    td = env.reset(TensorDict(observation=torch.zeros(2, OBS), batch_size=[2]), set_state=True)
    assert td["observation"].shape == (2, OBS)


def test_hidden_state_advances_and_resets():
    env = PCMEnv(tiny_model(), hopper_starts(), termination="none", max_steps=5)
    policy = linear_policy()
    with torch.no_grad():
        traj = env.rollout(8, policy, tensordict=env.reset(batch_size=3), auto_reset=False,
                           break_when_any_done=False)
    hidden = traj[HIDDEN_KEY]  # [3, 8, layers, H]
    # changes every step within the episode
    for t in range(4):
        assert (hidden[:, t + 1] - hidden[:, t]).abs().max() > 1e-4
    # the carried state equals an independent replay of the imagined (s, a) through the encoder
    model = env.model
    emb, _ = model.sequence(traj["observation"][:, :5], traj["action"][:, :5])
    assert torch.allclose(traj[EMBEDDING_KEY][:, :5], emb, atol=1e-5)
    # episode start after truncation at step 5: state back to the initial one, counter reset
    init = model.initial_state((3,))
    assert torch.allclose(hidden[:, 5], init["hidden"], atol=1e-6)
    assert traj["next", "truncated"][:, 4].all() and not traj["next", "done"][:, :4].any()
    assert traj[STEP_COUNT][:, 5].eq(0).all()


def test_pam_has_no_hidden_state():
    env = PCMEnv(tiny_model(False), hopper_starts(), termination="none", max_steps=10)
    traj = env.rollout(4, linear_policy(), tensordict=env.reset(batch_size=2), auto_reset=False)
    assert HIDDEN_KEY not in traj.keys(True) and EMBEDDING_KEY not in traj.keys(True)
    assert torch.isfinite(traj["next", "observation"]).all()


def _tanh_actor():
    net = nn.Sequential(nn.Linear(OBS, 2 * ACT), NormalParamExtractor())
    module = TensorDictModule(net, ["observation"], ["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=TanhNormal,
                              distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=True)


def test_probabilistic_actor_both_exploration_types(env):
    actor = _tanh_actor()
    start = env.reset(batch_size=4)
    outs = {}
    for etype in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
        with set_exploration_type(etype), torch.no_grad():
            outs[etype] = [env.rollout(6, actor, tensordict=start.clone(), auto_reset=False)
                           for _ in range(2)]
    det, rnd = outs[ExplorationType.DETERMINISTIC], outs[ExplorationType.RANDOM]
    assert torch.equal(det[0]["action"], det[1]["action"])
    assert not torch.allclose(rnd[0]["action"], rnd[1]["action"])
    for td in det + rnd:
        assert td["action"].abs().max() <= 1.0 and torch.isfinite(td["next", "reward"]).all()
    # deterministic = the TanhNormal's deterministic sample (tanh of loc)
    loc = actor.module[0](TensorDict(observation=det[0]["observation"], batch_size=[4, 6]))["loc"]
    assert torch.allclose(det[0]["action"], torch.tanh(loc), atol=1e-5)


def test_recurrent_policy_with_primer_and_init_tracker():
    # InitTracker / TensorDictPrimer build tensors from the env's specs, so they need a fixed
    # env batch size (with batch_size=() they do not expand to the tensordict's batch).
    base = PCMEnv(tiny_model(), hopper_starts(), termination="none", max_steps=4, batch_size=[3])
    gru = GRUModule(input_size=OBS, hidden_size=6, in_keys=["observation", "rh"],
                    out_keys=["feat", ("next", "rh")])
    policy = TensorDictSequential(
        gru, TensorDictModule(nn.Sequential(nn.Linear(6, ACT), nn.Tanh()), ["feat"], ["action"])
    )
    env = TransformedEnv(base, Compose(InitTracker(), gru.make_tensordict_primer()))
    check_env_specs(env)
    with torch.no_grad():
        start = env.reset()
        traj = env.rollout(6, policy, tensordict=start.clone(), auto_reset=False,
                           break_when_any_done=False)
    rh = traj["rh"]
    assert rh.shape == (3, 6, 1, 6)
    assert rh[:, 0].abs().max() == 0 and (rh[:, 2] - rh[:, 1]).abs().max() > 1e-5
    assert traj["is_init"][:, 0].all() and not traj["is_init"][:, 1:4].any()
    assert traj["is_init"][:, 4].all()  # auto-reset after truncation at 4 steps
    assert (traj["rh"][:, 4] == 0).all()  # the primer resets the policy state too
    # the lean path drives the same recurrent policy identically, without any transform
    free = PCMEnv(tiny_model(), hopper_starts(), termination="none", max_steps=4)
    free.model.load_state_dict(base.model.state_dict())
    lean = free.lean_rollout(policy, 4, start.select("observation", "pcm").clone())
    assert torch.allclose(lean["action"], traj["action"][:, :4], atol=1e-6)


def test_collector_into_replay_buffer():
    env = PCMEnv(tiny_model(), hopper_starts(), termination="none", max_steps=7)
    collector = Collector(env, linear_policy(), frames_per_batch=10, total_frames=30,
                          auto_register_policy_transforms=False)
    rb = ReplayBuffer(storage=LazyTensorStorage(100))
    for batch in collector:
        rb.extend(batch.reshape(-1))
    collector.shutdown()
    assert len(rb) == 30
    data = rb[:]
    assert torch.isfinite(data["next", "observation"]).all()
    assert data["next", "truncated"].sum() == 4  # 30 frames, episodes of 7 steps
    assert (data["next", STEP_COUNT] <= 7).all()
    sample = rb.sample(8)
    assert sample["next", HIDDEN_KEY].shape == (8, 2, 16)


def _action_reward(model, monkeypatch, fn):
    """Replace the model's reward by ``fn(action)`` (known optimum for planners/ranking)."""
    original = model.predict_step

    def predict_step(obs, action, *args, **kwargs):
        next_obs, _, state, term = original(obs, action, *args, **kwargs)
        return next_obs, fn(action), state, term

    monkeypatch.setattr(model, "predict_step", predict_step)


def test_cem_and_mppi_plan_on_pcm_env(monkeypatch):
    model = tiny_model()
    _action_reward(model, monkeypatch, lambda a: a[..., :1] - a[..., 1:2])
    env = PCMEnv(model, hopper_starts(), termination="none", max_steps=100)
    cem = CEMPlanner(env, planning_horizon=4, optim_steps=6, num_candidates=48, top_k=6)
    td = env.reset(batch_size=2)
    with torch.no_grad():
        out = cem(td.clone())
    a = out["action"]
    assert a.shape == (2, ACT)
    assert (a[:, 0] > 0.3).all() and (a[:, 1] < -0.3).all()
    value = ValueOperator(nn.Linear(OBS, 1), in_keys=["observation"])
    adv = TDLambdaEstimator(gamma=0.99, lmbda=0.95, value_network=value)
    mppi = MPPIPlanner(env, adv, temperature=1.0, planning_horizon=4, optim_steps=2,
                       num_candidates=16, top_k=4)
    with torch.no_grad():
        out = mppi(env.reset(batch_size=2))
    assert out["action"].shape == (2, ACT) and torch.isfinite(out["action"]).all()
    assert env.action_spec.is_in(out["action"][0])


def test_termination_rule_fires_and_truncation():
    # delta_std tiny: next height ~= height + delta_mean[0] = height - 0.1 per step
    dm = torch.zeros(OBS)
    dm[0] = -0.1
    model = tiny_model(delta_mean=dm, delta_std=torch.full((OBS,), 1e-7))
    starts = torch.zeros(4, OBS)
    starts[:, 0] = 1.25
    env = PCMEnv(model, starts, env_id="Hopper-v5", max_steps=100)
    assert env.termination == "rule"
    traj = env.rollout(20, linear_policy(), tensordict=env.reset(batch_size=4), auto_reset=False)
    # heights 1.15, ..., 0.75, 0.65: the rule (height <= 0.7) fires on the 6th step
    assert traj.shape == (4, 6)
    assert traj["next", "terminated"][:, 5].all() and not traj["next", "done"][:, :5].any()
    assert torch.allclose(traj["next", "observation"][:, 5, 0], torch.full((4,), 0.65), atol=1e-4)
    short = PCMEnv(model, starts, env_id="Hopper-v5", max_steps=3)
    traj = short.rollout(20, linear_policy(), tensordict=short.reset(batch_size=4), auto_reset=False)
    assert traj.shape == (4, 3)
    assert traj["next", "truncated"][:, 2].all() and not traj["next", "terminated"].any()
    # a rule callable
    env = PCMEnv(model, starts, termination=lambda x: x[..., 0] < 1.0, max_steps=100)
    traj = env.rollout(20, linear_policy(), tensordict=env.reset(batch_size=4), auto_reset=False)
    assert traj.shape == (4, 3)


def test_termination_modes_errors_and_model_head():
    with pytest.raises(ValueError, match="env_id"):
        PCMEnv(tiny_model(), hopper_starts(), termination="rule")
    with pytest.raises(ValueError, match="termination head"):
        PCMEnv(tiny_model(), hopper_starts(), termination="model")
    model = tiny_model(learned_termination=True)
    env = PCMEnv(model, hopper_starts(), max_steps=10)
    assert env.termination == "model"
    td = env.reset(batch_size=16)
    td["action"] = torch.zeros(16, ACT)
    pred = model.predict(td["observation"], td["action"], td[EMBEDDING_KEY])
    out = env.step(td)
    expected = torch.sigmoid(pred.termination_logit) > 0.5
    assert torch.equal(out["next", "terminated"], expected)


def test_nonfinite_prediction_terminates_and_is_not_propagated(monkeypatch):
    model = tiny_model()
    original = model.predict_step
    calls = {"n": 0}

    def predict_step(*args, **kwargs):
        next_obs, reward, state, term = original(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 3:  # third step: row 1 gets NaN, row 2 gets inf reward
            next_obs[1, 4] = float("nan")
            reward[2] = float("inf")
        return next_obs, reward, state, term

    monkeypatch.setattr(model, "predict_step", predict_step)
    env = PCMEnv(model, hopper_starts(), termination="none", max_steps=100)
    traj = env.lean_rollout(linear_policy(), 6, batch_size=4)
    flag = traj[("next", *NONFINITE_KEY)].squeeze(-1)
    assert flag[:, 2].tolist() == [False, True, True, False] and flag.sum() == 2
    assert torch.isfinite(traj["next", "observation"]).all()
    assert torch.isfinite(traj["next", "reward"]).all()
    assert torch.equal(traj["next", "observation"][1, 2], traj["observation"][1, 2])
    assert traj["next", "reward"][1:3, 2].eq(0).all()
    assert traj["next", "terminated"][1:3, 2].all() and not traj["next", "done"][[0, 3]].any()


def test_predictions_clamped_to_dataset_range():
    dm = torch.zeros(OBS)
    dm[3] = 5.0  # pushes obs[3] far above the dataset max
    low, high = -torch.ones(OBS), torch.ones(OBS)
    model = tiny_model(delta_mean=dm, delta_std=torch.full((OBS,), 1e-7), obs_min=low, obs_max=high)
    env = PCMEnv(model, torch.zeros(3, OBS), termination="none", max_steps=100, obs_margin=0.1)
    traj = env.rollout(3, linear_policy(), tensordict=env.reset(batch_size=3), auto_reset=False)
    assert torch.allclose(traj["next", "observation"][..., 3], torch.full((3, 3), 1.2))


def test_zoo_policy_100_steps(zoo_dir):
    from torchrl_pcm.policies import load_policy

    policy = load_policy(zoo_dir / "Hopper-v5" / "ppo.json")
    model = tiny_model(obs_min=-5 * torch.ones(OBS), obs_max=5 * torch.ones(OBS))
    env = PCMEnv(model, hopper_starts(8), env_id="Hopper-v5", max_steps=1000)
    with torch.no_grad():
        traj = env.rollout(100, policy, tensordict=env.reset(batch_size=8), auto_reset=False,
                           break_when_any_done=False)
    assert traj.shape == (8, 100)
    for key in ("observation", "action", ("next", "reward"), HIDDEN_KEY, EMBEDDING_KEY):
        assert torch.isfinite(traj[key]).all(), key
    assert (traj[HIDDEN_KEY][:, 1] - traj[HIDDEN_KEY][:, 0]).abs().max() > 1e-4


@pytest.mark.parametrize("sample", [False, True])
def test_lean_path_matches_env_rollout(sample):
    model = tiny_model(delta_std=torch.full((OBS,), 0.08))
    starts = hopper_starts(6, torch.linspace(0.75, 1.6, 6))  # rows terminate at various steps
    env = PCMEnv(model, starts, env_id="Hopper-v5", max_steps=12, sample=sample, seed=3)
    policy = linear_policy()
    start = env.initial_tensordict(observations=starts)
    env.set_seed(11)
    with torch.no_grad():
        ref = env.rollout(15, policy, tensordict=start.clone(), auto_reset=False,
                          break_when_any_done=False)
    env.set_seed(11)
    lean = env.lean_rollout(policy, 15, start.clone(), break_when_all_done=False)
    assert lean.shape == ref.shape
    done = ref["next", "done"].squeeze(-1)
    first = (torch.cumsum(done.long(), -1) - done.long()) == 0  # up to the first done
    lengths = first.sum(-1)
    assert lengths.max() > lengths.min() > 1, lengths  # some rows end early, some late
    for key in ("observation", "action", ("next", "observation"), ("next", "reward"),
                ("next", "done"), ("next", "terminated"), ("next", "truncated"),
                ("next", STEP_COUNT)):
        a, b = ref[key][first], lean[key][first]
        assert torch.allclose(a.float(), b.float(), atol=1e-6), key
    # after the first done lean rows are absorbing: zero reward, done stays set
    assert lean["next", "reward"][~first].eq(0).all()
    assert lean["next", "done"][~first].all()
    gamma = 0.9
    disc = torch.tensor([gamma ** t for t in range(15)])
    r_ref = (ref["next", "reward"].squeeze(-1) * first * disc).sum(-1)
    r_lean = (lean["next", "reward"].squeeze(-1) * disc).sum(-1)
    assert torch.allclose(r_ref, r_lean, atol=1e-5)
    assert not math.isnan(float(r_lean.sum()))


def test_lean_path_several_policies_rows():
    env = PCMEnv(tiny_model(), hopper_starts(), termination="none", max_steps=20)
    p1, p2 = linear_policy(1), linear_policy(2)
    start = env.reset(batch_size=4)
    both = env.lean_rollout([p1, p2], 5, torch.cat([start, start]))
    one = env.lean_rollout(p1, 5, start.clone())
    two = env.lean_rollout(p2, 5, start.clone())
    assert torch.allclose(both["next", "observation"][:4], one["next", "observation"], atol=1e-6)
    assert torch.allclose(both["next", "observation"][4:], two["next", "observation"], atol=1e-6)
    with pytest.raises(ValueError, match="multiple"):
        env.lean_rollout([p1, p2], 2, env.reset(batch_size=3))


def test_reset_with_empty_batched_tensordict_and_real_env_starts():
    from torchrl_pcm.envs import make_env, observations_from_env

    env = PCMEnv(tiny_model(), hopper_starts(), termination="none")
    td = env.reset(TensorDict(batch_size=[5]))
    assert td["observation"].shape == (5, OBS) and td[HIDDEN_KEY].shape == (5, 2, 16)
    real = make_env("Pendulum-v1")
    a = observations_from_env(real, 4, seed=3)
    b = observations_from_env(real, 4, seed=3)
    assert a.shape == (4, 3) and torch.equal(a, b) and not torch.equal(a[0], a[1])


def test_sampled_predictions_are_seeded_and_differ_from_mean():
    model = tiny_model(delta_std=torch.full((OBS,), 0.05))
    starts = hopper_starts()
    mean_env = PCMEnv(model, starts, termination="none", max_steps=50)
    s1 = PCMEnv(model, starts, termination="none", max_steps=50, sample=True, seed=4)
    s2 = PCMEnv(model, starts, termination="none", max_steps=50, sample=True, seed=4)
    start = mean_env.initial_tensordict(observations=starts)
    pol = linear_policy()
    m, a, b = (e.lean_rollout(pol, 5, start.clone()) for e in (mean_env, s1, s2))
    assert torch.equal(a["next", "observation"], b["next", "observation"])
    assert not torch.allclose(a["next", "observation"], m["next", "observation"])


def test_a_trained_model_brings_its_own_starts_and_task():
    from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

    model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=11, act_dim=3, hidden_size=16,
                                                         encoder_hidden_size=8, embedding_size=4,
                                                         decoder_hidden_size=16))
    model.env_id = "Hopper-v5"
    model.initial_observations = torch.arange(22, dtype=torch.float32).reshape(2, 11)
    env = PCMEnv(model)
    assert env.env_id == "Hopper-v5" and env.termination == "rule"
    starts = env.reset(batch_size=6)["observation"]
    assert all(any(torch.equal(row, s) for s in model.initial_observations) for row in starts)
