"""Ensembles: K members in batched weights behave exactly like K separate models.

The reference for every comparison is ``model.select_members([k])``: a single model whose layers
run PyTorch's own kernels (``F.linear``, ``torch.gru``), so the batched GRU and layers are checked
against an independent implementation.
"""

from __future__ import annotations

import math
import statistics

import pytest
import torch
from scipy import stats as scipy_stats
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_pcm.envs import PCMEnv
from torchrl_pcm.evaluation import evaluate
from torchrl_pcm.objectives import PCMLoss, total_loss
from torchrl_pcm.planning import WorldModelDynamics
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

OBS, ACT, K = 5, 2, 3
ATOL = 2e-5


def ensemble(policy_conditioned=True, learned_termination=True, dropout=0.0, k=K):
    torch.manual_seed(0)
    cfg = WorldModelConfig(OBS, ACT, policy_conditioned=policy_conditioned, hidden_size=16, num_layers=3,
                           encoder_hidden_size=8, encoder_layers=2, embedding_size=4,
                           decoder_hidden_size=16, decoder_layers=2, dropout=dropout,
                           learned_termination=learned_termination, ensemble_size=k)
    model = PolicyConditionedWorldModel(cfg)
    model.set_normalization(dict(
        obs_mean=torch.zeros(OBS), obs_std=torch.ones(OBS), delta_mean=torch.zeros(OBS),
        delta_std=torch.full((OBS,), 0.1), reward_mean=torch.zeros(1), reward_std=torch.ones(1),
        obs_min=torch.full((OBS,), -3.0), obs_max=torch.full((OBS,), 3.0)))
    return model.eval()


def chunk(batch, k=None, T=6, seed=1):
    g = torch.Generator().manual_seed(seed)
    lead = (batch,) if k is None else (k, batch)
    return TensorDict({
        "observation": torch.randn(*lead, T, OBS, generator=g),
        "action": torch.rand(*lead, T, ACT, generator=g) * 2 - 1,
        ("next", "observation"): torch.randn(*lead, T, OBS, generator=g),
        ("next", "reward"): torch.randn(*lead, T, 1, generator=g),
        ("next", "terminated"): torch.rand(*lead, T, 1, generator=g) < 0.2,
        ("pcm", "mask"): torch.arange(T).expand(*lead, T) < torch.randint(2, T + 1, (*lead, 1), generator=g),
    }, batch_size=[*lead, T])


@pytest.mark.parametrize("policy_conditioned", [True, False])
def test_members_equal_separate_models_in_training_and_in_steps(policy_conditioned):
    model = ensemble(policy_conditioned)
    singles = [model.select_members([k]) for k in range(K)]
    data = chunk(4, K)
    obs, act = data["observation"], data["action"]
    # sequence mode (training): member k reads slice k
    emb, last = model.sequence(obs, act)
    pred = model.predict(obs, act, emb)
    for k, single in enumerate(singles):
        emb_k, last_k = single.sequence(obs[k], act[k])
        pred_k = single.predict(obs[k], act[k], emb_k)
        for a, b in zip(pred, pred_k):
            torch.testing.assert_close(a[k], b, rtol=0, atol=ATOL)
        if policy_conditioned:
            torch.testing.assert_close(emb[k], emb_k, rtol=0, atol=ATOL)
            torch.testing.assert_close(last["hidden"][k], last_k["hidden"], rtol=0, atol=ATOL)
    # step mode with rows assigned to members in any order (imagined rollouts)
    member = torch.tensor([2, 0, 2, 1, 1, 2, 0])
    o, a = torch.randn(7, OBS), torch.rand(7, ACT)
    state = model.initial_state((7,), member)
    for _ in range(3):
        nxt, rew, new_state, term = model.predict_step(o, a, state, member=member)
        for k, single in enumerate(singles):
            rows = member == k
            s_k = None if state is None else state[rows]
            nxt_k, rew_k, new_k, term_k = single.predict_step(o[rows], a[rows], s_k)
            torch.testing.assert_close(nxt[rows], nxt_k, rtol=0, atol=ATOL)
            torch.testing.assert_close(rew[rows], rew_k, rtol=0, atol=ATOL)
            torch.testing.assert_close(term[rows], term_k, rtol=0, atol=ATOL)
            if policy_conditioned:
                torch.testing.assert_close(new_state[rows]["hidden"], new_k["hidden"], rtol=0, atol=ATOL)
        o, state = nxt, new_state


