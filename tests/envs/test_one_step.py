"""One imagined step for every path: env.rollout, the OPE driver and the MPC planner agree exactly.

The same starts and the same action sequences go through ``PCMEnv.rollout`` (TorchRL's
``EnvBase.step`` -> ``ModelBasedEnvBase._step``), ``PCMEnv.lean_rollout`` with a policy (what
``evaluate`` runs), ``evaluate`` itself, and the planner's model rollout
(``WorldModelDynamics.imagine`` / ``.rollout``), for mean and sampled predictions and for every
termination mode. Up to each row's first done, observations, rewards and done flags must match.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from torchrl_pcm.envs import PCMEnv
from torchrl_pcm.evaluation import evaluate
from torchrl_pcm.evaluation.ope import starting_observations
from torchrl_pcm.evaluation.returns import discounted_return
from torchrl_pcm.planning import WorldModelDynamics
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

OBS, ACT, N, T, MAX_STEPS = 11, 3, 6, 12, 10
KEYS = ["observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
        ("next", "terminated"), ("next", "truncated")]


def model_with_termination_head():
    torch.manual_seed(0)
    cfg = WorldModelConfig(OBS, ACT, hidden_size=32, num_layers=2, encoder_hidden_size=16,
                           encoder_layers=2, embedding_size=8, decoder_hidden_size=32,
                           decoder_layers=2, learned_termination=True)
    model = PolicyConditionedWorldModel(cfg)
    model.set_normalization(dict(
        obs_mean=torch.zeros(OBS), obs_std=torch.ones(OBS), delta_mean=torch.zeros(OBS),
        delta_std=torch.full((OBS,), 0.1), reward_mean=torch.zeros(1), reward_std=torch.ones(1),
        obs_min=torch.full((OBS,), -0.4), obs_max=torch.full((OBS,), 1.3),
    ))
    with torch.no_grad():  # the height falls by ~0.05 a step, so rows end at different steps
        head = model.dynamics.output_layer
        head.weight.mul_(0.1)
        head.bias.zero_()
        head.bias[:, 0] = -0.5  # normalised delta of the height (delta_std 0.1)
        head.bias[:, OBS + 1:2 * (OBS + 1)] = -3.0  # log-variance: small sampling noise
        head.bias[:, -1] = -1.5  # termination logit: p ~ 0.2, so Bernoulli draws end some rows
    return model.eval()


class ReplayActions(TensorDictModuleBase):
    """A policy that plays ``actions[row, step_count]``: the same sequences on every path."""

    in_keys = ["step_count"]
    out_keys = ["action"]

    def __init__(self, actions):
        super().__init__()
        self.actions = actions

    def forward(self, td):
        steps = td.get("step_count").reshape(-1).clamp_max(self.actions.shape[1] - 1)
        return td.set("action", self.actions[torch.arange(self.actions.shape[0]), steps])


def falls_below(next_obs):  # a callable termination: the first coordinate drops below 0.8
    return next_obs[..., :1] < 0.8


TERMINATIONS = {"rule": "rule", "model": "model", "none": "none", "callable": falls_below}


def first_done_mask(traj):
    done = traj["next", "done"].squeeze(-1)
    return (torch.cumsum(done.long(), -1) - done.long()) == 0  # steps up to and incl. the first done


@pytest.mark.parametrize("sample", [False, True])
@pytest.mark.parametrize("termination", list(TERMINATIONS))
def test_env_rollout_ope_driver_and_planner_agree(sample, termination):
    model = model_with_termination_head()
    g = torch.Generator().manual_seed(1)
    pool = torch.zeros(N, OBS)
    pool[:, 0] = torch.linspace(0.75, 1.35, N)
    pool[:, 1:] = 0.01 * torch.randn(N, OBS - 1, generator=g)
    actions = torch.rand(N, T, ACT, generator=g) * 2.4 - 1.2  # some outside the bounds: clamped
    env = PCMEnv(model, pool, env_id="Hopper-v5", termination=TERMINATIONS[termination],
                 max_steps=MAX_STEPS, sample=sample, seed=3)
    starts = starting_observations(pool, N, seed=3)  # what evaluate(seed=3) draws
    policy = ReplayActions(actions)

    def start():
        return env.reset(TensorDict({"observation": starts.clone()}, [N]), set_state=True)

    env.set_seed(3)
    via_env = env.rollout(T, policy, tensordict=start(), auto_reset=False, break_when_any_done=False)
    env.set_seed(3)
    via_lean = env.lean_rollout(policy, T, start(), break_when_all_done=False)
    env.set_seed(3)
    planner = WorldModelDynamics(env)
    via_plan = planner.imagine(planner.initial(starts, model.initial_state((N,))), actions[:, None])
    via_plan = via_plan[:, 0]  # [B=N, K=1, T] -> [N, T]

    mask = first_done_mask(via_env)
    for other in (via_lean, via_plan):
        torch.testing.assert_close(first_done_mask(other), mask, rtol=0, atol=0)
        for key in KEYS:
            a, b = via_env[key][mask], other[key][mask]
            torch.testing.assert_close(b, a, rtol=0, atol=1e-6, msg=f"{key} differs")
    # the step executes clamped actions: pre-clamped sequences give the same trajectory
    env.set_seed(3)
    clamped = env.lean_rollout(ReplayActions(actions.clamp(-1, 1)), T, start(), break_when_all_done=False)
    torch.testing.assert_close(clamped["next", "observation"][mask], via_lean["next", "observation"][mask])
    if termination in ("rule", "callable"):  # the rule really fired for some rows, not for all
        ended = via_env["next", "terminated"].squeeze(-1).any(-1)
        assert bool(ended.any()) and not bool(ended.all())

    # evaluate (the OPE path) and the planner's returns equal returns computed from env.rollout
    gamma = 0.9
    disc, undisc, lengths = discounted_return(via_env["next", "reward"].squeeze(-1), gamma,
                                              via_env["next", "done"].squeeze(-1))
    est = evaluate(env, {"replay": policy}, num_rollouts=N, max_steps=T, gamma=gamma, seed=3,
                   progress=False)["replay"]
    assert est.returns == pytest.approx(disc.tolist(), abs=1e-5)
    assert est.lengths == lengths.tolist()
    env.set_seed(3)
    plan_returns = planner.rollout(planner.initial(starts, model.initial_state((N,))), actions[:, None])
    torch.testing.assert_close(plan_returns[:, 0], undisc.float(), rtol=0, atol=1e-4)


def test_one_implementation_of_each_rule():
    """The rules live in ImaginedStep only: no other module clamps, guards or terminates."""
    import inspect

    import torchrl_pcm.envs.pcm_env as pcm_env
    import torchrl_pcm.evaluation.ope as ope
    import torchrl_pcm.planning.models as models

    for module in (pcm_env, ope, models):
        src = inspect.getsource(module)
        for rule in ("torch.clamp(", "torch.where(finite", "termination_fn(", ">= self.max_steps",
                     "step_count + 1", "advance("):
            assert rule not in src, (module.__name__, rule)
