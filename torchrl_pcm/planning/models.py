"""Planning models: one interface for a learned PCM/PAM and for the true MuJoCo simulator.

A planning dynamics has four methods (batch ``B`` = real envs, ``K`` = candidates, ``H`` =
horizon); all tensors are torch tensors:

- ``reset_history(batch_size) -> history``: real-trajectory state at an episode start (PCM: the
  encoder's initial state; ``None`` for stateless models);
- ``observe(history, obs [B, obs_dim], action [B, act_dim], next_obs [B, obs_dim]) -> history``:
  advance it with one real transition (called exactly once per real step);
- ``initial(obs [B, obs_dim], history) -> plan_state``: what every candidate starts from;
- ``rollout(plan_state, actions [B, K, H, act_dim]) -> returns [B, K]``: the
  predicted undiscounted reward sum of each candidate, rewards after a predicted termination
  masked (the terminating step's reward counts).

Plus attributes ``obs_dim``, ``act_dim``, ``action_low``, ``action_high`` (tensors ``[act_dim]``)
and ``stochastic``. Subclass :class:`PlanningDynamics` or write any object with these members.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np
import torch

from torchrl_pcm.world_model import PolicyConditionedWorldModel

__all__ = ["MujocoDynamics", "PlanningDynamics", "WorldModelDynamics", "as_dynamics"]


class PlanningDynamics:
    """Base class of the planning-model interface (module docstring); stateless defaults.

    Examples:
        >>> class Quadratic(PlanningDynamics):  # reward -(a - 0.5)^2, no state
        ...     obs_dim, act_dim = 1, 1
        ...     action_low, action_high = torch.tensor([-1.0]), torch.tensor([1.0])
        ...     def initial(self, obs, history):
        ...         return obs
        ...     def rollout(self, plan_state, actions):
        ...         return -((actions - 0.5) ** 2).sum((-1, -2))
        >>> Quadratic().rollout(None, torch.full((1, 2, 3, 1), 0.5)).tolist()
        [[-0.0, -0.0]]
    """

    obs_dim: int
    act_dim: int
    action_low: torch.Tensor
    action_high: torch.Tensor
    stochastic: bool = False

    def reset_history(self, batch_size: int):
        return None

    def observe(self, history, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor):
        return history

    def initial(self, obs: torch.Tensor, history):
        raise NotImplementedError

    def rollout(self, plan_state, actions: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class WorldModelDynamics(PlanningDynamics):
    """A learned PCM/PAM as a planning model: candidates are scored by the env's one step.

    ``rollout`` expands the start to ``[B, K]`` and scores the candidate actions with the env's
    own step (:meth:`ImaginedStep.plan_returns <torchrl_pcm.envs.ImaginedStep.plan_returns>`),
    so planning sees exactly the model OPE sees (the same clamps, non-finite guard and
    termination): the undiscounted reward sum up to and including each candidate's first done.
    ``imagine`` returns the whole trajectories through :meth:`PCMEnv.lean_rollout
    <torchrl_pcm.envs.PCMEnv.lean_rollout>`. For a PCM
    every candidate starts from the *real* trajectory's encoder state (a view, not a copy) and
    its encoder then consumes its own imagined ``(s, a)``; ``observe`` advances the real state
    with :meth:`ImaginedStep.observe <torchrl_pcm.envs.ImaginedStep.observe>`.

    An ensemble of ``M`` members tracks the real trajectory with every member's encoder
    (history ``[B, M]``), scores each candidate with every member in the same batched call and
    plans on the members' mean return minus ``pessimism`` times their standard deviation.

    Args:
        model: a world model, or a ready :class:`~torchrl_pcm.envs.PCMEnv` (its termination and
            sampling apply; its ``max_steps`` is ignored: a plan has its own horizon).
        env_id, termination, sample, seed: passed to the ``PCMEnv`` built around a model
            (``sample=True`` draws predictions: use with ``CEMController(num_particles > 1)``).
        pessimism: ensembles: the score is ``mean - pessimism * std`` over members (0: the mean).

    Examples:
        >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
        >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=3, act_dim=2, hidden_size=16,
        ...     encoder_hidden_size=8, embedding_size=4, decoder_hidden_size=16))
        >>> dyn = WorldModelDynamics(model)
        >>> state = dyn.initial(torch.zeros(1, 3), dyn.reset_history(1))
        >>> dyn.rollout(state, torch.zeros(1, 5, 4, 2)).shape
        torch.Size([1, 5])
    """

    def __init__(
        self,
        model,
        env_id: str | None = None,
        termination: str | Callable = "auto",
        sample: bool = False,
        seed: int = 0,
        pessimism: float = 0.0,
    ):
        from torchrl_pcm.envs.pcm_env import PCMEnv

        if isinstance(model, PCMEnv):
            self.env = model
        else:
            self.env = PCMEnv(model, torch.zeros(1, model.obs_dim), env_id=env_id,
                              termination=termination, max_steps=None, sample=sample, seed=seed)
        m = self.env.model
        self.model = m
        self.obs_dim, self.act_dim = m.obs_dim, m.act_dim
        self.action_low = m.action_low.detach().clone()
        self.action_high = m.action_high.detach().clone()
        self.stochastic = self.env.sample
        self.pessimism = float(pessimism)
        self.members = m.ensemble_size
        if self.members > 1 and not self.env.step_module.tracks_member:
            raise ValueError("planning with an ensemble scores every candidate with every member: use a "
                             "PCMEnv with member_sampling='trajectory' (the default)")

    def _member_rows(self, batch_size: int):
        """Ensembles: member indices ``[B, M]`` (row ``b`` once per member); ``None`` for one model."""
        if self.members == 1:
            return None
        return torch.arange(self.members, device=self.env.device).expand(batch_size, self.members)

    def _per_member(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.members == 1 else x.unsqueeze(1).expand(x.shape[0], self.members, *x.shape[1:])

    def reset_history(self, batch_size: int):
        members = self._member_rows(batch_size)
        shape = (batch_size,) if members is None else tuple(members.shape)
        return self.model.initial_state(shape, members)

    def observe(self, history, obs, action, next_obs=None):
        return self.env.step_module.observe(history, self._per_member(obs), self._per_member(action),
                                            self._member_rows(obs.shape[0]))

    def initial(self, obs, history):
        members = self._member_rows(obs.shape[0])
        return self.env.step_module.reset_state(self._per_member(obs.to(self.env.device, torch.float32)),
                                                history, member=members)

    def _start(self, plan_state, actions: torch.Tensor):
        B = plan_state.shape[0]
        if actions.dim() != 4 or actions.shape[0] != B or actions.shape[-1] != self.act_dim:
            raise ValueError(
                f"WorldModelDynamics: actions must be [B={B}, K, H, act_dim={self.act_dim}], "
                f"got {tuple(actions.shape)}"
            )
        return plan_state.unsqueeze(1).expand(B, actions.shape[1], *plan_state.shape[1:])

    def _actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Candidates ``[B, K, H, A]``, ensembles: ``[B, K, M, H, A]`` (every member scores each)."""
        if self.members == 1:
            return actions
        B, K = actions.shape[:2]
        return actions.unsqueeze(2).expand(B, K, self.members, *actions.shape[2:])

    def imagine(self, plan_state, actions: torch.Tensor):
        """The imagined trajectories ``[B, K, H]`` (ensembles: ``[B, K, M, H]``) of candidate
        actions ``[B, K, H, act_dim]``."""
        return self.env.lean_rollout(actions=self._actions(actions),
                                     tensordict=self._start(plan_state, actions),
                                     break_when_all_done=False)

    def rollout(self, plan_state, actions):
        returns = self.env.step_module.plan_returns(self._start(plan_state, actions), self._actions(actions))
        if self.members > 1:
            spread = returns.std(-1) if self.pessimism else 0.0
            returns = returns.mean(-1) - self.pessimism * spread
        return returns.float()


