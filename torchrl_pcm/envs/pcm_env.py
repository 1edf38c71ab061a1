"""A TorchRL environment that imagines trajectories with a policy-conditioned world model.

:class:`PCMEnv` is a :class:`torchrl.envs.model_based.ModelBasedEnvBase` with ``batch_size=()``:
the batch comes from the tensordict handed to :meth:`~torchrl.envs.EnvBase.reset` /
:meth:`~torchrl.envs.EnvBase.rollout`, so one env serves 1 or 10,000 parallel imagined
trajectories and works under TorchRL's planners (which expand the batch to ``[*B, K]``). Its
``world_model`` is the one imagined step, :class:`~torchrl_pcm.envs.ImaginedStep`, and its
``_step`` is TorchRL's own.

State carried from step to step (declared in ``observation_spec``, so ``step_mdp`` copies it
from ``"next"`` to the root, and the resettable part also in ``state_spec``, so a reset through a
``TransformedEnv`` keeps given starts):

- ``"observation"`` ``[obs_dim]``;
- ``("pcm", "hidden")`` ``[encoder_layers, encoder_hidden_size]`` and ``("pcm", "embedding")``
  ``[embedding_size]``: the policy encoder's state, which summarises the imagined trajectory so
  far (absent for PAM);
- ``"step_count"`` int64 ``[1]`` (TorchRL ``StepCounter`` semantics: steps since reset,
  truncation at ``max_steps``) and ``"is_init"`` bool ``[1]`` (``InitTracker`` semantics), so
  recurrent and time-feature policies need no transform;
- ``("pcm", "nonfinite")`` bool ``[1]``: ``True`` on the step where the model predicted a NaN/inf;
- ensembles: ``("pcm", "member")`` int64 ``[1]``: the member a row follows for its whole length
  (a reset gives row ``i`` member ``i % K`` unless the tensordict says otherwise).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from torchrl_pcm.envs.driver import _as_size, lean_rollout
from torchrl_pcm.envs.starts import as_initial_observations
from torchrl_pcm.envs.step import ImaginedStep
from torchrl_pcm.keys import EMBEDDING, HIDDEN, IS_INIT, MEMBER, OBSERVATION, STEP_COUNT
from torchrl_pcm.world_model import PolicyConditionedWorldModel

__all__ = ["PCMEnv"]




class PCMEnv(ModelBasedEnvBase):
    """Imagined rollouts of a :class:`~torchrl_pcm.world_model.PolicyConditionedWorldModel`.

    Each step is :class:`~torchrl_pcm.envs.ImaginedStep` (action clamp, prediction, encoder
    update, non-finite guard, observation clamp, termination, step count and truncation; see
    there for the rules).

    Resetting (the env has ``batch_size=()``; the tensordict carries the batch):

    - ``env.reset(batch_size=N)``, ``env.initial_tensordict(batch_size=N)`` or
      ``env.reset(TensorDict(batch_size=[N]))``: ``N`` rows whose observations are drawn (seeded,
      with replacement) from ``initial_observations``;
    - ``env.reset(TensorDict(observation=obs, batch_size=[N]), set_state=True)`` (also through a
      ``TransformedEnv``): start from the given observations and, if present, the given
      ``("pcm", "hidden")`` / ``("pcm", "embedding")`` / ``"step_count"`` (e.g. the encoder state
      of a real trajectory for MPC). An ``"observation"`` without ``set_state=True`` is refused
      rather than silently replaced by sampled starts;
    - from a real env: ``observations_from_env(real_env, N)`` gives ``[N, obs_dim]`` starts.

    ``env.rollout(T, policy, tensordict=env.reset(batch_size=N), auto_reset=False)`` runs ``N``
    trajectories. :meth:`lean_rollout` drives the same step without ``EnvBase``'s per-step
    overhead and keeps finished rows absorbing (used by :func:`torchrl_pcm.evaluate` and the MPC
    planner).

    Args:
        model: a PCM or PAM world model (put in eval mode: dropout off).
        initial_observations: episode starts to sample from, a tensor ``[E, obs_dim]`` or a
            :class:`~torchrl_pcm.data.TrajectoryDataset` (its episodes' first observations; its
            ``info.env_id`` is used when ``env_id`` is not given). ``None``: the model's own
            ``initial_observations`` (set by :func:`~torchrl_pcm.train` from its training data);
            if it has none, every reset must provide ``"observation"`` with ``set_state=True``.
        env_id: gymnasium id for ``termination="rule"`` (e.g. ``"Hopper-v5"``); default: the
            dataset's, else the model's ``env_id``.
        termination: ``"auto"``, ``"rule"``, ``"model"``, ``"none"`` or a callable (see
            :class:`~torchrl_pcm.envs.ImaginedStep`).
        max_steps: truncate episodes after this many steps (``None``: never).
        sample: sample next observation/reward from the predicted Gaussian instead of its mean.
        seed: seeds the generators of initial-state sampling and of prediction noise.
        obs_margin: the clamp margin, as a fraction of the dataset's observation range.
        member_sampling: ensembles: ``"trajectory"`` (default: a row follows one member, chosen at
            reset, for its whole length), ``"step"`` (a random member's prediction each step) or
            ``"mean"`` (the members' mean prediction each step). The last two carry every
            member's encoder state, ``("pcm", "hidden")`` ``[K, layers, H]``.
        device: defaults to the model's device.
        batch_size: keep the default ``()`` (any batch, planners); a fixed ``[N]`` is only needed
            for TorchRL transforms that build tensors from specs without expanding them to the
            tensordict's batch (``RewardSum``, a recurrent policy's ``TensorDictPrimer``).
            ``InitTracker`` and ``StepCounter`` are not needed: the env writes ``is_init`` and
            ``step_count`` itself.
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
        member_sampling: str = "trajectory",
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
        if initial_observations is None:  # a trained model remembers its data's episode starts
            initial_observations = model.initial_observations
        obs, ds_env_id = as_initial_observations(initial_observations, model.obs_dim)
        env_id = next((e for e in (env_id, ds_env_id, model.env_id) if e is not None), None)
        self._init_generator = torch.Generator(device=device)
        self._noise_generator = torch.Generator(device=device)
        step = ImaginedStep(model, termination, env_id=env_id, max_steps=max_steps, sample=sample,
                            obs_margin=obs_margin, generator=self._noise_generator,
                            member_sampling=member_sampling)
        super().__init__(
            step, device=device, batch_size=_as_size(batch_size), run_type_checks=run_type_checks
        )
        self.world_model.eval()
        self.initial_observations = None if obs is None else obs.to(self.device)
        self.env_id = env_id
        self._seed_generators(seed)
        self._make_specs()

    # ------------------------------------------------------------------ construction
    @property
    def model(self) -> PolicyConditionedWorldModel:
        """The wrapped PCM/PAM (``world_model`` is the :class:`ImaginedStep` around it)."""
        return self.world_model.model

    @property
    def step_module(self) -> ImaginedStep:
        """The one imagined step (same object as ``world_model``)."""
        return self.world_model

    @property
    def termination(self) -> str:
        """The resolved termination mode: ``"rule"``, ``"model"``, ``"none"`` or ``"callable"``."""
        return self.world_model.mode

    @property
    def max_steps(self) -> int | None:
        return self.world_model.max_steps

    @property
    def sample(self) -> bool:
        return self.world_model.sample

    def with_member_sampling(self, member_sampling: str) -> PCMEnv:
        """The same imagined env (model, starts, termination, clamp, seed) with an ensemble's
        members stepping another way, e.g. ``"trajectory"`` for the member values of a
        ``"mean"`` env.

        Examples:
            >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
            >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=3, act_dim=1, hidden_size=8,
            ...     encoder_hidden_size=4, embedding_size=2, decoder_hidden_size=8, ensemble_size=2))
            >>> env = PCMEnv(model, torch.zeros(2, 3), member_sampling="mean", max_steps=5)
            >>> each = env.with_member_sampling("trajectory")
            >>> each.step_module.tracks_member, each.max_steps, each.termination == env.termination
            (True, 5, True)
        """
        step = self.step_module
        return PCMEnv(self.model, self.initial_observations, env_id=self.env_id,
                      termination=step._rule if step.mode == "callable" else step.mode,
                      max_steps=step.max_steps, sample=step.sample, seed=self._seed,
                      obs_margin=step.obs_margin, member_sampling=member_sampling, device=self.device,
                      batch_size=self.batch_size, run_type_checks=self.run_type_checks)

    def _seed_generators(self, seed: int) -> None:
        seed = int(seed)
        self._seed = seed
        self._init_generator.manual_seed(seed)
        self._noise_generator.manual_seed(seed + 1)

    def _set_seed(self, seed: int | None) -> None:
        self._seed_generators(0 if seed is None else seed)

    def _make_specs(self) -> None:
        m = self.model
        dev = self.device
        encoder = {}
        if m.policy_conditioned:
            c = m.config
            # "step" and "mean" member sampling carry every member's encoder state
            every = (m.ensemble_size,) if self.step_module.every_member else ()
            encoder = {"hidden": Unbounded((*every, c.encoder_layers, c.encoder_hidden_size), device=dev),
                       "embedding": Unbounded((*every, c.embedding_size), device=dev)}
        if self.step_module.tracks_member:  # which member a row follows: chosen at reset, then constant
            encoder["member"] = Categorical(m.ensemble_size, (1,), dtype=torch.int64, device=dev)
        b = tuple(self.batch_size)

        def batched(spec):
            return spec if not b else spec.expand(*b, *spec.shape)

        def state(**extra):
            return Composite(
                observation=Unbounded((m.obs_dim,), device=dev),
                step_count=Unbounded((1,), dtype=torch.int64, device=dev),
                pcm=Composite({**encoder, **extra}, shape=(), device=dev),
                shape=(), device=dev,
            )

        observation = state(nonfinite=Categorical(2, (1,), dtype=torch.bool, device=dev))
        observation[IS_INIT] = Categorical(2, (1,), dtype=torch.bool, device=dev)
        self.observation_spec = batched(observation)
        # given starts must survive TransformedEnv's reset, which keeps only state_spec keys
        self.state_spec = batched(state())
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
            >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
            >>> env = PCMEnv(PolicyConditionedWorldModel(WorldModelConfig(obs_dim=2, act_dim=1)),
            ...              torch.zeros(3, 2))
            >>> env.initial_tensordict(batch_size=4)["observation"].shape
            torch.Size([4, 2])
        """
        if observations is not None:
            observations = torch.as_tensor(observations, dtype=torch.float32, device=self.device)
            td = TensorDict({"observation": observations}, batch_size=observations.shape[:-1],
                            device=self.device)
            return self.reset(td, set_state=True)
        return self.reset(batch_size=_as_size(batch_size if batch_size is not None else ()))

    def _reset(self, tensordict: TensorDictBase | None = None, set_state: bool = False,
               batch_size=None, **kwargs) -> TensorDictBase:
        m = self.model
        if tensordict is not None:
            shape = tensordict.batch_size
        else:
            shape = _as_size(batch_size if batch_size is not None else self.batch_size)
        obs = None if tensordict is None else tensordict.get(OBSERVATION, None)
        if not set_state:
            if obs is not None and "_reset" not in tensordict.keys():
                raise ValueError(
                    "reset: the tensordict holds an 'observation' but set_state is not True, so it "
                    "would be ignored; pass set_state=True to start from it, or leave it out to "
                    "sample starts from initial_observations"
                )
            return self.step_module.reset_state(self.sample_initial_observations(shape))
        if obs is None:
            raise ValueError(
                "reset(set_state=True): the tensordict has no 'observation' to start from"
            )
        obs = obs.to(self.device, torch.float32)
        if obs.shape != (*shape, m.obs_dim):
            raise ValueError(
                f"reset: 'observation' has shape {list(obs.shape)}, expected "
                f"{[*shape, m.obs_dim]} (tensordict batch {list(shape)} + obs_dim)"
            )
        if not bool(torch.isfinite(obs).all()):
            raise ValueError("reset: 'observation' contains NaN or inf")
        state = None
        if m.policy_conditioned and all(k in tensordict.keys(True) for k in (HIDDEN, EMBEDDING)):
            state = tensordict.get("pcm")
        return self.step_module.reset_state(obs, state, tensordict.get(STEP_COUNT, None),
                                            tensordict.get(MEMBER, None))

    # ------------------------------------------------------------------ lean path
    @torch.no_grad()
    def lean_rollout(
        self,
        policy=None,
        max_steps: int | None = None,
        tensordict: TensorDictBase | None = None,
        *,
        actions: torch.Tensor | None = None,
        batch_size=None,
        break_when_all_done: bool = True,
        keep_hidden: bool = False,
        compact: bool | None = None,
        callback: Callable[[int], None] | None = None,
    ) -> TensorDict:
        """A whole batched rollout that calls the env's one step in a plain loop (no ``EnvBase.step``).

        Rows are absorbing after their first ``done``: observation frozen, reward 0, done flags
        stay ``True``. Up to each row's first done the result equals ``env.rollout(max_steps,
        policy, tensordict=start, auto_reset=False, break_when_any_done=False)`` (the test suite
        checks this). Runs under ``torch.no_grad()``.

        Args:
            policy: a TensorDict module writing ``"action"`` (it sees ``"observation"``,
                ``"step_count"``, ``"is_init"``, the encoder state and its own recurrent keys,
                which it writes under ``"next"`` as TorchRL's recurrent modules do), or a
                sequence of ``P`` of them: then the batch must be 1-D with ``P * n`` rows and
                policy ``p`` drives rows ``[p * n, (p + 1) * n)``.
            max_steps: number of steps (default: the length of ``actions``).
            tensordict: the start (e.g. from ``env.reset(...)``); extra keys (e.g. a recurrent
                policy's primer state) are passed to the policy at the first step. Default: a
                fresh reset of ``batch_size`` rows.
            actions: instead of a policy, an action sequence ``[*B, T, act_dim]`` (planning).
            batch_size: rows to reset when ``tensordict`` is not given.
            break_when_all_done: stop early once every row is done (the result is shorter).
            keep_hidden: also keep the encoder state of every step (memory: ``B*T*layers*H``).
            compact: step only the rows still alive (a 1-D batch; the policy still sees every
                row, so its actions and noise are unchanged). Default: on for mean predictions,
                off with ``sample=True`` (compaction would change which noise a row draws).
                Results equal the uncompacted ones up to float rounding (a batched matmul's
                result depends slightly on the batch's size).
            callback: called with the step index after each step (progress bars).

        Returns:
            A TensorDict ``[*B, T]`` laid out as ``env.rollout``'s.

        Examples:
            >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
            >>> from torchrl_pcm.evaluation.returns import discounted_return
            >>> env = PCMEnv(PolicyConditionedWorldModel(WorldModelConfig(obs_dim=2, act_dim=1)),
            ...              torch.zeros(3, 2), max_steps=50)
            >>> traj = env.lean_rollout(actions=torch.zeros(8, 50, 1), batch_size=8)
            >>> value, _, lengths = discounted_return(traj["next", "reward"][..., 0], 0.995,
            ...                                       traj["next", "done"][..., 0])
            >>> value.shape, lengths.tolist() == [50] * 8
            (torch.Size([8]), True)
        """
        return lean_rollout(self, policy, max_steps, tensordict, actions=actions,
                            batch_size=batch_size, break_when_all_done=break_when_all_done,
                            keep_hidden=keep_hidden, compact=compact, callback=callback)
