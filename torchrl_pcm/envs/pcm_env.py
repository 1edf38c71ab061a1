"""A TorchRL environment that imagines trajectories with a policy-conditioned world model.

:class:`PCMEnv` is a :class:`torchrl.envs.model_based.ModelBasedEnvBase` with ``batch_size=()``:
the batch comes from the tensordict handed to :meth:`~torchrl.envs.EnvBase.reset` /
:meth:`~torchrl.envs.EnvBase.rollout`, so one env serves 1 or 10,000 parallel imagined
trajectories and works under TorchRL's planners (which expand the batch to ``[*B, K]``).

State carried from step to step (all declared in ``observation_spec``, so that ``step_mdp``
copies them from ``"next"`` to the root):

- ``"observation"`` ``[obs_dim]``;
- ``("pcm", "hidden")`` ``[encoder_layers, encoder_hidden_size]`` and ``("pcm", "embedding")``
  ``[embedding_size]``: the policy encoder's state, which summarises the imagined trajectory so
  far (absent for PAM);
- ``("pcm", "step_count")`` int64 ``[1]``: steps since the episode start (truncation at
  ``max_steps``);
- ``("pcm", "nonfinite")`` bool ``[1]``: ``True`` on the step where the model predicted a NaN/inf.
  That step keeps the last finite observation, gets reward 0 and terminates.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from torchrl_pcm.envs.termination import termination_fn
from torchrl_pcm.world_model import (
    EMBEDDING_KEY,
    HIDDEN_KEY,
    EncoderState,
    PolicyConditionedWorldModel,
)

__all__ = [
    "NONFINITE_KEY",
    "STEP_COUNT_KEY",
    "PCMEnv",
    "observations_from_env",
]

STEP_COUNT_KEY = ("pcm", "step_count")
NONFINITE_KEY = ("pcm", "nonfinite")
_TERMINATION_MODES = ("auto", "rule", "model", "none")


def _as_initial_observations(initial_observations, obs_dim: int):
    """``(tensor [E, obs_dim] or None, env_id or None)`` from a tensor or a TrajectoryDataset."""
    if initial_observations is None:
        return None, None
    env_id = None
    if hasattr(initial_observations, "initial_observations") and not isinstance(
        initial_observations, torch.Tensor
    ):
        info = getattr(initial_observations, "info", None)
        env_id = getattr(info, "env_id", None)
        initial_observations = initial_observations.initial_observations
    obs = torch.as_tensor(initial_observations, dtype=torch.float32)
    if obs.ndim != 2 or obs.shape[-1] != obs_dim or obs.shape[0] == 0:
        raise ValueError(
            f"initial_observations must have shape [E, {obs_dim}] with E >= 1 (the model's "
            f"obs_dim), got {list(obs.shape)}"
        )
    if not bool(torch.isfinite(obs).all()):
        raise ValueError("initial_observations contain NaN or inf values")
    return obs, env_id


class PCMEnv(ModelBasedEnvBase):
    """Imagined rollouts of a :class:`~torchrl_pcm.world_model.PolicyConditionedWorldModel`.

    Each step feeds ``(observation, action)`` and the encoder state to ``model.step``, which
    predicts the next observation and reward and advances the encoder with the imagined
    ``(s_t, a_t)``. The action is clamped to the model's action bounds first (as the simulator
    clamps controls). The predicted observation is clamped to the dataset's range
    ``[obs_low - m * range, obs_high + m * range]`` (``m = obs_margin``; no clamp where the range
    is unknown). A non-finite prediction sets ``("pcm", "nonfinite")``, keeps the last finite
    observation, gets reward 0 and terminates the row. ``done = terminated | truncated``;
    ``truncated`` when ``("pcm", "step_count")`` reaches ``max_steps``.

    Resetting (the env has ``batch_size=()``; the tensordict carries the batch):

    - ``env.reset(batch_size=N)``, ``env.initial_tensordict(batch_size=N)`` or
      ``env.reset(TensorDict(batch_size=[N]))`` (the last also works through a ``TransformedEnv``):
      ``N`` rows whose observations are drawn (seeded, with replacement) from
      ``initial_observations``;
    - ``env.reset(TensorDict(observation=obs, batch_size=[N]), set_state=True)``: start from
      given observations (and, if present, given ``("pcm", "hidden")`` / ``("pcm", "embedding")``
      / ``("pcm", "step_count")``, e.g. the encoder state of a real trajectory for MPC);
    - from a real env: ``observations_from_env(real_env, N)`` gives ``[N, obs_dim]`` starts to pass
      as ``initial_observations`` or ``observation``.

    ``env.rollout(T, policy, tensordict=env.reset(batch_size=N), auto_reset=False)`` runs ``N``
    trajectories. With ``break_when_any_done=False`` TorchRL resets finished rows (new starts);
    :meth:`lean_rollout` runs the same computation without ``EnvBase`` overhead, keeping finished
    rows absorbing (used by :func:`torchrl_pcm.evaluation.evaluate`).

    With a ``torchrl.collectors.Collector``, pass ``auto_register_policy_transforms=False``: the
    ``InitTracker`` it would add builds tensors from specs and breaks with ``batch_size=()``
    (or build the env with a fixed ``batch_size=[N]``; see ``examples/imagined_data_pipeline.py``).

    Args:
        model: a PCM or PAM world model (put in eval mode: dropout off).
        initial_observations: episode starts to sample from, a tensor ``[E, obs_dim]`` or a
            :class:`~torchrl_pcm.data.TrajectoryDataset` (its episodes' first observations; its
            ``info.env_id`` is used when ``env_id`` is not given). ``None``: the model's own
            ``initial_observations`` (set by :func:`~torchrl_pcm.train` from its training data);
            if it has none, every reset must provide ``"observation"`` with ``set_state=True``.
        env_id: gymnasium id for ``termination="rule"`` (e.g. ``"Hopper-v5"``); default: the
            dataset's, else the model's ``env_id``.
        termination: ``"rule"`` (``termination_fn(env_id)``), ``"model"`` (the model's learned
            head, probability > 0.5, or a Bernoulli draw when ``sample=True``), ``"none"``, a
            callable ``next_obs [..., obs_dim] -> bool [..., 1] or [...]``, or ``"auto"``
            (default: ``"rule"`` if an env id is known, else ``"model"`` if the model has a
            termination head, else ``"none"``).
        max_steps: truncate episodes after this many steps (``None``: never).
        sample: sample next observation/reward from the predicted Gaussian instead of its mean.
        seed: seeds the generators of initial-state sampling and of prediction noise.
        obs_margin: the clamp margin, as a fraction of the dataset's observation range.
        device: defaults to the model's device.
        batch_size: keep the default ``()`` (any batch, planners); a fixed ``[N]`` is only needed
            for TorchRL transforms that build tensors from specs without expanding them to the
            tensordict's batch (``InitTracker``, ``TensorDictPrimer``, i.e. recurrent policies).
        run_type_checks: TorchRL's per-step spec checks (slow).

    Examples:
        >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
        >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=11, act_dim=3,
        ...     hidden_size=32, encoder_hidden_size=16, embedding_size=8, decoder_hidden_size=32))
        >>> env = PCMEnv(model, torch.randn(5, 11), env_id="Hopper-v5", max_steps=20)
        >>> td = env.rollout(10, tensordict=env.reset(batch_size=4), auto_reset=False)
        >>> td.shape[0], td["next", "pcm", "hidden"].shape[-2:]
        (4, torch.Size([3, 16]))
    """

    _supports_set_state = True

    def __init__(
        self,
        model: PolicyConditionedWorldModel,
        initial_observations=None,
        *,
        env_id: str | None = None,
        termination: str | Callable = "auto",
        max_steps: int | None = 1000,
        sample: bool = False,
        seed: int = 0,
        obs_margin: float = 0.1,
        device=None,
        batch_size=(),
        run_type_checks: bool = False,
    ):
        if not isinstance(model, PolicyConditionedWorldModel):
            raise TypeError(
                f"model must be a PolicyConditionedWorldModel, got {type(model).__name__}"
            )
        if device is None:
            device = model.action_low.device
        super().__init__(
            model, device=device, batch_size=_as_size(batch_size), run_type_checks=run_type_checks
        )
        self.world_model.eval()
        m = self.world_model
        if initial_observations is None:  # a trained model remembers its data's episode starts
            initial_observations = m.initial_observations
        obs, ds_env_id = _as_initial_observations(initial_observations, m.obs_dim)
        self.initial_observations = None if obs is None else obs.to(self.device)
        self.env_id = next((e for e in (env_id, ds_env_id, m.env_id) if e is not None), None)
        if max_steps is not None and (isinstance(max_steps, bool) or int(max_steps) < 1):
            raise ValueError(f"max_steps must be a positive int or None, got {max_steps!r}")
        self.max_steps = None if max_steps is None else int(max_steps)
        self.sample = bool(sample)
        if not obs_margin >= 0:
            raise ValueError(f"obs_margin must be >= 0, got {obs_margin!r}")
        self.obs_margin = float(obs_margin)
        self._termination_mode, self._termination = self._resolve_termination(termination)
        self._init_generator = torch.Generator(device=self.device)
        self._noise_generator = torch.Generator(device=self.device)
        self._seed_generators(seed)
        self._make_specs()

    # ------------------------------------------------------------------ construction
    @property
    def model(self) -> PolicyConditionedWorldModel:
        """The wrapped world model (same object as ``world_model``)."""
        return self.world_model

    @property
    def termination(self) -> str:
        """The resolved termination mode: ``"rule"``, ``"model"``, ``"none"`` or ``"callable"``."""
        return self._termination_mode

    def _resolve_termination(self, termination):
        m = self.world_model
        if callable(termination):
            return "callable", termination
        if termination not in _TERMINATION_MODES:
            raise ValueError(
                f"termination must be one of {_TERMINATION_MODES} or a callable, got {termination!r}"
            )
        if termination == "auto":
            if self.env_id is not None:
                termination = "rule"
            elif m.config.learned_termination:
                termination = "model"
            else:
                termination = "none"
        if termination == "rule":
            if self.env_id is None:
                raise ValueError(
                    "termination='rule' needs env_id (e.g. env_id='Hopper-v5') or a "
                    "TrajectoryDataset with info.env_id as initial_observations"
                )
            return "rule", termination_fn(self.env_id)
        if termination == "model":
            if not m.config.learned_termination:
                raise ValueError(
                    "termination='model' but the model has no termination head "
                    "(WorldModelConfig.learned_termination=False); use 'rule', 'none' or a callable"
                )
            return "model", None
        return "none", None

    def _seed_generators(self, seed: int) -> None:
        seed = int(seed)
        self._seed = seed
        self._init_generator.manual_seed(seed)
        self._noise_generator.manual_seed(seed + 1)

    def _set_seed(self, seed: int | None) -> None:
        self._seed_generators(0 if seed is None else seed)

    def _make_specs(self) -> None:
        m = self.world_model
        dev = self.device
        pcm = {
            "step_count": Unbounded((1,), dtype=torch.int64, device=dev),
            "nonfinite": Categorical(2, (1,), dtype=torch.bool, device=dev),
        }
        if m.policy_conditioned:
            c = m.config
            pcm["hidden"] = Unbounded((c.encoder_layers, c.encoder_hidden_size), device=dev)
            pcm["embedding"] = Unbounded((c.embedding_size,), device=dev)
        b = tuple(self.batch_size)

        def batched(spec):
            return spec if not b else spec.expand(*b, *spec.shape)

        self.observation_spec = batched(Composite(
            observation=Unbounded((m.obs_dim,), device=dev),
            pcm=Composite(pcm, shape=(), device=dev),
            shape=(),
            device=dev,
        ))
        self.action_spec = batched(Bounded(
            low=m.action_low.to(dev), high=m.action_high.to(dev), shape=(m.act_dim,), device=dev
        ))
        self.reward_spec = batched(Unbounded((1,), device=dev))
        self.done_spec = batched(Composite(
            done=Categorical(2, (1,), dtype=torch.bool, device=dev),
            terminated=Categorical(2, (1,), dtype=torch.bool, device=dev),
            truncated=Categorical(2, (1,), dtype=torch.bool, device=dev),
            shape=(),
            device=dev,
        ))
        low, high = m.obs_low.to(dev), m.obs_high.to(dev)
        span = high - low
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._obs_clip_low = torch.where(torch.isfinite(span), low - self.obs_margin * span,
                                             torch.full_like(low, -math.inf))
            self._obs_clip_high = torch.where(torch.isfinite(span), high + self.obs_margin * span,
                                              torch.full_like(high, math.inf))

    # ------------------------------------------------------------------ reset
    def sample_initial_observations(self, batch_size) -> torch.Tensor:
        """Draw ``[*batch_size, obs_dim]`` starts from ``initial_observations`` (seeded, with replacement)."""
        shape = _as_size(batch_size)
        if self.initial_observations is None:
            raise RuntimeError(
                "PCMEnv has no initial_observations to sample from: pass initial_observations="
                "(tensor [E, obs_dim] or TrajectoryDataset) to PCMEnv, or reset with "
                "env.reset(TensorDict(observation=obs, batch_size=[N]), set_state=True)"
            )
        pool = self.initial_observations
        idx = torch.randint(
            pool.shape[0], (shape.numel(),), generator=self._init_generator, device=self.device
        )
        return pool[idx].reshape(*shape, pool.shape[-1])

    def initial_tensordict(self, batch_size=None, observations: torch.Tensor | None = None):
        """A reset tensordict: ``N`` sampled starts, or the given ``observations`` ``[*B, obs_dim]``.

        Equivalent to ``env.reset(batch_size=N)`` / ``env.reset(TensorDict(observation=obs),
        set_state=True)``; pass the result as ``env.rollout(..., tensordict=td, auto_reset=False)``.

        Examples:
            >>> # env = PCMEnv(model, dataset); td = env.initial_tensordict(batch_size=64)
        """
        if observations is not None:
            observations = torch.as_tensor(observations, dtype=torch.float32, device=self.device)
            td = TensorDict({"observation": observations}, batch_size=observations.shape[:-1],
                            device=self.device)
            return self.reset(td, set_state=True)
        return self.reset(batch_size=_as_size(batch_size if batch_size is not None else ()))

    def _reset(self, tensordict: TensorDictBase | None = None, set_state: bool = False,
               batch_size=None, **kwargs) -> TensorDictBase:
        m = self.world_model
        if tensordict is not None:
            shape = tensordict.batch_size
        else:
            shape = _as_size(batch_size if batch_size is not None else self.batch_size)
        given = tensordict if (set_state and tensordict is not None) else None
        obs = None if given is None else given.get("observation", None)
        if obs is None:
            obs = self.sample_initial_observations(shape)
        else:
            obs = obs.to(self.device, torch.float32)
            if obs.shape != (*shape, m.obs_dim):
                raise ValueError(
                    f"reset: 'observation' has shape {list(obs.shape)}, expected "
                    f"{[*shape, m.obs_dim]} (tensordict batch {list(shape)} + obs_dim)"
                )
            if not bool(torch.isfinite(obs).all()):
                raise ValueError("reset: 'observation' contains NaN or inf")
        out = {"observation": obs}
        if m.policy_conditioned:
            hidden = None if given is None else given.get(HIDDEN_KEY, None)
            emb = None if given is None else given.get(EMBEDDING_KEY, None)
            if hidden is None or emb is None:
                state = m.initial_state(shape)
                hidden, emb = state.hidden, state.embedding
            out["hidden"], out["embedding"] = hidden, emb
        steps = None if given is None else given.get(STEP_COUNT_KEY, None)
        if steps is None:
            steps = torch.zeros((*shape, 1), dtype=torch.int64, device=self.device)
        false = torch.zeros((*shape, 1), dtype=torch.bool, device=self.device)
        pcm = {"step_count": steps, "nonfinite": false}
        if m.policy_conditioned:
            pcm["hidden"], pcm["embedding"] = out.pop("hidden"), out.pop("embedding")
        out["pcm"] = pcm
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
        return TensorDict(out, batch_size=shape, device=self.device)

    # ------------------------------------------------------------------ step
    def transition(self, obs, action, state, step_count):
        """One imagined step on raw tensors; the computation shared by ``step`` and :meth:`lean_rollout`.

        Args:
            obs: ``[*B, obs_dim]``; action: ``[*B, act_dim]``; state: :class:`EncoderState` or
                ``None`` (PAM); step_count: int64 ``[*B, 1]``.

        Returns:
            dict with ``observation``, ``reward``, ``terminated``, ``truncated``, ``done``,
            ``nonfinite``, ``step_count`` (all ``[*B, ...]``) and ``state`` (the next encoder state).
        """
        m = self.world_model
        action = torch.maximum(torch.minimum(action, m.action_high), m.action_low)
        next_obs, reward, term_prob, next_state = m.step(
            obs, action, state, sample=self.sample, generator=self._noise_generator
        )
        # a row sum is non-finite iff some entry is NaN/inf (or it overflows): one cheap reduction
        check = next_obs.sum(-1, keepdim=True) + reward
        if next_state is not None:
            check = check + next_state.embedding.sum(-1, keepdim=True)
        finite = torch.isfinite(check)
        if not bool(finite.all()):  # rare: replace the bad rows, never propagate NaN/inf
            if next_state is not None:
                next_state = EncoderState(
                    torch.where(finite.unsqueeze(-1), next_state.hidden, state.hidden),
                    torch.where(finite, next_state.embedding, state.embedding),
                )
            next_obs = torch.where(finite, next_obs, obs)
            reward = torch.where(finite, reward, torch.zeros_like(reward))
        next_obs = torch.clamp(next_obs, self._obs_clip_low, self._obs_clip_high)
        nonfinite = ~finite
        terminated = self._terminated(next_obs, term_prob) | nonfinite
        step_count = step_count + 1
        if self.max_steps is None:
            truncated = torch.zeros_like(terminated)
        else:
            truncated = step_count >= self.max_steps
        return {
            "observation": next_obs, "reward": reward, "terminated": terminated,
            "truncated": truncated, "done": terminated | truncated, "nonfinite": nonfinite,
            "step_count": step_count, "state": next_state,
        }

    def _terminated(self, next_obs, term_prob) -> torch.Tensor:
        mode = self._termination_mode
        batch = next_obs.shape[:-1]
        if mode == "none":
            return torch.zeros((*batch, 1), dtype=torch.bool, device=next_obs.device)
        if mode == "model":
            if term_prob is None:
                raise RuntimeError("the model returned no termination probability")
            if self.sample:
                draw = torch.rand(term_prob.shape, generator=self._noise_generator,
                                  device=term_prob.device, dtype=term_prob.dtype)
                return draw < term_prob
            return term_prob > 0.5
        out = self._termination(next_obs)
        out = torch.as_tensor(out, device=next_obs.device).to(torch.bool)
        if out.shape == batch:
            out = out.unsqueeze(-1)
        if out.shape != (*batch, 1):
            raise ValueError(
                f"termination callable returned shape {list(out.shape)} for next_obs "
                f"{list(next_obs.shape)}; expected {[*batch, 1]} or {list(batch)}"
            )
        return out

    def _state_from(self, tensordict: TensorDictBase):
        if not self.world_model.policy_conditioned:
            return None
        return EncoderState(tensordict.get(HIDDEN_KEY), tensordict.get(EMBEDDING_KEY))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.batch_size
        steps = tensordict.get(STEP_COUNT_KEY, None)
        if steps is None:
            steps = torch.zeros((*shape, 1), dtype=torch.int64, device=self.device)
        res = self.transition(
            tensordict.get("observation"), tensordict.get("action"),
            self._state_from(tensordict), steps,
        )
        pcm = {"step_count": res["step_count"], "nonfinite": res["nonfinite"]}
        if res["state"] is not None:
            pcm["hidden"], pcm["embedding"] = res["state"].hidden, res["state"].embedding
        return TensorDict(
            {
                "observation": res["observation"], "reward": res["reward"], "done": res["done"],
                "terminated": res["terminated"], "truncated": res["truncated"], "pcm": pcm,
            },
            batch_size=shape, device=self.device,
        )

    # ------------------------------------------------------------------ lean path
    @torch.no_grad()
    def lean_rollout(
        self,
        policy,
        max_steps: int,
        tensordict: TensorDictBase | None = None,
        *,
        batch_size=None,
        break_when_all_done: bool = True,
        keep_hidden: bool = False,
        callback: Callable[[int], None] | None = None,
    ) -> TensorDict:
        """A whole batched rollout with a plain torch loop over the same modules (no ``EnvBase.step``).

        Each step calls ``policy`` on a small tensordict (``"observation"``, the encoder state,
        ``"is_init"`` and the policy's own recurrent keys, which it writes under ``"next"`` as
        TorchRL's recurrent modules do) and then :meth:`transition`; a plain ``TensorDictModule``
        mapping ``"observation"`` to ``"action"`` is called through its inner module (same
        result, less overhead). Runs under ``torch.no_grad()``. Rows are absorbing after
        their first ``done``: observation frozen, reward 0, done flags stay ``True``. Up to the
        first done of each row the result equals ``env.rollout(max_steps, policy,
        tensordict=start, auto_reset=False, break_when_any_done=False)``.

        Args:
            policy: a TensorDict module writing ``"action"``, or a sequence of ``P`` of them: then
                the batch must be 1-D with ``P * n`` rows and policy ``p`` drives rows
                ``[p * n, (p + 1) * n)``.
            max_steps: number of steps.
            tensordict: the start (e.g. from ``env.reset(...)``); extra keys (e.g. a recurrent
                policy's primer state) are passed to the policy at the first step. Default: a
                fresh reset of ``batch_size`` rows.
            batch_size: rows to reset when ``tensordict`` is not given.
            break_when_all_done: stop early once every row is done (the result is shorter).
            keep_hidden: also store the encoder state at every step (memory: ``B*T*layers*H``).
            callback: called with the step index after each step (progress bars).

        Returns:
            A TensorDict ``[*B, T]`` with ``observation``, ``action``, ``("pcm", "step_count")``
            and ``("next", ...)``: ``observation``, ``reward``, ``done``, ``terminated``,
            ``truncated``, ``("pcm", "nonfinite")``, ``("pcm", "step_count")``.

        Examples:
            >>> # traj = env.lean_rollout(policy, 1000, batch_size=256)
            >>> # returns = (traj["next", "reward"].squeeze(-1) * 0.995 ** torch.arange(traj.shape[-1])).sum(-1)
        """
        if tensordict is None:
            tensordict = self.reset(batch_size=_as_size(batch_size if batch_size is not None else ()))
        shape = tensordict.batch_size
        policies = list(policy) if isinstance(policy, Sequence) else [policy]
        if len(policies) > 1:
            if len(shape) != 1 or shape[0] % len(policies) != 0:
                raise ValueError(
                    f"with {len(policies)} policies the start tensordict must be 1-D with a "
                    f"multiple of {len(policies)} rows, got batch {list(shape)}"
                )
        n = shape[0] // len(policies) if len(policies) > 1 else None
        slices = [slice(p * n, (p + 1) * n) for p in range(len(policies))] if n else [None]
        dev = self.device
        obs = tensordict.get("observation").to(dev)
        state = self._state_from(tensordict)
        steps = tensordict.get(STEP_COUNT_KEY, None)
        if steps is None:
            steps = torch.zeros((*shape, 1), dtype=torch.int64, device=dev)
        env_keys = {"observation", "action", "next", "done", "terminated", "truncated",
                    "is_init", "pcm", "_reset", "_step"}
        extra = {k: v for k, v in tensordict.items() if k not in env_keys}
        carry = [{k: (v if s is None else v[s]) for k, v in extra.items()} for s in slices]
        false = torch.zeros((*shape, 1), dtype=torch.bool, device=dev)
        prev_term = tensordict.get("terminated", false)
        prev_trunc = tensordict.get("truncated", false)
        alive = ~tensordict.get("done", false)
        is_init = ~false
        names = ("obs", "act", "steps", "nobs", "rew", "done", "term", "trunc", "nonfinite",
                 "nsteps", "hid", "emb", "nhid", "nemb")
        rec = {k: [] for k in names}
        fast_calls = [_plain_observation_module(pol) for pol in policies]
        for t in range(max_steps):
            actions = []
            for p, (pol, s) in enumerate(zip(policies, slices)):
                fast = fast_calls[p]
                if fast is not None:
                    actions.append(fast(obs if s is None else obs[s]))
                    continue
                sub = {"observation": obs if s is None else obs[s],
                       "is_init": is_init if s is None else is_init[s]}
                if state is not None:
                    sub["pcm"] = {
                        "hidden": state.hidden if s is None else state.hidden[s],
                        "embedding": state.embedding if s is None else state.embedding[s],
                    }
                sub.update(carry[p])
                td = pol(TensorDict(sub, batch_size=shape if s is None else (n,), device=dev))
                actions.append(td.get("action"))
                nxt = td.get("next", None)
                if nxt is not None:  # recurrent policies write their next state under "next"
                    carry[p] = {**carry[p], **dict(nxt.items())}
            action = actions[0] if len(actions) == 1 else torch.cat(actions, 0)
            res = self.transition(obs, action, state, steps)
            if keep_hidden and state is not None:
                rec["hid"].append(state.hidden)
                rec["emb"].append(state.embedding)
                rec["nhid"].append(res["state"].hidden)
                rec["nemb"].append(res["state"].embedding)
            if bool(alive.all()):
                nobs, rew, term, trunc = (res["observation"], res["reward"], res["terminated"],
                                          res["truncated"])
                nsteps, nonfinite = res["step_count"], res["nonfinite"]
            else:  # rows already done are absorbing
                dead = ~alive
                nobs = torch.where(dead, obs, res["observation"])
                rew = torch.where(dead, torch.zeros_like(res["reward"]), res["reward"])
                term = torch.where(dead, prev_term, res["terminated"])
                trunc = torch.where(dead, prev_trunc, res["truncated"])
                nsteps = torch.where(dead, steps, res["step_count"])
                nonfinite = res["nonfinite"] & alive
            done = term | trunc
            for k, v in (("obs", obs), ("act", action), ("steps", steps), ("nobs", nobs),
                         ("rew", rew), ("done", done), ("term", term), ("trunc", trunc),
                         ("nonfinite", nonfinite), ("nsteps", nsteps)):
                rec[k].append(v)
            alive = alive & ~done
            obs, state, steps = nobs, res["state"], nsteps
            prev_term, prev_trunc = term, trunc
            is_init = false
            if callback is not None:
                callback(t)
            if break_when_all_done and not bool(alive.any()):
                break
        d = len(shape)

        def stack(k):
            return torch.stack(rec[k], d)

        out = {
            "observation": stack("obs"), "action": stack("act"),
            "pcm": {"step_count": stack("steps")},
            "next": {
                "observation": stack("nobs"), "reward": stack("rew"), "done": stack("done"),
                "terminated": stack("term"), "truncated": stack("trunc"),
                "pcm": {"nonfinite": stack("nonfinite"), "step_count": stack("nsteps")},
            },
        }
        if keep_hidden and rec["hid"]:
            out["pcm"].update(hidden=stack("hid"), embedding=stack("emb"))
            out["next"]["pcm"].update(hidden=stack("nhid"), embedding=stack("nemb"))
        return TensorDict(out, batch_size=(*shape, len(rec["obs"])), device=dev)


def _plain_observation_module(policy):
    """``policy.module`` if ``policy`` is a plain ``TensorDictModule`` mapping observation -> action.

    Calling the inner module directly skips TensorDictModule's per-call overhead (tensordict
    0.14 routes every output through ``TensorDict.from_any``, ~0.1-0.4 ms per call) and computes
    exactly the same action. Anything else (subclasses, probabilistic or recurrent policies,
    other keys) is called through its TensorDict interface.
    """
    if type(policy) is not TensorDictModule:
        return None
    if policy.method is not None or getattr(policy, "_kwargs", None) is not None:
        return None
    if list(policy.in_keys) != ["observation"] or list(policy.out_keys) != ["action"]:
        return None
    if policy.method_kwargs:
        return None
    return policy.module


def _as_size(batch_size) -> torch.Size:
    if isinstance(batch_size, int):
        return torch.Size([batch_size])
    return torch.Size(batch_size)


def observations_from_env(env, num: int, seed: int = 0) -> torch.Tensor:
    """Initial observations ``[num, obs_dim]`` from ``num`` seeded resets of a real TorchRL env.

    The recipe for PCM rollouts that start where the simulator starts (as the paper's reference
    code did) instead of at dataset episode starts: pass the result as ``initial_observations``
    or as ``"observation"`` with ``set_state=True``.

    Args:
        env: a TorchRL env with batch size ``[]`` or ``[k]`` (e.g. ``torchrl_pcm.data.make_env``).
        num: number of observations.
        seed: reset ``i`` of a batch-``[]`` env uses seed ``seed + i``.

    Examples:
        >>> # from torchrl_pcm.data import make_env
        >>> # starts = observations_from_env(make_env("Hopper-v5"), 10)
        >>> # env = PCMEnv(model, starts, env_id="Hopper-v5")
    """
    out = []
    count = 0
    i = 0
    while count < num:
        env.set_seed(int(seed) + i)
        obs = env.reset().get("observation").reshape(-1, env.observation_spec["observation"].shape[-1])
        out.append(obs.to(torch.float32))
        count += obs.shape[0]
        i += obs.shape[0]
    return torch.cat(out, 0)[:num].cpu()
