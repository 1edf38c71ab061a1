"""PCMLoss: the terms, masking of padding and of unknown next observations."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_pcm.objectives import PCMLoss, total_loss
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

OBS, ACT = 4, 2


def make_model(**kw):
    cfg = dict(obs_dim=OBS, act_dim=ACT, hidden_size=32, encoder_hidden_size=16, embedding_size=8,
               decoder_hidden_size=32, dropout=0.0)
    return PolicyConditionedWorldModel(WorldModelConfig(**{**cfg, **kw})).eval()


def chunk(B=3, T=6, mask=None):
    g = torch.Generator().manual_seed(0)
    td = TensorDict({
        "observation": torch.randn(B, T, OBS, generator=g),
        "action": torch.rand(B, T, ACT, generator=g) * 2 - 1,
        ("next", "observation"): torch.randn(B, T, OBS, generator=g),
        ("next", "reward"): torch.randn(B, T, 1, generator=g),
        ("next", "terminated"): torch.zeros(B, T, 1, dtype=torch.bool),
        ("pcm", "mask"): torch.ones(B, T, dtype=torch.bool) if mask is None else mask,
    }, [B, T])
    return td


def test_gaussian_nll_matches_a_hand_computation():
    model = make_model()
    loss = PCMLoss(model)
    td = chunk()
    out = loss(td)
    emb, _ = model.sequence(td["observation"], td["action"])
    pred = model.predict(td["observation"], td["action"], emb)
    target = model.normalize_targets(td["observation"], td["next", "observation"], td["next", "reward"])
    var = pred.logvar.exp()
    expected = (0.5 * ((pred.loc - target) ** 2 / var + pred.logvar)).mean()
    torch.testing.assert_close(out["loss_dynamics"], expected)
    action = td["action"].clamp(-1 + 2e-3, 1 - 2e-3)
    expected_action = -model.decode(td["observation"], emb).log_prob(action).mean()
    torch.testing.assert_close(out["action_nll"], expected_action)
    torch.testing.assert_close(out["loss_action"], 0.01 * expected_action)
    assert out["loss_logvar_bound"].item() == pytest.approx(0.01 * (OBS + 1) * 10.5)
    torch.testing.assert_close(total_loss(out), out["loss_dynamics"] + out["loss_action"] + out["loss_logvar_bound"])


def test_padding_does_not_change_the_loss():
    model = make_model()
    loss = PCMLoss(model)
    short = chunk(B=2, T=5)
    padded = chunk(B=2, T=9)
    padded[:, :5] = short
    padded[:, 5:] = padded[:, 5:].apply(lambda x: torch.full_like(x, 7.0) if x.is_floating_point() else x)
    mask = torch.zeros(2, 9, dtype=torch.bool)
    mask[:, :5] = True
    padded["pcm", "mask"] = mask
    a, b = loss(short), loss(padded)
    for key in ("loss_dynamics", "loss_action", "dynamics_mse"):
        torch.testing.assert_close(a[key], b[key])


def test_invalid_next_observations_are_masked_even_when_nan():
    model = make_model()
    loss = PCMLoss(model)
    td = chunk()
    reference = loss(td[:, :3])
    td["next", "observation"][:, 3:] = float("nan")
    valid = torch.zeros(3, 6, dtype=torch.bool)
    valid[:, :3] = True
    td["pcm", "valid_next"] = valid
    out = loss(td)
    assert math.isfinite(out["loss_dynamics"].item())
    torch.testing.assert_close(out["dynamics_mse"], reference["dynamics_mse"])


def test_mse_option_and_gradients_reach_the_encoder():
    model = make_model().train()
    out = PCMLoss(model, dynamics_loss="mse")(chunk())
    torch.testing.assert_close(out["loss_dynamics"], out["dynamics_mse"])
    total_loss(out).backward()
    assert model.encoder.input_layer.weight.grad.abs().sum() > 0
    # only the action term: the encoder still learns from it
    model.zero_grad()
    PCMLoss(model)(chunk())["loss_action"].backward()
    assert model.encoder.gru.weight_hh_l0.grad.abs().sum() > 0


def test_pam_loss_has_no_action_term():
    model = make_model(policy_conditioned=False)
    out = PCMLoss(model)(chunk())
    assert out["loss_action"].item() == 0.0
    assert ("pcm", "hidden") not in out.keys(True)


def test_returns_detached_state_for_truncated_bptt():
    model = make_model()
    loss = PCMLoss(model)
    td = chunk(T=8)
    first = loss(td[:, :4])
    rest = td[:, 4:].clone()
    # the carried state enters as TensorDict entries at step 0 (an expanded view, TorchRL-style)
    rest.set("pcm", rest.get("pcm").update(first["pcm"].unsqueeze(1).expand(*rest.shape)))
    second = loss(rest)
    _, last = model.sequence(td["observation"], td["action"])
    torch.testing.assert_close(second["pcm", "hidden"], last["hidden"])
    assert not first["pcm", "hidden"].requires_grad
    # without the entries the chunk would restart its episodes: a different state
    assert not torch.allclose(loss(td[:, 4:])["pcm", "hidden"], last["hidden"])


def test_termination_head_is_trained_with_bce():
    model = make_model(learned_termination=True)
    out = PCMLoss(model)(chunk())
    assert out["loss_termination"].item() > 0


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="dynamics_loss"):
        PCMLoss(make_model(), dynamics_loss="l1")
    with pytest.raises(ValueError, match="action_weight"):
        PCMLoss(make_model(), action_weight=-1)
    with pytest.raises(ValueError, match="rollout_steps"):
        PCMLoss(make_model(), rollout_steps=0)
    with pytest.raises(ValueError, match="rollout_stride must be >= 1"):
        PCMLoss(make_model(), rollout_steps=3, rollout_stride=0)
    with pytest.raises(ValueError, match="action_stride must be >= 1"):
        PCMLoss(make_model(), action_stride=0)
    with pytest.raises(ValueError, match="input_noise must be >= 0"):
        PCMLoss(make_model(), input_noise=-0.1)
    with pytest.raises(ValueError, match="rollout_encoder must be one of"):
        PCMLoss(make_model(), rollout_steps=3, rollout_encoder="imagined")
    with pytest.raises(ValueError, match=r"embedding_dropout must be in \[0, 1\)"):
        PCMLoss(make_model(), embedding_dropout=1.0)
    with pytest.raises(ValueError, match=r"\[B, T, obs_dim\]"):
        PCMLoss(make_model())(chunk()[:, 0])


@pytest.mark.parametrize("policy_conditioned", [True, False])
def test_input_noise_perturbs_what_the_dynamics_read_and_scores_them_against_the_real_next_state(policy_conditioned):
    model = make_model(policy_conditioned=policy_conditioned)
    model.obs_std.copy_(torch.tensor([0.5, 1.0, 2.0, 4.0]))
    td = chunk()
    sigma = 0.3
    torch.manual_seed(5)
    noise = torch.randn_like(td["observation"])
    # by hand: the same loss on a copy whose observations are perturbed, the encoder reading the real ones
    perturbed = td.clone().set("observation", td["observation"] + sigma * model.obs_std * noise)
    embeddings, _ = model.sequence(td["observation"], td["action"])
    pred = model.predict(perturbed["observation"], td["action"], embeddings)
    target = model.normalize_targets(perturbed["observation"], td["next", "observation"], td["next", "reward"])
    by_hand = (pred.loc - target).pow(2).mean()
    model.train()  # the noise is drawn in train mode only
    torch.manual_seed(5)
    noisy = PCMLoss(model, input_noise=sigma, dynamics_loss="mse")(td)
    torch.testing.assert_close(noisy["dynamics_mse"], by_hand)
    clean = PCMLoss(model, dynamics_loss="mse")(td)
    assert not torch.allclose(noisy["dynamics_mse"], clean["dynamics_mse"])
    if policy_conditioned:  # the encoder and the decoder read the real observations
        torch.testing.assert_close(noisy["pcm", "hidden"], clean["pcm", "hidden"])
        torch.testing.assert_close(noisy["action_nll"], clean["action_nll"])
    model.eval()  # a holdout score: no noise
    torch.testing.assert_close(PCMLoss(model, input_noise=sigma)(td)["dynamics_mse"],
                               PCMLoss(model)(td)["dynamics_mse"])


def test_embedding_dropout_gives_the_dropped_steps_dynamics_the_start_embedding():
    model = make_model()
    td = chunk()
    embeddings, _ = model.sequence(td["observation"], td["action"])
    start = model.initial_state(td.shape).get("embedding")
    model.train()
    torch.manual_seed(3)
    dropped = torch.rand(td.shape) < 0.5  # the draw PCMLoss makes, with the same seed
    assert dropped.any() and not dropped.all()
    by_hand_embeddings = torch.where(dropped.unsqueeze(-1), start, embeddings)
    pred = model.predict(td["observation"], td["action"], by_hand_embeddings)
    target = model.normalize_targets(td["observation"], td["next", "observation"], td["next", "reward"])
    torch.manual_seed(3)
    out = PCMLoss(model, embedding_dropout=0.5, dynamics_loss="mse")(td)
    torch.testing.assert_close(out["dynamics_mse"], (pred.loc - target).pow(2).mean())
    clean = PCMLoss(model, dynamics_loss="mse")(td)
    assert not torch.allclose(out["dynamics_mse"], clean["dynamics_mse"])
    # the decoder and the encoder's carried state read the real embeddings
    torch.testing.assert_close(out["action_nll"], clean["action_nll"])
    torch.testing.assert_close(out["pcm", "embedding"], clean["pcm", "embedding"])
    model.eval()  # a holdout score: every step's own embedding
    torch.testing.assert_close(PCMLoss(model, embedding_dropout=0.5)(td)["dynamics_mse"],
                               PCMLoss(model)(td)["dynamics_mse"])


def open_loop_by_hand(model, td, steps, stride=1):
    """The multi-step term step by step: from every ``stride``-th start t, feed the model its own
    mean predictions (one start, one step at a time) and average each horizon's squared errors."""
    obs, act = td["observation"], td["action"]
    nxt, rew, mask = td["next", "observation"], td["next", "reward"], td["pcm", "mask"]
    emb, _ = model.sequence(obs, act)
    B, T = mask.shape
    per_horizon = {j: [] for j in range(2, steps + 1)}
    for b in range(B):
        for t in range(0, T, stride):
            s = obs[b, t]
            for j in range(1, steps + 1):
                u = t + j - 1  # the real step whose transition the j-step prediction targets
                if u >= T or not bool(mask[b, t:u + 1].all()):
                    break
                e = None if emb is None else emb[b, u]
                loc = model.predict(s, act[b, u], e).loc
                if j > 1:
                    target = model.normalize_targets(s, nxt[b, u], rew[b, u])
                    per_horizon[j].append((loc - target).pow(2).mean())
                s = s + loc[:OBS] * model.delta_std + model.delta_mean
    return torch.stack([torch.stack(v).mean() for v in per_horizon.values()]).mean()


