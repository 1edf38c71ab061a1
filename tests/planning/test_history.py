"""The real-trajectory encoder history a PCM sees during MPC: consumed once per real step, in order."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from torchrl_pcm.planning import CEMController, WorldModelDynamics
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

OBS, ACT, H, ITERS = 5, 2, 3, 2


def tiny_pcm(policy_conditioned=True):
    torch.manual_seed(0)
    return PolicyConditionedWorldModel(WorldModelConfig(
        obs_dim=OBS, act_dim=ACT, policy_conditioned=policy_conditioned, hidden_size=16,
        encoder_hidden_size=8, embedding_size=4, decoder_hidden_size=16, encoder_layers=2,
    ))


class Recorder:
    """Wraps ``model.advance`` and ``model.predict_step`` (every imagined step calls it); real
    advances have batch ``[B]`` (2-D obs), imagined ones ``[B, K]``."""

    def __init__(self, model, monkeypatch):
        self.real, self.imagined_first = [], []
        advance, predict_step = model.advance, model.predict_step

        def rec_advance(state, obs, action, *args, **kwargs):
            if obs.dim() == 2:
                self.real.append((obs.clone(), action.clone(), state))
            return advance(state, obs, action, *args, **kwargs)

        def rec_predict_step(obs, action, state, *args, **kwargs):
            self.imagined_first.append((obs.clone(), None if state is None else state.clone()))
            return predict_step(obs, action, state, *args, **kwargs)

        monkeypatch.setattr(model, "advance", rec_advance)
        monkeypatch.setattr(model, "predict_step", rec_predict_step)


def expected_state(model, obs_seq, act_seq):
    """Independent computation: the encoder run in sequence mode over the real history."""
    if len(obs_seq) == 0:
        return model.initial_state((1,))
    _, state = model.sequence(torch.stack(obs_seq)[None], torch.stack(act_seq)[None])
    return state


def make_ctrl(model):
    return CEMController(WorldModelDynamics(model), planning_horizon=H, num_candidates=6, top_k=2,
                         optim_steps=ITERS, seed=0)


def test_real_history_consumed_once_per_step_in_order(monkeypatch):
    model = tiny_pcm()
    rec = Recorder(model, monkeypatch)
    ctrl = make_ctrl(model)
    g = torch.Generator().manual_seed(0)
    observations = [torch.randn(OBS, generator=g) for _ in range(6)]
    actions = []
    for t, o in enumerate(observations):
        n_steps_before = len(rec.imagined_first)
        actions.append(ctrl(TensorDict({"observation": o}, []))["action"])
        # every candidate starts from the real obs and the encoder state of tau_{0:t-1}, tiled
        want = expected_state(model, observations[:t], actions[:t])
        starts = rec.imagined_first[n_steps_before::H]
        assert len(starts) == ITERS
        for obs_k, state_k in starts:
            assert obs_k.shape == (1, 6, OBS) and torch.equal(obs_k[0], o.expand(6, OBS))
            assert torch.allclose(state_k["hidden"][0], want["hidden"].expand(6, *want["hidden"].shape[1:]), atol=1e-6)
            assert torch.allclose(state_k["embedding"][0], want["embedding"].expand(6, -1), atol=1e-6)
    # the real pairs (s_t, a_t), t < T - 1, each exactly once and in order (the last is pending)
    assert len(rec.real) == len(observations) - 1
    for t, (o, a, _) in enumerate(rec.real):
        assert torch.equal(o[0], observations[t]) and torch.equal(a[0], actions[t])
    want = expected_state(model, observations[:-1], actions[:-1])
    assert torch.allclose(ctrl.history["hidden"], want["hidden"], atol=1e-6)


def test_episode_start_resets_history_via_is_init_and_reset(monkeypatch):
    model = tiny_pcm()
    rec = Recorder(model, monkeypatch)
    ctrl = make_ctrl(model)
    g = torch.Generator().manual_seed(1)
    obs = [torch.randn(OBS, generator=g) for _ in range(7)]
    init_flags = [True, False, False, True, False, False, False]
    acts = []
    for o, flag in zip(obs, init_flags):
        td = TensorDict({"observation": o, "is_init": torch.tensor([flag])}, [])
        acts.append(ctrl(td)["action"])
    # pair 2 ends the first episode and must never reach the encoder
    consumed = [r[0][0] for r in rec.real]
    assert len(consumed) == 5
    for got, t in zip(consumed, [0, 1, 3, 4, 5]):
        assert torch.equal(got, obs[t])
    # the second episode's first real advance starts from the episode-start state
    start = model.initial_state((1,))
    assert torch.allclose(rec.real[2][2]["hidden"], start["hidden"])
    want = expected_state(model, obs[3:6], acts[3:6])
    assert torch.allclose(ctrl.history["hidden"], want["hidden"], atol=1e-6)
    # an explicit reset() forgets the pending pair too
    ctrl.reset()
    n = len(rec.real)
    ctrl(TensorDict({"observation": obs[0]}, []))
    assert len(rec.real) == n
    assert torch.allclose(ctrl.history["hidden"], start["hidden"])


def test_step_count_zero_marks_episode_start(monkeypatch):
    model = tiny_pcm()
    rec = Recorder(model, monkeypatch)
    ctrl = make_ctrl(model)
    for t, count in enumerate([0, 1, 0, 1]):
        ctrl(TensorDict({"observation": torch.full((OBS,), float(t)),
                         "step_count": torch.tensor([count])}, []))
    assert [r[0][0, 0].item() for r in rec.real] == [0.0, 2.0]


def test_partial_reset_in_a_batch_of_envs(monkeypatch):
    model = tiny_pcm()
    ctrl = make_ctrl(model)
    g = torch.Generator().manual_seed(2)
    obs = [torch.randn(2, OBS, generator=g) for _ in range(4)]
    flags = [[True, True], [False, False], [True, False], [False, False]]  # env 0 restarts at t=2
    acts = [ctrl(TensorDict({"observation": o, "is_init": torch.tensor(f)[:, None]}, [2]))["action"]
            for o, f in zip(obs, flags)]
    row0 = expected_state(model, [obs[2][0]], [acts[2][0]])
    row1 = expected_state(model, [o[1] for o in obs[:3]], [a[1] for a in acts[:3]])
    assert torch.allclose(ctrl.history["hidden"][0], row0["hidden"][0], atol=1e-6)
    assert torch.allclose(ctrl.history["hidden"][1], row1["hidden"][0], atol=1e-6)


def test_pam_has_no_history():
    model = tiny_pcm(policy_conditioned=False)
    ctrl = make_ctrl(model)
    for _ in range(3):
        a = ctrl(TensorDict({"observation": torch.randn(OBS)}, []))["action"]
    assert ctrl.history is None and a.shape == (ACT,)


def test_world_model_rollout_matches_manual_loop_and_masks_after_termination():
    model = tiny_pcm()
    model.eval()

    def term(next_obs):  # terminate whenever the first predicted coordinate is positive
        return next_obs[..., :1] > 0

    dyn = WorldModelDynamics(model, termination=term)
    g = torch.Generator().manual_seed(3)
    obs, acts = torch.randn(1, OBS, generator=g), torch.rand(1, 4, 5, ACT, generator=g) * 2 - 1
    hist = model.advance(model.initial_state((1,)), obs, acts[:, 0, 0])
    got = dyn.rollout(dyn.initial(obs, hist), acts)
    for k in range(4):  # independent batch-1 loop
        o, s, total, alive = obs, hist, 0.0, True
        with torch.no_grad():
            for t in range(5):
                out = model(TensorDict({"observation": o, "action": acts[:, k, t], "pcm": s}, [1]))
                o, r, s = out["next", "observation"], out["next", "reward"], out["next", "pcm"]
                total += r.item() if alive else 0.0
                alive = alive and not bool(term(o))
        assert abs(got[0, k].item() - total) < 1e-4
