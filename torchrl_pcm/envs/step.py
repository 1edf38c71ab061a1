"""The one imagined step: every path that advances a learned model's state goes through it.

:class:`ImaginedStep` is what :class:`~torchrl_pcm.envs.PCMEnv` hands to TorchRL's
``ModelBasedEnvBase`` as its ``world_model``: ``PCMEnv._step`` is TorchRL's own (clone, call this
module, keep the observation/reward/done keys), OPE's batched driver
(:meth:`PCMEnv.lean_rollout <torchrl_pcm.envs.PCMEnv.lean_rollout>`) calls it once per step, and
the MPC planner scores candidates with :meth:`ImaginedStep.plan_returns`, a loop over the same
rules on plain tensors (:meth:`ImaginedStep.transition`, which :meth:`ImaginedStep.forward`
wraps). So clamping, the non-finite guard, termination, step counting and truncation exist once.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_pcm.envs.termination import termination_fn
from torchrl_pcm.keys import (
    ACTION,
    EMBEDDING,
    HIDDEN,
    IS_INIT,
    MEMBER,
    NONFINITE,
    OBSERVATION,
    STEP_COUNT,
)
from torchrl_pcm.world_model import PolicyConditionedWorldModel

__all__ = ["ImaginedStep", "MEMBER_SAMPLING", "TERMINATION_MODES"]

TERMINATION_MODES = ("auto", "rule", "model", "none")
MEMBER_SAMPLING = ("trajectory", "step", "mean")


class ImaginedStep(TensorDictModuleBase):
    """One imagined transition of a world model, as a TensorDict module (any batch dims).

    In order: clamp the action to the model's bounds (as the simulator clamps controls); predict
    with the model (mean, or a draw with ``sample=True``) and advance its encoder; a row whose
    prediction is NaN/inf keeps its last finite observation and encoder state, gets reward 0,
    ``("pcm", "nonfinite")`` and terminates; clamp the observation to the data's range widened by
    ``obs_margin`` of its span; decide termination; count the step and truncate at
    ``max_steps``. It reads the state at the root and writes the next state at the root, as
    TorchRL's ``ModelBasedEnvBase._step`` expects: ``observation``, ``reward``, ``terminated``,
    ``truncated``, ``done``, ``step_count``, ``is_init`` (``False``) and ``pcm`` (``hidden``,
    ``embedding``, ``nonfinite``). With an ensemble model each row follows the member in its
    ``("pcm", "member")`` entry for its whole length (set at reset); with
    ``member_sampling="step"`` it takes a random member's prediction each step, with ``"mean"``
    the members' mean (next observation, reward and termination probability: the ensemble's
    expectation, as PETS's "expectation" propagation). Then every member predicts every row and
    every member's encoder follows the row (state ``[*B, K, ...]``; K times the compute).

    Args:
        model: a PCM or PAM world model.
        termination: ``"rule"`` (``termination_fn(env_id)``), ``"model"`` (the model's learned
            head: probability > 0.5, or a Bernoulli draw when ``sample=True``), ``"none"``, a
            callable ``next_obs [..., obs_dim] -> bool [..., 1] or [...]``, or ``"auto"``:
            ``"rule"`` if ``env_id`` is known, else ``"model"`` if the model has a termination
            head, else ``"none"``.
        env_id: the gymnasium id whose rule ``termination="rule"`` uses.
        max_steps: truncate after this many steps since reset (``None``: never).
        sample: draw predictions (and learned terminations) instead of using the mean.
        obs_margin: the clamp margin, a fraction of the data's observation range.
        generator: the ``torch.Generator`` of the sampling noise (and of ``"step"`` member draws).
        member_sampling: ensembles: ``"trajectory"`` (a row keeps its member), ``"step"`` or
            ``"mean"``.

    Examples:
        >>> from torchrl_pcm.world_model import WorldModelConfig
        >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=3, act_dim=1,
        ...     hidden_size=16, encoder_hidden_size=8, embedding_size=4, decoder_hidden_size=16))
        >>> step = ImaginedStep(model, max_steps=2)
        >>> td = TensorDict({"observation": torch.zeros(5, 3), "action": torch.full((5, 1), 9.0),
        ...                  "pcm": model.initial_state((5,))}, batch_size=[5])
        >>> out = step(step(td.clone()).set("action", torch.zeros(5, 1)))
        >>> out["step_count"][0].item(), out["truncated"].all().item(), out["done"].all().item()
        (2, True, True)
    """

    def __init__(
        self,
        model: PolicyConditionedWorldModel,
        termination: str | Callable = "auto",
        *,
        env_id: str | None = None,
        max_steps: int | None = None,
        sample: bool = False,
        obs_margin: float = 0.1,
        generator: torch.Generator | None = None,
        member_sampling: str = "trajectory",
    ):
        super().__init__()
        if member_sampling not in MEMBER_SAMPLING:
            raise ValueError(f"member_sampling must be one of {MEMBER_SAMPLING}, got {member_sampling!r}")
        if not isinstance(model, PolicyConditionedWorldModel):
            raise TypeError(f"model must be a PolicyConditionedWorldModel, got {type(model).__name__}")
        if max_steps is not None and (isinstance(max_steps, bool) or int(max_steps) < 1):
            raise ValueError(f"max_steps must be a positive int or None, got {max_steps!r}")
        if not obs_margin >= 0:
            raise ValueError(f"obs_margin must be >= 0, got {obs_margin!r}")
        self.model = model
        self.env_id = env_id
        self.max_steps = None if max_steps is None else int(max_steps)
        self.sample = bool(sample)
        self.obs_margin = float(obs_margin)
        self.generator = generator
        # one member: both ways are the same model
        self.member_sampling = member_sampling if model.ensemble_size > 1 else "trajectory"
        self.mode, self._rule = self._resolve_termination(termination)
        self._bounds = None  # the observation clamp range, computed on first use
        state = [HIDDEN, EMBEDDING] if model.policy_conditioned else []
        state += [MEMBER] if self.tracks_member else []
        self.in_keys = [OBSERVATION, ACTION, STEP_COUNT, *state]
        self.out_keys = [OBSERVATION, "reward", "terminated", "truncated", "done", STEP_COUNT,
                         IS_INIT, NONFINITE, *state]

    @property
    def tracks_member(self) -> bool:
        """Whether rows carry ``("pcm", "member")``: ensembles whose rows keep their member."""
        return self.model.ensemble_size > 1 and self.member_sampling == "trajectory"

    @property
    def every_member(self) -> bool:
        """Whether every member predicts every row (``"step"``, ``"mean"``): the rows then carry
        every member's encoder state, ``[*B, K, ...]``."""
        return self.member_sampling in ("step", "mean")

    def _resolve_termination(self, termination):
        if callable(termination):
            return "callable", termination
        if termination not in TERMINATION_MODES:
            raise ValueError(
                f"termination must be one of {TERMINATION_MODES} or a callable, got {termination!r}"
            )
        has_head = bool(self.model.config.learned_termination)
        if termination == "auto":
            termination = "rule" if self.env_id is not None else ("model" if has_head else "none")
        if termination == "rule":
            if self.env_id is None:
                raise ValueError(
                    "termination='rule' needs env_id (e.g. env_id='Hopper-v5') or a "
                    "TrajectoryDataset with info.env_id as initial_observations"
                )
            return "rule", termination_fn(self.env_id)
        if termination == "model" and not has_head:
            raise ValueError(
                "termination='model' but the model has no termination head "
                "(WorldModelConfig.learned_termination=False); use 'rule', 'none' or a callable"
            )
        return termination, None

    def observation_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The clamp range: the data's ``[min, max]`` widened by ``obs_margin`` of its span.

        Computed once per device/dtype from the model's ``obs_low``/``obs_high`` buffers.
        """
        low, high = self.model.obs_low, self.model.obs_high
        key = (id(low), low._version, id(high), high._version)  # in-place updates bump _version
        if self._bounds is not None and self._bounds[0] == key:
            return self._bounds[1]
        span = high - low
        with warnings.catch_warnings():  # inf - inf where the range is unknown
            warnings.simplefilter("ignore")
            known = torch.isfinite(span)
            bounds = (torch.where(known, low - self.obs_margin * span, torch.full_like(low, -math.inf)),
                      torch.where(known, high + self.obs_margin * span, torch.full_like(high, math.inf)))
        self._bounds = (key, bounds)
        return bounds

    def terminated(self, next_obs: torch.Tensor, termination_prob: torch.Tensor | None) -> torch.Tensor:
        """The termination rule of this step, bool ``[*B, 1]``."""
        batch = next_obs.shape[:-1]
        if self.mode == "none":
            return torch.zeros((*batch, 1), dtype=torch.bool, device=next_obs.device)
        if self.mode == "model":
            if self.sample:
                draw = torch.rand(termination_prob.shape, generator=self.generator,
                                  device=termination_prob.device, dtype=termination_prob.dtype)
                return draw < termination_prob
            return termination_prob > 0.5
        out = torch.as_tensor(self._rule(next_obs), device=next_obs.device).to(torch.bool)
        if out.shape == batch:
            out = out.unsqueeze(-1)
        if out.shape != (*batch, 1):
            raise ValueError(
                f"termination callable returned shape {list(out.shape)} for next_obs "
                f"{list(next_obs.shape)}; expected {[*batch, 1]} or {list(batch)}"
            )
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = member = None
        if self.tracks_member:
            member = tensordict.get(MEMBER, None)
            if member is None:
                raise KeyError(
                    f"an ensemble step needs {MEMBER} (the member each row follows) in its input; "
                    "reset the PCMEnv to create it")
        if self.model.policy_conditioned:
            try:
                state = tensordict.get("pcm").select("hidden", "embedding")
            except (AttributeError, KeyError):  # no "pcm" entry, or one without the state
                raise KeyError(
                    f"a PCM step needs the encoder state {HIDDEN} and {EMBEDDING} in its input "
                    "(found keys: " + ", ".join(map(str, tensordict.keys(True, True))) + "); reset "
                    "the PCMEnv to create it, or track it on a real env with "
                    "torchrl_pcm.envs.EncoderStateTracker(model)"
                ) from None
        action, nxt, next_state = self.transition(
            tensordict.get(OBSERVATION), tensordict.get(ACTION), state, tensordict.get(STEP_COUNT, None),
            member)
        # the executed action is the clamped one (the input is a copy the caller owns)
        tensordict.set(ACTION, action)
        pcm = {"nonfinite": nxt.pop("nonfinite")}
        if next_state is not None:
            pcm.update(hidden=next_state.get("hidden"), embedding=next_state.get("embedding"))
        tensordict.update({**nxt, IS_INIT: torch.zeros_like(nxt["done"]), "pcm": pcm})
        return tensordict

    def transition(self, obs: torch.Tensor, action: torch.Tensor, state: TensorDictBase | None,
                   step_count: torch.Tensor | None, member: torch.Tensor | None = None):
        """The step's rules on tensors (what :meth:`forward` wraps; the planner calls it directly).

        Args:
            obs, action: ``[*B, obs_dim]``, ``[*B, act_dim]``.
            state: the encoder state (TensorDict with ``hidden``/``embedding``; ``None`` for PAM).
            step_count: int64 ``[*B, 1]`` steps since reset (``None``: 0).
            member: ensembles: int64 ``[*B, 1]``, the member each row follows.

        Returns:
            ``(executed action, next, next_state)`` with ``next`` a dict of ``[*B, ...]`` tensors
            ``observation``, ``reward``, ``terminated``, ``truncated``, ``done``, ``step_count``,
            ``nonfinite``.
        """
        m = self.model
        action = torch.clamp(action, m.action_low, m.action_high)
        if self.every_member:
            next_obs, reward, next_state, term_prob = self._every_member_step(obs, action, state)
        else:
            next_obs, reward, next_state, term_prob = m.predict_step(
                obs, action, state, sample=self.sample, generator=self.generator,
                member=None if member is None else member[..., 0])
        # a row sum is non-finite iff some entry is NaN/inf (or it overflows): one cheap reduction
        check = next_obs.sum(-1, keepdim=True) + reward
        if next_state is not None:
            check = check + next_state.get("embedding").flatten(obs.ndim - 1).sum(-1, keepdim=True)
        finite = torch.isfinite(check)
        if not bool(finite.all()):  # rare: keep the last finite values, never propagate NaN/inf
            next_obs = torch.where(finite, next_obs, obs)
            reward = torch.where(finite, reward, torch.zeros_like(reward))
            if next_state is not None:
                next_state = next_state.where(finite.squeeze(-1), state)
        low, high = self.observation_bounds()
        next_obs = torch.clamp(next_obs, low, high)
        terminated = self.terminated(next_obs, term_prob) | ~finite
        if step_count is None:
            step_count = torch.zeros((*obs.shape[:-1], 1), dtype=torch.int64, device=obs.device)
        step_count = step_count + 1
        truncated = (torch.zeros_like(terminated) if self.max_steps is None
                     else step_count >= self.max_steps)
        nxt = {OBSERVATION: next_obs, "reward": reward, "terminated": terminated,
               "truncated": truncated, "done": terminated | truncated, STEP_COUNT: step_count,
               "nonfinite": ~finite}
        return action, nxt, next_state

    def _every_member_step(self, obs, action, state):
        """Every member predicts every row (one batched call, members first); each row keeps a
        random member's prediction (``"step"``) or their mean (``"mean"``), and every member's
        encoder consumes the row's ``(s, a)``."""
        m, K = self.model, self.model.ensemble_size
        batch, d = obs.shape[:-1], obs.ndim - 1

        def every(x):
            return x.unsqueeze(0).expand(K, *x.shape)

        states = None if state is None else state.apply(lambda t: t.movedim(d, 0), batch_size=[K, *batch])
        nxt, reward, new_states, term = m.predict_step(every(obs), every(action), states, sample=self.sample,
                                                       generator=self.generator)
        pick = (None if self.member_sampling == "mean"
                else torch.randint(K, (1, *batch, 1), generator=self.generator, device=obs.device))

        def chosen(x):
            return x.mean(0) if pick is None else x.gather(0, pick.expand(1, *x.shape[1:]))[0]

        next_state = None if new_states is None else new_states.apply(lambda t: t.movedim(0, d), batch_size=batch)
        return chosen(nxt), chosen(reward), next_state, None if term is None else chosen(term)

    def reset_state(self, observation: torch.Tensor, state: TensorDictBase | None = None,
                    step_count: torch.Tensor | None = None, member: torch.Tensor | None = None) -> TensorDict:
        """The root entries of an episode start at ``observation`` ``[*B, obs_dim]``.

        ``state`` (the ``"pcm"`` encoder entries) and ``step_count`` default to a fresh start;
        pass them to continue a trajectory (e.g. MPC from the real trajectory's encoder state).
        Ensembles: ``member`` (int ``[*B, 1]`` or ``[*B]``) says which member each row follows;
        default: row ``i`` (in flat order) follows member ``i % K``.
        """
        batch = observation.shape[:-1]
        dev = observation.device
        false = torch.zeros((*batch, 1), dtype=torch.bool, device=dev)
        pcm = TensorDict({"nonfinite": false.clone()}, batch_size=batch, device=dev)
        K = self.model.ensemble_size
        if self.every_member:  # every member's encoder state, members after the batch
            if self.model.policy_conditioned:
                pcm.update(self.model.initial_state((K, *batch)).apply(
                    lambda t: t.movedim(0, len(batch)), batch_size=batch) if state is None
                    else state.select("hidden", "embedding"))
        elif K > 1:
            if member is None:
                member = torch.arange(batch.numel(), device=dev) % K
            member = torch.as_tensor(member, device=dev).long().reshape(*batch, 1)
            pcm.set("member", member)
        if self.model.policy_conditioned and self.member_sampling == "trajectory":
            pcm.update(self.model.initial_state(batch, None if member is None else member[..., 0])
                       if state is None else state.select("hidden", "embedding"))
        if step_count is None:
            step_count = torch.zeros((*batch, 1), dtype=torch.int64, device=dev)
        return TensorDict({
            OBSERVATION: observation, STEP_COUNT: step_count, IS_INIT: ~false, "pcm": pcm,
            "done": false, "terminated": false.clone(), "truncated": false.clone(),
        }, batch_size=batch, device=dev)

    @torch.no_grad()
    def plan_returns(self, start: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """Undiscounted returns ``[*B]`` of action sequences ``[*B, H, act_dim]`` from ``start``.

        The planner's driver: :meth:`transition` ``H`` times on tensors, rewards counted up to and
        including each row's first done. It carries only what the step returns (observation,
        encoder state, step count), so it scores exactly what ``PCMEnv`` rolls out, without
        TensorDict bookkeeping per step (the test suite checks the two agree).
        """
        obs, steps = start.get(OBSERVATION), start.get(STEP_COUNT, None)
        state = start.get("pcm").select("hidden", "embedding") if self.model.policy_conditioned else None
        member = start.get(MEMBER, None)
        alive = torch.ones(obs.shape[:-1], dtype=torch.bool, device=obs.device)
        total = torch.zeros(obs.shape[:-1], dtype=torch.float64, device=obs.device)
        for t in range(actions.shape[-2]):
            _, nxt, state = self.transition(obs, actions[..., t, :], state, steps, member)
            total = total + torch.where(alive, nxt["reward"][..., 0].double(), 0.0)
            alive = alive & ~nxt["done"][..., 0]
            obs, steps = nxt[OBSERVATION], nxt[STEP_COUNT]
        return total

    @torch.no_grad()
    def observe(self, state: TensorDictBase | None, obs: torch.Tensor, action: torch.Tensor,
                member: torch.Tensor | None = None):
        """Advance the encoder state with a *real* ``(s_t, a_t)`` (action clamped as in :meth:`forward`).

        The bookkeeping of a real trajectory (MPC on the real system); ``None`` for PAM;
        ``member`` as in the model's :meth:`~torchrl_pcm.PolicyConditionedWorldModel.advance`.
        """
        m = self.model
        action = torch.clamp(action, m.action_low, m.action_high)
        return m.advance(state, obs, action, member)