def test_loss_and_gradients_of_each_member_are_those_of_the_separate_model():
    model = ensemble().train()  # dropout 0: deterministic
    singles = [model.select_members([k]).train() for k in range(K)]
    data = chunk(3, K)
    losses = PCMLoss(model)(data)
    total_loss(losses).backward()
    for k, single in enumerate(singles):
        out = PCMLoss(single)(data[k])
        total_loss(out).backward()
        torch.testing.assert_close(losses["member_dynamics_mse"][k], out["dynamics_mse"], rtol=0, atol=ATOL)
        for name, p in single.named_parameters():
            torch.testing.assert_close(dict(model.named_parameters())[name].grad[k], p.grad[0],
                                       rtol=1e-4, atol=1e-5, msg=name)


@pytest.mark.parametrize("rollout_encoder", ["data", "predicted", "predicted_fixed"])
def test_each_members_open_loop_error_is_that_of_the_separate_model(rollout_encoder):
    model = ensemble().eval()
    data = chunk(3, K)
    kw = dict(rollout_steps=4, rollout_stride=2, rollout_encoder=rollout_encoder)
    chains = PCMLoss(model, **kw)(data)["member_rollout_mse"]
    separate = [PCMLoss(model.select_members([k]).eval(), **kw)(data[k])["member_rollout_mse"] for k in range(K)]
    torch.testing.assert_close(chains, torch.cat(separate), rtol=0, atol=ATOL)
    assert len(set(chains.tolist())) == K  # the members differ


def test_members_differ_and_the_loss_refuses_unbatched_chunks():
    model = ensemble()
    pred = model.predict(torch.zeros(K, 4, OBS), torch.zeros(K, 4, ACT), model.initial_state((K, 4))["embedding"])
    assert not torch.allclose(pred.loc[0], pred.loc[1]) and not torch.allclose(pred.loc[1], pred.loc[2])
    with pytest.raises(ValueError, match=r"\[3, B, T, obs_dim\]"):
        PCMLoss(model)(chunk(4))
    with pytest.raises(ValueError, match="first batch dimension is the member"):
        model.predict(torch.zeros(4, OBS), torch.zeros(4, ACT), None)
    with pytest.raises(ValueError, match=r"member indices must lie in \[0, 3\)"):
        model.predict_step(torch.zeros(2, OBS), torch.zeros(2, ACT), model.initial_state((2,), torch.tensor([0, 1])),
                           member=torch.tensor([0, 3]))


def test_env_rows_follow_their_member_and_env_rollout_equals_the_lean_driver():
    model = ensemble()
    env = PCMEnv(model, torch.randn(4, OBS) * 0.3, termination="model", max_steps=8)
    start = env.reset(batch_size=6)
    assert start["pcm", "member"].squeeze(-1).tolist() == [0, 1, 2, 0, 1, 2]
    actions = torch.rand(6, 8, ACT) * 2 - 1
    lean = env.lean_rollout(actions=actions, tensordict=start.clone(), break_when_all_done=False)
    policy = TensorDictModule(lambda c: actions[torch.arange(6), c.squeeze(-1).clamp_max(7)],
                              ["step_count"], ["action"])
    via_env = env.rollout(8, policy, tensordict=start.clone(), auto_reset=False, break_when_any_done=False)
    alive = ~((via_env["next", "done"].squeeze(-1).long().cumsum(-1) - via_env["next", "done"].squeeze(-1).long()) > 0)
    torch.testing.assert_close(lean["next", "observation"][alive], via_env["next", "observation"][alive])
    # row 4 follows member 1: the same as member 1 alone
    single = PCMEnv(model.select_members([1]), termination="model", max_steps=8)
    alone = single.lean_rollout(actions=actions[4:5], tensordict=single.reset(
        start[4:5].select("observation"), set_state=True), break_when_all_done=False)
    torch.testing.assert_close(alone["next", "observation"], lean["next", "observation"][4:5], rtol=0, atol=ATOL)


