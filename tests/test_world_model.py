"""PolicyConditionedWorldModel: shapes, step == sequence, PAM, persistence and its errors."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_pcm.nn import ResidualBlock, SoftClampedLogVar
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

OBS, ACT = 5, 2


def small_config(**kw):
    base = dict(obs_dim=OBS, act_dim=ACT, hidden_size=32, encoder_hidden_size=16, embedding_size=8,
                decoder_hidden_size=32)
    return WorldModelConfig(**{**base, **kw})


def random_stats():
    g = torch.Generator().manual_seed(1)
    return {
        "obs_mean": torch.randn(OBS, generator=g), "obs_std": torch.rand(OBS, generator=g) + 0.5,
        "delta_mean": torch.randn(OBS, generator=g), "delta_std": torch.rand(OBS, generator=g) + 0.5,
        "reward_mean": torch.randn(1, generator=g), "reward_std": torch.rand(1, generator=g) + 0.5,
    }


def step(model, obs, act, state, **kwargs):
    """One raw prediction through the model's TensorDict forward, unpacked."""
    td = TensorDict({"observation": obs, "action": act}, batch_size=obs.shape[:-1])
    if state is not None:
        td.set("pcm", state)
    out = model(td, **kwargs)
    return (out["next", "observation"], out["next", "reward"],
            out.get(("next", "pcm", "termination_prob"), None), out.get(("next", "pcm"), None))


@pytest.fixture
def model():
    return PolicyConditionedWorldModel(small_config(), stats=random_stats()).eval()


def test_shapes_in_step_mode_with_any_batch_dims(model):
    for batch in [(), (3,), (2, 4)]:
        state = model.initial_state(batch)
        assert state["hidden"].shape == (*batch, 3, 16)
        assert state["embedding"].shape == (*batch, 8)
        obs, act = torch.randn(*batch, OBS), torch.rand(*batch, ACT)
        next_obs, reward, term, new_state = step(model, obs, act, state)
        assert next_obs.shape == (*batch, OBS) and reward.shape == (*batch, 1)
        assert term is None
        assert new_state["hidden"].shape == state["hidden"].shape


def test_shapes_in_sequence_mode(model):
    emb, last = model.sequence(torch.randn(4, 9, OBS), torch.rand(4, 9, ACT))
    assert emb.shape == (4, 9, 8)
    assert last["hidden"].shape == (4, 3, 16) and last["embedding"].shape == (4, 8)
    pred = model.predict(torch.randn(4, 9, OBS), torch.rand(4, 9, ACT), emb)
    assert pred.loc.shape == (4, 9, OBS + 1) and pred.logvar.shape == (4, 9, OBS + 1)