@pytest.mark.parametrize("policy_conditioned", [True, False])
def test_open_loop_loss_matches_feeding_the_model_its_own_predictions(policy_conditioned):
    model = make_model(policy_conditioned=policy_conditioned)
    mask = torch.ones(3, 7, dtype=torch.bool)
    mask[1, 4:] = False  # a short episode: its chains stop at its end
    td = chunk(B=3, T=7, mask=mask)
    out = PCMLoss(model, rollout_steps=4, rollout_weight=0.5)(td)
    torch.testing.assert_close(out["loss_rollout"], 0.5 * open_loop_by_hand(model, td, 4))
    torch.testing.assert_close(out["member_rollout_mse"], open_loop_by_hand(model, td, 4).reshape(1))  # unweighted
    one_step = PCMLoss(model)(td)
    assert "loss_rollout" not in one_step.keys()
    torch.testing.assert_close(out["loss_dynamics"], one_step["loss_dynamics"])  # the one-step term is unchanged
    short = chunk(B=2, T=3)  # chains longer than the chunk stop at its end
    torch.testing.assert_close(PCMLoss(model, rollout_steps=10)(short)["loss_rollout"],
                               open_loop_by_hand(model, short, 3))
    # chains from every 3rd step only (starts 0, 3, 6 of 7: the last one has no step left)
    strided = PCMLoss(model, rollout_steps=4, rollout_stride=3)(td)["loss_rollout"]
    torch.testing.assert_close(strided, open_loop_by_hand(model, td, 4, stride=3))
    assert not torch.allclose(strided, open_loop_by_hand(model, td, 4))