def test_evaluate_reports_member_values_that_equal_each_member_alone():
    model = ensemble(learned_termination=False)
    policy = TensorDictModule(torch.nn.Linear(OBS, ACT), ["observation"], ["action"])
    starts = torch.randn(5, OBS) * 0.3
    kwargs = dict(num_rollouts=4, max_steps=15, initial_observations=starts, progress=False, seed=2)
    est = evaluate(model, {"lin": policy}, member_sampling="trajectory", **kwargs)["lin"]
    alone = [evaluate(model.select_members([k]), {"lin": policy}, **kwargs)["lin"].value for k in range(K)]
    assert len(est.returns) == K * 4
    # the default steps with the members' mean and takes its member values from these rollouts
    assert evaluate(model, {"lin": policy}, **kwargs)["lin"].member_values == est.member_values
    torch.testing.assert_close(torch.tensor(est.member_values), torch.tensor(alone), rtol=1e-5, atol=1e-4)
    assert est.value == pytest.approx(sum(alone) / K, rel=1e-5, abs=1e-4)
    assert est.epistemic_low < est.value < est.epistemic_high
    assert est.total_low <= est.epistemic_low and est.total_high >= est.epistemic_high
    single = evaluate(model.select_members([0]), {"lin": policy}, **kwargs)["lin"]
    assert single.member_values is None and single.epistemic_low is None


def test_planner_scores_candidates_on_the_members_mean_or_pessimistically():
    model = ensemble()
    dyn = WorldModelDynamics(model)
    obs, act = torch.randn(2, OBS) * 0.3, torch.rand(2, ACT)
    history = dyn.observe(dyn.reset_history(2), obs, act)
    state = dyn.initial(obs, history)
    actions = torch.rand(2, 5, 4, ACT) * 2 - 1
    per_member = []
    for k in range(K):
        d = WorldModelDynamics(model.select_members([k]))
        per_member.append(d.rollout(d.initial(obs, d.observe(d.reset_history(2), obs, act)), actions))
    per_member = torch.stack(per_member, -1)
    torch.testing.assert_close(dyn.rollout(state, actions), per_member.mean(-1), rtol=1e-5, atol=1e-4)
    cautious = WorldModelDynamics(model, pessimism=1.0)
    torch.testing.assert_close(cautious.rollout(state, actions), per_member.mean(-1) - per_member.std(-1),
                               rtol=1e-5, atol=1e-4)


def test_save_load_round_trip_and_format_1_files_still_load(tmp_path):
    model = ensemble()
    loaded = PolicyConditionedWorldModel.load(model.save(tmp_path / "ens.pt")).eval()
    assert loaded.ensemble_size == K
    x, a = torch.randn(K, 3, OBS), torch.rand(K, 3, ACT)
    emb = model.initial_state((K, 3))["embedding"]
    torch.testing.assert_close(loaded.predict(x, a, emb).loc, model.predict(x, a, emb).loc, rtol=0, atol=0)


def test_format_1_fixtures_give_the_predictions_they_were_saved_with():
    from pathlib import Path

    here = Path(__file__).parent / "fixtures"
    expected = torch.load(here / "world_model_v1_expected.pt")
    for name in ("pcm", "pam"):
        model = PolicyConditionedWorldModel.load(here / f"world_model_v1_{name}.pt").eval()
        assert model.ensemble_size == 1 and model.env_id == "Hopper-v5"
        e = expected[name]
        state, steps = model.initial_state((5,)), []
        with torch.no_grad():
            for t in range(7):
                nxt, rew, state, term = model.predict_step(e["obs"][:, t], e["action"][:, t], state)
                steps.append(torch.cat([nxt, rew] + ([term] if term is not None else []), -1))
        # float32 rounding differs between CPUs (the fixture was saved on an Intel one, AMX); a
        # misread weight or a changed layer moves the predictions by far more than 1e-5
        torch.testing.assert_close(torch.stack(steps, 1), e["steps"], rtol=1e-5, atol=1e-5)