def test_step_mode_equals_sequence_mode(model):
    obs, act = torch.randn(3, 12, OBS), torch.rand(3, 12, ACT) * 2 - 1
    emb, last = model.sequence(obs, act)
    pred = model.predict(obs, act, emb)
    state = model.initial_state((3,))
    for t in range(12):
        step_pred = model.predict(obs[:, t], act[:, t], state["embedding"])
        torch.testing.assert_close(step_pred.loc, pred.loc[:, t], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(step_pred.logvar, pred.logvar[:, t], atol=1e-5, rtol=1e-5)
        state = model.advance(state, obs[:, t], act[:, t])
    torch.testing.assert_close(state["hidden"], last["hidden"], atol=1e-5, rtol=1e-5)


def test_chunked_sequence_carrying_state_equals_one_pass(model):
    obs, act = torch.randn(2, 10, OBS), torch.rand(2, 10, ACT)
    emb, _ = model.sequence(obs, act)
    e1, s1 = model.sequence(obs[:, :4], act[:, :4])
    e2, _ = model.sequence(obs[:, 4:], act[:, 4:], s1)
    torch.testing.assert_close(torch.cat([e1, e2], 1), emb, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("members", [1, 3])
def test_every_step_states_are_the_step_by_step_encoder_states(members):
    model = PolicyConditionedWorldModel(small_config(ensemble_size=members))
    batch = (4,) if members == 1 else (members, 4)
    obs, act = torch.randn(*batch, 6, OBS), torch.rand(*batch, 6, ACT) * 2 - 1
    states, last = model.sequence(obs, act, every_step=True)
    assert states.batch_size == (*batch, 6) and states["hidden"].shape == (*batch, 6, 3, 16)
    torch.testing.assert_close(states["embedding"], model.sequence(obs, act)[0])
    state = model.initial_state(batch)
    for t in range(6):  # the state at t has read the steps before t
        torch.testing.assert_close(states[..., t].to_dict(), state.to_dict(), atol=1e-6, rtol=1e-5)
        state = model.advance(state, obs[..., t, :], act[..., t, :])
    torch.testing.assert_close(last.to_dict(), state.to_dict(), atol=1e-6, rtol=1e-5)


def test_embedding_at_t_never_sees_current_action(model):
    obs, act = torch.randn(2, 6, OBS), torch.rand(2, 6, ACT)
    emb, _ = model.sequence(obs, act)
    act2 = act.clone()
    act2[:, 3] += 1.0  # changes z from t = 4 on, not before
    emb2, _ = model.sequence(obs, act2)
    torch.testing.assert_close(emb[:, :4], emb2[:, :4])
    assert not torch.allclose(emb[:, 4:], emb2[:, 4:])


def test_step_denormalises_predictions(model):
    obs, act = torch.randn(4, OBS), torch.rand(4, ACT)
    state = model.initial_state((4,))
    pred = model.predict(obs, act, state["embedding"])
    next_obs, reward, _, _ = step(model, obs, act, state)
    torch.testing.assert_close(next_obs, obs + pred.loc[:, :OBS] * model.delta_std + model.delta_mean)
    torch.testing.assert_close(reward, pred.loc[:, OBS:] * model.reward_std + model.reward_mean)


def test_sampled_step_is_seeded(model):
    obs, act, state = torch.randn(4, OBS), torch.rand(4, ACT), model.initial_state((4,))
    a = step(model, obs, act, state, sample=True, generator=torch.Generator().manual_seed(3))[0]
    b = step(model, obs, act, state, sample=True, generator=torch.Generator().manual_seed(3))[0]
    c = step(model, obs, act, state, sample=True, generator=torch.Generator().manual_seed(4))[0]
    mean = step(model, obs, act, state)[0]
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c) and not torch.allclose(a, mean)


def test_tensordict_forward_matches_the_parts(model):
    state = model.initial_state((3,))
    td = TensorDict({"observation": torch.randn(3, OBS), "action": torch.rand(3, ACT),
                     ("pcm", "hidden"): state["hidden"], ("pcm", "embedding"): state["embedding"]}, [3])
    out = model(td.clone())
    pred = model.predict(td["observation"], td["action"], state["embedding"])
    next_state = model.advance(state, td["observation"], td["action"])
    torch.testing.assert_close(out["next", "observation"],
                               td["observation"] + pred.loc[:, :OBS] * model.delta_std + model.delta_mean)
    torch.testing.assert_close(out["next", "reward"], pred.loc[:, OBS:] * model.reward_std + model.reward_mean)
    torch.testing.assert_close(out["next", "pcm", "hidden"], next_state["hidden"])


def test_decoder_is_a_tanh_normal_inside_action_bounds():
    model = PolicyConditionedWorldModel(small_config(action_low=-2.0, action_high=[1.0, 3.0]))
    state = model.initial_state((100,))
    sample = model.decode(torch.randn(100, OBS), state["embedding"]).sample()
    assert sample.shape == (100, ACT)
    assert bool((sample[:, 0] >= -2).all() and (sample[:, 0] <= 1).all())
    assert bool((sample[:, 1] >= -2).all() and (sample[:, 1] <= 3).all())


def test_pam_has_no_encoder_and_the_same_dynamics_architecture():
    pcm = PolicyConditionedWorldModel(small_config())
    pam = PolicyConditionedWorldModel(small_config(policy_conditioned=False))
    assert pam.encoder is None and pam.decoder is None
    assert not any(name.startswith(("encoder", "decoder")) for name, _ in pam.named_parameters())
    assert pam.initial_state((3,)) is None
    pcm_shapes = {n: p.shape for n, p in pcm.dynamics.named_parameters()}
    pam_shapes = {n: p.shape for n, p in pam.dynamics.named_parameters()}
    assert pcm_shapes.keys() == pam_shapes.keys()
    for name in pam_shapes:
        if name == "blocks.0.linear.weight":  # the layer where z joins: only z's columns differ
            assert pcm_shapes[name][-1] - pam_shapes[name][-1] == 8
        else:
            assert pcm_shapes[name] == pam_shapes[name], name
    next_obs, reward, _, state = step(pam, torch.randn(2, OBS), torch.rand(2, ACT), None)
    assert state is None and next_obs.shape == (2, OBS)
    with pytest.raises(RuntimeError, match="no policy decoder"):
        pam.decode(torch.randn(2, OBS), torch.zeros(2, 8))


def test_learned_termination_head():
    model = PolicyConditionedWorldModel(small_config(learned_termination=True))
    _, _, term, _ = step(model, torch.randn(4, OBS), torch.rand(4, ACT), model.initial_state((4,)))
    assert term.shape == (4, 1) and bool(((term >= 0) & (term <= 1)).all())


def test_normalisation_buffers_follow_device_and_dtype(model):
    double = model.to(torch.float64)
    assert double.obs_mean.dtype == torch.float64
    next_obs, *_ = step(double, torch.randn(2, OBS, dtype=torch.float64), torch.rand(2, ACT, dtype=torch.float64),
                               double.initial_state((2,)))
    assert next_obs.dtype == torch.float64


def test_bad_statistics_are_named():
    stats = random_stats()
    stats["obs_std"] = torch.zeros(OBS)
    with pytest.raises(ValueError, match="obs_std"):
        PolicyConditionedWorldModel(small_config(), stats=stats)
    stats = random_stats()
    stats["delta_mean"] = torch.zeros(OBS + 1)
    with pytest.raises(ValueError, match="delta_mean.*shape"):
        PolicyConditionedWorldModel(small_config(), stats=stats)
    with pytest.raises(KeyError, match="reward_std"):
        PolicyConditionedWorldModel(small_config(), stats={k: v for k, v in random_stats().items() if k != "reward_std"})
    with pytest.raises(ValueError, match="embedding_size"):
        small_config(embedding_size=0)


def test_save_load_round_trip_gives_identical_predictions(model, tmp_path):
    path = model.save(tmp_path / "m.pt")
    loaded = PolicyConditionedWorldModel.load(path).eval()
    assert loaded.config == model.config
    obs, act = torch.randn(3, 7, OBS), torch.rand(3, 7, ACT)
    for m in (model, loaded):
        m.out = m.predict(obs, act, m.sequence(obs, act)[0]).loc
    torch.testing.assert_close(model.out, loaded.out, rtol=0, atol=0)
    torch.testing.assert_close(loaded.obs_std, model.obs_std)
    # a second round trip changes nothing either
    again = PolicyConditionedWorldModel.load(loaded.save(tmp_path / "m2.pt")).eval()
    torch.testing.assert_close(again.predict(obs, act, again.sequence(obs, act)[0]).loc, model.out, rtol=0, atol=0)
    assert not list(tmp_path.glob("*.tmp"))


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        PolicyConditionedWorldModel.load(tmp_path / "missing.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00not a checkpoint at all")
    with pytest.raises(ValueError, match="corrupt.pt.*corrupt"):
        PolicyConditionedWorldModel.load(corrupt)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match="other.pt is not a torchrl-pcm world-model checkpoint"):
        PolicyConditionedWorldModel.load(other)
    model = PolicyConditionedWorldModel(small_config())
    payload = model.checkpoint_dict()
    payload["format_version"] = 99
    future = tmp_path / "future.pt"
    torch.save(payload, future)
    with pytest.raises(ValueError, match="future.pt has checkpoint format version 99"):
        PolicyConditionedWorldModel.load(future)
    payload = model.checkpoint_dict()
    payload["config"]["hidden_size"] = 64  # weights no longer fit
    mismatched = tmp_path / "mismatched.pt"
    torch.save(payload, mismatched)
    with pytest.raises(ValueError, match="mismatched.pt: checkpoint does not match"):
        PolicyConditionedWorldModel.load(mismatched)