def imagined_chains_by_hand(model, td, steps, stride=1, fixed_encoder=False):
    """The multi-step term as imagined rollouts: from every ``stride``-th start t, the encoder
    state that has read the real history before ``s_t``, then the model's own step
    (:meth:`predict_step`, as ``PCMEnv``) fed the data's actions, its encoder reading the
    predicted states (``fixed_encoder``: each encoder state a constant)."""
    obs, act = td["observation"], td["action"]
    nxt, rew = td["next", "observation"], td["next", "reward"]
    B, T = obs.shape[:2]
    per_horizon = {j: [] for j in range(2, steps + 1)}
    for b in range(B):
        for t in range(0, T - 1, stride):
            state = model.initial_state(()) if t == 0 else model.sequence(obs[b, :t], act[b, :t])[1]
            s, _, state = model.predict_step(obs[b, t], act[b, t], state)[:3]  # reads the real s_t
            for u in range(t + 1, min(t + steps, T)):  # the (u - t + 1)-step prediction
                state = state.detach() if fixed_encoder else state
                s_next, r, state = model.predict_step(s, act[b, u], state)[:3]
                loc = model.normalize_targets(s, s_next, r)
                per_horizon[u - t + 1].append((loc - model.normalize_targets(s, nxt[b, u], rew[b, u])).pow(2).mean())
                s = s_next
    return torch.stack([torch.stack(v).mean() for v in per_horizon.values() if v]).mean()