def test_training_keeps_per_member_best_weights_and_elites(tmp_path):
    from torchrl_pcm.data import TrajectoryDataset, collect
    from torchrl_pcm.policies import RandomPolicy
    from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model

    data = TrajectoryDataset(collect("Hopper-v5", {"r": RandomPolicy(3, -1.0, 1.0, seed=0)},
                                     num_episodes=10, max_steps=40, progress=False))
    model = build_model(data, hidden_size=16, encoder_hidden_size=8, embedding_size=4,
                        decoder_hidden_size=16, ensemble_size=3)
    config = TrainingConfig(max_updates=12, eval_every=4, batch_episodes=3, chunk_len=20, logger=None,
                            progress=False, bootstrap=True, num_elites=2)
    trainer = WorldModelTrainer(model, data, config, out_dir=tmp_path)
    assert not torch.equal(trainer.batches.member_pools[0], trainer.batches.member_pools[1])
    best = trainer.fit()
    scores = trainer.member_scores
    assert best.ensemble_size == 2 and trainer.elites == sorted(torch.argsort(scores)[:2].tolist())
    assert len(trainer.history[-1]["member_holdout_mse"]) == 3
    # every member's holdout error, recomputed on the saved best weights of all members
    full = PolicyConditionedWorldModel.load(tmp_path / "best.pt")
    check = WorldModelTrainer(full, data, config)
    torch.testing.assert_close(check.member_holdout_errors(), scores, rtol=1e-5, atol=1e-6)
    resumed = WorldModelTrainer.resume(tmp_path / "last.pt", data, max_updates=16)
    assert resumed.updates == 12
    assert resumed.batches.indices is None or resumed.batches.indices.shape[0] == 3  # [K, B] batches
    resumed.fit()
    assert resumed.updates == 16


@pytest.mark.parametrize("policy_conditioned", [True, False])
def test_step_member_sampling_mixes_members_and_keeps_every_encoder_on_the_trajectory(policy_conditioned):
    model = ensemble(policy_conditioned, learned_termination=False)
    env = PCMEnv(model, torch.randn(4, OBS) * 0.3, termination="none", max_steps=6, member_sampling="step", seed=5)
    start = env.reset(batch_size=8)
    assert ("pcm", "member") not in start.keys(True)
    actions = torch.rand(8, 6, ACT) * 2 - 1
    traj = env.lean_rollout(actions=actions, tensordict=start, keep_hidden=True)
    if policy_conditioned:
        assert traj["pcm", "hidden"].shape == (8, 6, K, 2, 8)
    # replay: at each step the row's next observation is one member's prediction from (s, a), and
    # every member's encoder state is that member's own encoder run over the row's trajectory
    singles = [model.select_members([k]) for k in range(K)]
    states = [s.initial_state((8,)) for s in singles]
    used = set()
    for t in range(6):
        obs, act = traj["observation"][:, t], traj["action"][:, t]
        preds = torch.stack([s.predict_step(obs, act, st)[0] for s, st in zip(singles, states)])  # [K, 8, OBS]
        err = (preds - traj["next", "observation"][:, t]).abs().amax(-1)  # [K, 8]
        assert bool((err.min(0).values < ATOL).all())
        used |= set(err.argmin(0).tolist())
        if policy_conditioned:
            for k in range(K):
                torch.testing.assert_close(traj["pcm", "hidden"][:, t, k], states[k]["hidden"], rtol=0, atol=ATOL)
        states = [s.advance(st, obs, act) for s, st in zip(singles, states)]
    assert used == set(range(K))  # 48 draws use every member
    lin = {"lin": TensorDictModule(torch.nn.Linear(OBS, ACT), ["observation"], ["action"])}
    est = evaluate(env, lin, num_rollouts=4, max_steps=6, progress=False, member_intervals=False)["lin"]
    assert len(est.returns) == 4 and est.member_values is None
    with pytest.raises(ValueError, match="member_sampling='trajectory'"):
        WorldModelDynamics(env)


