"""TorchRL composition without glue: transforms over PCMEnv, given starts, TorchRL planners on the real env."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs import InitTracker, RewardSum, StepCounter, TransformedEnv
from torchrl.modules import CEMPlanner, LSTMModule

from torchrl_pcm.envs import EncoderStateTracker, PCMEnv, make_env
from torchrl_pcm.evaluation import evaluate
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

OBS, ACT = 11, 3


def tiny(policy_conditioned=True):
    torch.manual_seed(0)
    return PolicyConditionedWorldModel(WorldModelConfig(
        OBS, ACT, policy_conditioned=policy_conditioned, hidden_size=16, encoder_hidden_size=8,
        encoder_layers=2, embedding_size=4, decoder_hidden_size=16)).eval()


def linear():
    torch.manual_seed(1)
    return TensorDictModule(torch.nn.Sequential(torch.nn.Linear(OBS, ACT), torch.nn.Tanh()),
                            ["observation"], ["action"])


def test_given_starts_survive_a_transformed_env_reset():
    env = TransformedEnv(PCMEnv(tiny(), torch.zeros(5, OBS), termination="none"), StepCounter())
    obs = torch.full((4, OBS), 0.5)
    td = env.reset(TensorDict({"observation": obs}, [4]), set_state=True)
    assert torch.equal(td["observation"], obs)


def test_observation_without_set_state_is_refused_not_replaced():
    env = PCMEnv(tiny(), torch.zeros(5, OBS), termination="none")
    with pytest.raises(ValueError, match="set_state=True"):
        env.reset(TensorDict({"observation": torch.ones(4, OBS)}, [4]), set_state=False)


def test_pcm_env_provides_step_count_and_is_init_itself():
    env = PCMEnv(tiny(), torch.zeros(5, OBS), termination="none", max_steps=3)
    traj = env.rollout(5, linear(), tensordict=env.reset(batch_size=2), auto_reset=False,
                       break_when_any_done=False)
    assert traj["step_count"][0, :4].flatten().tolist() == [0, 1, 2, 0]  # truncated at 3, reset
    assert traj["is_init"][0, :4].flatten().tolist() == [True, False, False, True]


@pytest.mark.parametrize("make_transform", [RewardSum, InitTracker, StepCounter])
def test_spec_built_transforms_work_with_a_fixed_batch(make_transform):
    """Transforms that build tensors from specs need PCMEnv(batch_size=[N]), as documented."""
    env = TransformedEnv(PCMEnv(tiny(), torch.zeros(5, OBS), termination="none", max_steps=4,
                                batch_size=[3]), make_transform())
    traj = env.rollout(4, linear())
    assert traj.shape == (3, 4)
    if make_transform is RewardSum:
        torch.testing.assert_close(traj["next", "episode_reward"][:, -1],
                                   traj["next", "reward"].sum(1))


def test_recurrent_policy_primer_with_a_fixed_batch():
    lstm = LSTMModule(input_size=OBS, hidden_size=8, in_key="observation", out_key="feat")
    env = TransformedEnv(PCMEnv(tiny(), torch.zeros(5, OBS), termination="none", max_steps=6,
                                batch_size=[3]), lstm.make_tensordict_primer())
    policy = TensorDictSequential(lstm, TensorDictModule(torch.nn.Linear(8, ACT), ["feat"], ["action"]))
    traj = env.rollout(6, policy)
    assert traj.shape == (3, 6) and bool((traj["next", "recurrent_state_h"] != 0).any())


def test_evaluate_runs_a_transformed_env_through_torchrl_rollout():
    base = PCMEnv(tiny(), torch.zeros(5, OBS), termination="none", max_steps=7)
    plain = evaluate(base, {"p": linear()}, num_rollouts=3, max_steps=7, progress=False)["p"]
    wrapped = TransformedEnv(PCMEnv(tiny(), torch.zeros(5, OBS), termination="none", max_steps=7),
                             StepCounter())
    est = evaluate(wrapped, {"p": linear()}, num_rollouts=3, max_steps=7, progress=False)["p"]
    assert est.lengths == plain.lengths == [7, 7, 7]
    assert est.returns == pytest.approx(plain.returns, abs=1e-5)


def test_missing_encoder_state_is_named():
    env = PCMEnv(tiny(), torch.zeros(5, OBS), termination="none")
    td = env.reset(batch_size=2).exclude(("pcm", "hidden")).set("action", torch.zeros(2, ACT))
    with pytest.raises(KeyError, match=r"\('pcm', 'hidden'\).*EncoderStateTracker"):
        env.step(td)


def test_tracker_follows_the_real_trajectory_and_torchrl_cem_drives_the_real_env():
    model = tiny()
    real = TransformedEnv(make_env("Hopper-v5"), EncoderStateTracker(model))
    planner = CEMPlanner(PCMEnv(model, torch.zeros(1, OBS), env_id="Hopper-v5", max_steps=None),
                         planning_horizon=3, optim_steps=2, num_candidates=8, top_k=2)
    real.set_seed(0)
    with torch.no_grad():
        traj = real.rollout(4, planner)
    assert traj.shape[0] >= 2 and bool((traj["action"].abs() <= 1).all())
    # independent check: the encoder run in sequence mode over the real (s, a) history
    T = traj.shape[0]
    _, want = model.sequence(traj["observation"][None], traj["action"][None])
    torch.testing.assert_close(traj["next", "pcm", "hidden"][T - 1], want["hidden"][0], atol=1e-5, rtol=0)
    torch.testing.assert_close(traj["pcm", "hidden"][0], model.initial_state(())["hidden"])


def test_tracker_refuses_pam():
    with pytest.raises(TypeError, match="PAM has no encoder state"):
        EncoderStateTracker(tiny(policy_conditioned=False))