def test_open_loop_chains_can_run_the_encoder_on_their_own_predicted_states():
    model = make_model()
    td = chunk(B=2, T=7)
    out = PCMLoss(model, rollout_steps=4, rollout_stride=2, rollout_encoder="predicted")(td)
    torch.testing.assert_close(out["member_rollout_mse"], imagined_chains_by_hand(model, td, 4, stride=2).reshape(1))
    data = PCMLoss(model, rollout_steps=4, rollout_stride=2)(td)
    assert not torch.allclose(out["member_rollout_mse"], data["member_rollout_mse"])  # the embeddings differ
    torch.testing.assert_close(out["loss_dynamics"], data["loss_dynamics"])  # the one-step term is the same
    torch.testing.assert_close(out["pcm", "hidden"], data["pcm", "hidden"])  # and the carried state
    two = PCMLoss(model, rollout_steps=2, rollout_encoder="predicted")(td)  # no step reads a prediction yet
    torch.testing.assert_close(two["loss_rollout"], PCMLoss(model, rollout_steps=2)(td)["loss_rollout"])
    out["loss_rollout"].backward()
    assert model.encoder.input_layer.weight.grad.abs().sum() > 0
    pam = make_model(policy_conditioned=False)  # PAM has no encoder: the option changes nothing
    torch.testing.assert_close(PCMLoss(pam, rollout_steps=3, rollout_encoder="predicted")(td)["loss_rollout"],
                               PCMLoss(pam, rollout_steps=3)(td)["loss_rollout"])


def test_predicted_fixed_chains_read_the_same_embeddings_but_only_the_dynamics_learn_from_them():
    model = make_model()
    td = chunk(B=2, T=7)
    fixed = PCMLoss(model, rollout_steps=4, rollout_stride=2, rollout_encoder="predicted_fixed")(td)
    trained = PCMLoss(model, rollout_steps=4, rollout_stride=2, rollout_encoder="predicted")(td)
    torch.testing.assert_close(fixed["loss_rollout"], trained["loss_rollout"])  # the same forward pass
    by_hand = imagined_chains_by_hand(model, td, 4, stride=2, fixed_encoder=True)
    torch.testing.assert_close(fixed["loss_rollout"], by_hand)
    params = dict(model.named_parameters())
    got = torch.autograd.grad(fixed["loss_rollout"], list(params.values()), allow_unused=True)
    want = torch.autograd.grad(by_hand, list(params.values()), allow_unused=True)
    for name, g, w in zip(params, got, want):
        torch.testing.assert_close(g, w, msg=name)
    # the encoder learns from the chains only through the real history's embedding at each start
    weight = params["encoder.input_layer.weight"]
    through_predictions = torch.autograd.grad(trained["loss_rollout"], weight)[0]
    assert not torch.allclose(got[list(params).index("encoder.input_layer.weight")], through_predictions)