@pytest.mark.parametrize("policy_conditioned", [True, False])
def test_mean_member_sampling_steps_with_the_members_mean_and_replay_scores_it(policy_conditioned):
    model = ensemble(policy_conditioned, learned_termination=True)
    env = PCMEnv(model, torch.randn(4, OBS) * 0.3, termination="model", max_steps=6, member_sampling="mean")
    start = env.reset(batch_size=5)
    actions = torch.rand(5, 6, ACT) * 2 - 1
    traj = env.lean_rollout(actions=actions, tensordict=start, keep_hidden=True, break_when_all_done=False)
    # replay with each member alone: the row's next observation, reward and termination are the
    # members' mean prediction from the row's (s, a); every member's encoder follows the row
    singles = [model.select_members([k]) for k in range(K)]
    states = [s.initial_state((5,)) for s in singles]
    low, high = env.step_module.observation_bounds()
    alive = torch.ones(5, dtype=torch.bool)
    for t in range(6):
        obs, act = traj["observation"][:, t], traj["action"][:, t]
        preds = [s.predict_step(obs, act, st) for s, st in zip(singles, states)]
        mean_obs = torch.stack([p[0] for p in preds]).mean(0).clamp(low, high)
        mean_reward = torch.stack([p[1] for p in preds]).mean(0)
        terminated = torch.stack([p[3] for p in preds]).mean(0) > 0.5
        running = alive.unsqueeze(-1)
        torch.testing.assert_close(torch.where(running, traj["next", "observation"][:, t], mean_obs), mean_obs,
                                   rtol=0, atol=ATOL)
        torch.testing.assert_close(torch.where(running, traj["next", "reward"][:, t], mean_reward), mean_reward,
                                   rtol=0, atol=ATOL)
        assert bool((traj["next", "terminated"][:, t] == terminated)[running].all())
        if policy_conditioned:
            for k in range(K):
                torch.testing.assert_close(traj["pcm", "hidden"][alive, t, k], states[k]["hidden"][alive],
                                           rtol=0, atol=ATOL)
        alive = alive & ~terminated.squeeze(-1)
        states = [s.advance(st, obs, act) for s, st in zip(singles, states)]
    # the validation replay uses the same step: one replay per episode, scored like a single model's
    from torchrl_pcm.training.validation import replay_errors

    episodes = chunk(4, T=6, seed=3).set(("pcm", "valid_next"), torch.ones(4, 6, dtype=torch.bool))
    per_member = replay_errors(model, episodes)
    pooled = replay_errors(model, episodes, member_sampling="mean")
    assert per_member["replay_mse"].shape == (K,) and pooled["replay_mse"].shape == (1,)
    assert per_member["ensemble_return_error"].shape == pooled["ensemble_return_error"].shape == (1,)
    torch.testing.assert_close(pooled["ensemble_return_error"], pooled["replay_return_error"])
    assert not torch.allclose(pooled["replay_mse"], per_member["replay_mse"].mean(0, keepdim=True))


@pytest.mark.parametrize("way", ["step", "mean"])
def test_mixed_member_estimates_get_the_members_own_spread_as_their_model_error_interval(way):
    model = ensemble(policy_conditioned=True, learned_termination=True)
    starts = torch.randn(6, OBS) * 0.3
    rule = lambda next_obs: next_obs[..., 0] > 0.6  # noqa: E731 - a callable termination
    env = PCMEnv(model, starts, termination=rule, max_steps=8, member_sampling=way, seed=3)
    each_env = env.with_member_sampling("trajectory")
    assert (each_env.step_module.tracks_member, each_env.termination, each_env.max_steps) == (True, "callable", 8)
    policies = {"lin": TensorDictModule(torch.nn.Linear(OBS, ACT), ["observation"], ["action"]),
                "zero": TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], ACT), ["observation"], ["action"])}
    kwargs = dict(num_rollouts=4, max_steps=8, progress=False, confidence=0.9)
    est = evaluate(env, policies, **kwargs)
    # two separate calls: the chosen way alone, and every member rolled out on its own
    point = evaluate(env, policies, member_intervals=False, **kwargs)
    each = evaluate(PCMEnv(model, starts, termination=rule, max_steps=8, seed=3), policies, **kwargs)
    for name in policies:
        e, p, m = est[name], point[name], each[name]
        assert (e.value, e.returns, e.stderr) == (p.value, p.returns, p.stderr) and len(e.returns) == 4
        assert e.member_values == m.member_values and len(m.member_values) == K
        assert (e.epistemic_low, e.epistemic_high) == pytest.approx((m.epistemic_low, m.epistemic_high))
        # the total interval: the estimate's own value and stderr, widened by the members' spread
        t = scipy_stats.t.ppf(0.95, K - 1)
        half = t * math.sqrt(statistics.stdev(m.member_values) ** 2 * (1 + 1 / K) + p.stderr ** 2)
        assert e.interval() == pytest.approx((p.value - half, p.value + half))
    with pytest.raises(ValueError, match="member values"):
        point["lin"].with_member_spread(point["zero"])


def test_cem_controller_plans_with_an_ensemble_and_tracks_every_member_on_the_real_history():
    from torchrl_pcm.planning import CEMController

    model = ensemble()
    dyn = WorldModelDynamics(model, pessimism=0.5)
    controller = CEMController(dyn, planning_horizon=3, num_candidates=8, top_k=2, optim_steps=2, seed=0)
    obs = torch.randn(2, OBS) * 0.3
    first = controller(TensorDict({"observation": obs}, [2]))["action"]
    second = controller(TensorDict({"observation": obs + 0.1}, [2]))["action"]
    assert first.shape == second.shape == (2, ACT)
    # the real history: each member's encoder advanced once with the executed (s_0, a_0)
    expected = model.advance(dyn.reset_history(2), obs.unsqueeze(1).expand(2, K, OBS),
                             first.unsqueeze(1).expand(2, K, ACT), dyn._member_rows(2))
    torch.testing.assert_close(controller.history["hidden"], expected["hidden"])