class MujocoDynamics(PlanningDynamics):
    """The true simulator of a gymnasium MuJoCo task as a planning model (stateless, deterministic).

    ``initial`` turns each observation back into a simulator state: ``qpos`` = zeros for the
    positions the observation excludes (HalfCheetah, Hopper, Walker2d: the x position; Swimmer:
    x and y) followed by the observed positions, ``qvel`` = the observed velocities. The tasks
    are invariant to these translations (flat floor), so for HalfCheetah this state is exact up
    to the solver's warm start; Hopper/Walker2d clip velocities to +-10 in the observation, so
    it is inexact after a velocity exceeds that. Pass ``state_fn`` for other layouts.

    ``rollout`` rolls the ``B * K`` candidates *sequentially* in one ``MjModel``/``MjData``
    (``set_state`` then ``env.unwrapped.step`` per step), so rewards and termination are the
    env's own. A candidate stops at its first termination. This is slow: about 40 us per step
    for HalfCheetah-v5 on one CPU core, i.e. ~15 s per action at the paper's settings
    (25 x 500 x 30 = 375k steps) against well under a second for a world model.

    Args:
        env_id: a gymnasium MuJoCo id, e.g. ``"HalfCheetah-v5"``.
        state_fn: ``obs (np.ndarray [obs_dim]) -> (qpos, qvel)``; default described above.
        **make_kwargs: passed to ``gymnasium.make``.

    Examples:
        >>> dyn = MujocoDynamics("HalfCheetah-v5")
        >>> state = dyn.initial(torch.zeros(1, 17), None)
        >>> dyn.rollout(state, torch.zeros(1, 2, 3, 6)).shape
        torch.Size([1, 2])
    """

    def __init__(self, env_id: str, state_fn: Callable | None = None, **make_kwargs):
        import gymnasium as gym

        self.env_id = env_id
        self.env = gym.make(env_id, **make_kwargs).unwrapped
        if not hasattr(self.env, "set_state") or not hasattr(self.env, "data"):
            raise ValueError(f"MujocoDynamics: {env_id!r} is not a gymnasium MuJoCo env (no set_state/data)")
        self.env.reset(seed=0)
        self.nq, self.nv = int(self.env.model.nq), int(self.env.model.nv)
        self.obs_dim = int(self.env.observation_space.shape[0])
        space = self.env.action_space
        self.act_dim = int(space.shape[0])
        self.action_low = torch.as_tensor(space.low, dtype=torch.float32)
        self.action_high = torch.as_tensor(space.high, dtype=torch.float32)
        self.stochastic = False
        self.steps_simulated = 0
        if state_fn is None:
            excluded = self.nq + self.nv - self.obs_dim
            if excluded not in (1, 2):
                raise ValueError(
                    f"MujocoDynamics: cannot rebuild the simulator state of {env_id!r} from its "
                    f"{self.obs_dim}-dim observation (nq={self.nq}, nv={self.nv}); pass state_fn"
                )
            nq, nv = self.nq, self.nv

            def state_fn(o):
                qpos = np.concatenate([np.zeros(excluded), o[: nq - excluded]])
                return qpos, o[nq - excluded: nq - excluded + nv]

        self.state_fn = state_fn

    def initial(self, obs, history=None):
        arr = torch.as_tensor(obs).detach().cpu().double().numpy().reshape(-1, self.obs_dim)
        return [tuple(np.asarray(x, dtype=np.float64) for x in self.state_fn(o)) for o in arr]

    def rollout(self, plan_state, actions):
        acts = torch.as_tensor(actions).detach().cpu().double().numpy()
        if acts.ndim != 4 or acts.shape[0] != len(plan_state) or acts.shape[-1] != self.act_dim:
            raise ValueError(
                f"MujocoDynamics.rollout: actions must be [B={len(plan_state)}, K, H, act_dim={self.act_dim}], "
                f"got {tuple(acts.shape)}"
            )
        B, K, H, _ = acts.shape
        env = self.env
        out = np.zeros((B, K))
        steps = 0
        for b, (qpos, qvel) in enumerate(plan_state):
            for k in range(K):
                env.set_state(qpos, qvel)
                total = 0.0
                for t in range(H):
                    _, r, terminated, _, _ = env.step(acts[b, k, t])
                    total += r
                    steps += 1
                    if terminated:
                        break
                out[b, k] = total
        self.steps_simulated += steps
        return torch.as_tensor(out, dtype=torch.float32, device=torch.as_tensor(actions).device)

    def true_returns(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """True H-step returns of plans ``[B, K, H, act_dim]`` from observations ``[B, obs_dim]``."""
        return self.rollout(self.initial(obs), actions)


def as_dynamics(model, env_id: str | None = None, sample: bool = False) -> PlanningDynamics:
    """Turn ``"true"``, a world model, a checkpoint path or a planning dynamics into a planning dynamics.

    Args:
        model: ``"true"`` (:class:`MujocoDynamics` for ``env_id``), a
            :class:`~torchrl_pcm.PolicyConditionedWorldModel`, a path to one saved with
            ``model.save``, or an object that already implements the interface.
        env_id: the task (termination rule for world models; required for ``"true"``).
        sample: passed to :class:`WorldModelDynamics`.

    Examples:
        >>> as_dynamics("true", "HalfCheetah-v5").act_dim
        6
    """
    if isinstance(model, str) and model == "true":
        if env_id is None:
            raise ValueError("as_dynamics('true') needs env_id")
        return MujocoDynamics(env_id)
    source = f"model {model}" if isinstance(model, (str, os.PathLike)) else "the model"
    if isinstance(model, (str, os.PathLike)):
        model = PolicyConditionedWorldModel.load(model)
    if isinstance(model, PolicyConditionedWorldModel):
        if env_id is not None:
            from torchrl_pcm.envs.factory import check_model_matches_env

            check_model_matches_env(model, env_id, source)
        return WorldModelDynamics(model, env_id=env_id if _has_rule(env_id) else None, sample=sample)
    if all(hasattr(model, m) for m in ("reset_history", "observe", "initial", "rollout")):
        return model
    raise TypeError(
        f"cannot plan with a {type(model).__name__}: expected 'true', a PolicyConditionedWorldModel, "
        "a checkpoint path or an object with reset_history/observe/initial/rollout"
    )


def _has_rule(env_id: str | None) -> bool:
    if env_id is None:
        return False
    from torchrl_pcm.envs.termination import supported_env_ids

    return env_id in supported_env_ids()
