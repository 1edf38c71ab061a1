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
    with pytest.raises(ValueError, match=r"\[B, T, obs_dim\]"):
        PCMLoss(make_model())(chunk()[:, 0])
