"""A hand-written planning dynamics with a known optimum, for controller tests."""

from __future__ import annotations

import torch

from torchrl_pcm.planning import PlanningDynamics


class TargetSequence(PlanningDynamics):
    """Reward ``-(a_t - a*_{step + t})^2`` summed over dims; the state is the time index.

    ``observation[..., 0]`` carries the real time step, so the optimum plan from step ``s`` is
    ``a*[s : s + H]``; ``a*`` may lie outside the bounds (then the best is the clipped target).
    """

    def __init__(self, target: torch.Tensor, low, high):
        self.target = target  # [T, act_dim]
        self.obs_dim, self.act_dim = 1, target.shape[-1]
        self.action_low = torch.as_tensor(low, dtype=torch.float32).expand(self.act_dim).clone()
        self.action_high = torch.as_tensor(high, dtype=torch.float32).expand(self.act_dim).clone()
        self.calls = 0

    def initial(self, obs, history):
        return obs[:, 0].long()

    def rollout(self, plan_state, actions, generator=None):
        self.calls += 1
        B, K, H, A = actions.shape
        idx = (plan_state[:, None] + torch.arange(H)[None]).clamp(max=self.target.shape[0] - 1)
        goal = self.target[idx]  # [B, H, A]
        return -((actions - goal[:, None]) ** 2).sum((-1, -2))