def test_ensemble_settings_that_cannot_work_are_refused_with_the_way_out():
    from torchrl_pcm.envs import EncoderStateTracker
    from torchrl_pcm.training import TrainingConfig, WorldModelTrainer

    model = ensemble()
    with pytest.raises(ValueError, match=r"tracks one model.*select_members"):
        EncoderStateTracker(model)
    data = chunk(6, T=8).exclude("next").update({
        "next": {"observation": torch.randn(6, 8, OBS), "reward": torch.randn(6, 8, 1),
                 "done": torch.arange(8).expand(6, 8).unsqueeze(-1) == 7,
                 "terminated": torch.zeros(6, 8, 1, dtype=torch.bool)}}).reshape(-1).exclude("pcm")
    with pytest.raises(ValueError, match="num_elites=4 exceeds the model's ensemble_size=3"):
        WorldModelTrainer(model, data, TrainingConfig(num_elites=4, logger=None, progress=False))


def test_models_trained_apart_join_into_one_ensemble_whose_members_are_those_models():
    # three "seeds": two single models and a two-member ensemble, as separate runs would save them
    parts = [ensemble(k=1), ensemble(k=2), ensemble(k=1)]
    for i, part in enumerate(parts):
        torch.manual_seed(10 + i)
        part.load_state_dict({n: torch.randn_like(v) * 0.3 if n in part.member_parameter_names() else v
                              for n, v in part.state_dict().items()})
    joined = PolicyConditionedWorldModel.from_members(parts)
    assert joined.ensemble_size == 4
    policy = TensorDictModule(torch.nn.Linear(OBS, ACT), ["observation"], ["action"])
    kwargs = dict(num_rollouts=3, max_steps=10, initial_observations=torch.randn(4, OBS) * 0.3,
                  progress=False, seed=1)
    alone = [v for p in parts for v in (evaluate(p, {"lin": policy}, member_sampling="trajectory", **kwargs)["lin"].member_values
                                       or [evaluate(p, {"lin": policy}, **kwargs)["lin"].value])]
    est = evaluate(joined, {"lin": policy}, member_sampling="trajectory", **kwargs)["lin"]
    torch.testing.assert_close(torch.tensor(est.member_values), torch.tensor(alone), rtol=1e-5, atol=1e-4)
    # and back: selecting the members again gives the original weights
    again = PolicyConditionedWorldModel.from_members([joined.select_members([k]) for k in range(4)])
    for name, value in joined.state_dict().items():
        assert torch.equal(again.state_dict()[name], value), name
    parts[1].env_id = "Swimmer-v5"  # the task of whichever model records one
    assert PolicyConditionedWorldModel.from_members(parts).env_id == "Swimmer-v5"


def test_models_that_cannot_share_an_ensemble_are_refused_by_name():
    a = ensemble(k=1)
    with pytest.raises(ValueError, match="non-empty list"):
        PolicyConditionedWorldModel.from_members([])
    wider = PolicyConditionedWorldModel(WorldModelConfig(OBS, ACT, hidden_size=32))
    with pytest.raises(ValueError, match=r"model 1 has another architecture.*hidden_size"):
        PolicyConditionedWorldModel.from_members([a, wider])
    other_data = ensemble(k=1)
    other_data.obs_mean += 0.5
    with pytest.raises(ValueError, match=r"model 1's 'obs_mean' differs.*other data"):
        PolicyConditionedWorldModel.from_members([a, other_data])
    a.env_id, b = "Hopper-v5", ensemble(k=1)
    b.env_id = "HalfCheetah-v5"
    with pytest.raises(ValueError, match="model 1 models 'HalfCheetah-v5'"):
        PolicyConditionedWorldModel.from_members([a, b])
    hopper, a.env_id = ensemble(k=1), None  # the task is the first one recorded, by whichever model
    hopper.env_id = "Hopper-v5"
    with pytest.raises(ValueError, match="model 2 models 'HalfCheetah-v5', an earlier model 'Hopper-v5'"):
        PolicyConditionedWorldModel.from_members([a, hopper, b])