def test_residual_block_and_logvar_clamp():
    block = ResidualBlock(4, dropout=0.0)
    x = torch.randn(3, 4)
    expected = block.norm(x + torch.nn.functional.silu(block.linear(x)))
    torch.testing.assert_close(block(x), expected)
    clamp = SoftClampedLogVar(2, init_max=0.5, init_min=-10.0)
    out = clamp(torch.tensor([[1e3, -1e3], [0.0, -3.0]])).detach()
    assert out[0, 0] == pytest.approx(0.5, abs=1e-3) and out[0, 1] == pytest.approx(-10.0, abs=1e-3)
    assert out[1, 0] == pytest.approx(0.0, abs=0.6)  # inside the bounds: nearly the identity
    assert clamp.penalty().item() == pytest.approx(2 * 0.5 + 2 * 10.0)


def test_encoder_state_is_a_tensordict_of_the_pcm_entries(model):
    state = model.initial_state((2,))
    assert isinstance(state, TensorDictBase) and state.batch_size == torch.Size([2])
    assert set(state.keys()) == {"hidden", "embedding"}


def test_env_id_and_initial_observations_travel_with_the_checkpoint(model, tmp_path):
    model.env_id = "Hopper-v5"
    model.initial_observations = torch.randn(6, OBS)
    loaded = PolicyConditionedWorldModel.load(model.save(tmp_path / "m.pt"))
    assert loaded.env_id == "Hopper-v5"
    torch.testing.assert_close(loaded.initial_observations, model.initial_observations)