def test_open_loop_loss_ignores_unknown_next_observations_and_keeps_gradients_finite():
    model = make_model().train()
    td = chunk(B=2, T=6)
    td["pcm", "valid_next"] = torch.ones(2, 6, dtype=torch.bool)
    td["pcm", "valid_next"][0, 2] = False
    td["next", "observation"][0, 2] = float("nan")  # a timeout: next observation unknown
    out = PCMLoss(model, rollout_steps=3)(td)
    out["loss_rollout"].backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(bool(torch.isfinite(g).all()) for g in grads)
    assert any(float(g.abs().sum()) > 0 for g in grads)
    clean = td.clone()
    clean["next", "observation"][0, 2] = 123.0  # any value there: the chains through it are cut
    torch.testing.assert_close(PCMLoss(model.eval(), rollout_steps=3)(clean)["loss_rollout"],
                               PCMLoss(model.eval(), rollout_steps=3)(td)["loss_rollout"])


def test_action_stride_decodes_every_s_th_real_step_only():
    model = make_model()
    mask = torch.ones(3, 7, dtype=torch.bool)
    mask[1, 4:] = False  # padding at steps 4.. of row 1: of its decoded steps 0, 3, 6 only 0 and 3 count
    td = chunk(B=3, T=7, mask=mask)
    out = PCMLoss(model, action_stride=3)(td)
    emb, _ = model.sequence(td["observation"], td["action"])
    nll = -model.decode(td["observation"], emb).log_prob(td["action"].clamp(-1 + 2e-3, 1 - 2e-3))
    decoded = torch.zeros_like(mask)
    decoded[:, ::3] = True
    expected = nll[mask & decoded].mean()
    torch.testing.assert_close(out["action_nll"], expected)
    assert not torch.allclose(expected, nll[mask].mean())
    every_step = PCMLoss(model)(td)
    torch.testing.assert_close(out["loss_dynamics"], every_step["loss_dynamics"])  # the dynamics see every step


@pytest.mark.parametrize("kw", [dict(rollout_steps=3), dict(rollout_steps=3, action_stride=2)],
                         ids=["rollout", "rollout+action_stride"])
def test_shares_of_a_split_batch_add_up_to_the_whole_batch_loss(kw):
    """What training across processes relies on: with the counts summed over the parts (the
    all-reduce), each part's terms are its share of the whole batch's, the open-loop one and a
    strided action term included."""
    model = make_model()
    mask = torch.ones(4, 7, dtype=torch.bool)
    mask[0, 3:] = mask[3, 5:] = False
    td = chunk(B=4, T=7, mask=mask)
    parts, counts = [td[:1], td[1:]], []
    for part in parts:  # each part's own counts, as every rank holds them before the all-reduce
        PCMLoss(model, **kw, count_reducer=lambda c: counts.append(c) or c)(part)
    summed = counts[0] + counts[1]
    shares = [PCMLoss(model, **kw, count_reducer=lambda c: summed)(p) for p in parts]
    whole = PCMLoss(model, **kw)(td)
    for key in ("loss_dynamics", "loss_action", "loss_rollout"):
        torch.testing.assert_close(shares[0][key] + shares[1][key], whole[key])


@pytest.mark.parametrize("members", [1, 2])
def test_without_policy_conditioning_the_dynamics_read_the_start_embedding_and_nothing_else_runs(members):
    """The encoder warm-up's loss: a constant embedding (the encoder's at an episode start) at
    every step, no action term, no gradient into the encoder or decoder, no carried state."""
    model = make_model(ensemble_size=members)
    td = chunk() if members == 1 else chunk().expand(members, 3, 6).clone()
    out = PCMLoss(model, condition_on_policy=False)(td)
    start = model.initial_state(td.shape)["embedding"]
    assert torch.equal(start[..., 0, :], start[..., -1, :])  # one embedding for every step
    pred = model.predict(td["observation"], td["action"], start)
    target = model.normalize_targets(td["observation"], td["next", "observation"], td["next", "reward"])
    nll = 0.5 * ((pred.loc - target) ** 2 / pred.logvar.exp() + pred.logvar)
    expected = nll.mean() * members  # the members' means, summed
    torch.testing.assert_close(out["loss_dynamics"], expected)
    assert out["loss_action"].item() == 0.0 and "action_nll" not in out.keys() and "pcm" not in out.keys()
    total_loss(out).backward()
    assert all(p.grad is None for p in [*model.encoder.parameters(), *model.decoder.parameters()])
    assert model.dynamics.input_layer.weight.grad.abs().sum() > 0
    conditioned = PCMLoss(model)(td)
    assert not torch.allclose(conditioned["loss_dynamics"], out["loss_dynamics"])
