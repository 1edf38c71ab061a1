"""Cross-entropy-method (CEM) model predictive control as a TorchRL policy module.

The controller plans in any :class:`~torchrl_pcm.planning.models.PlanningDynamics` (a learned
PCM/PAM through :class:`~torchrl_pcm.planning.models.WorldModelDynamics`, the true simulator
through :class:`~torchrl_pcm.planning.models.MujocoDynamics`, or your own object with the same four
methods), and executes the first action of the final CEM mean (paper, App. F / Table 9).

Per call, for every real env in the batch:

1. bookkeeping of the real trajectory (see :class:`CEMController`): the real-trajectory state
   (PCM: the encoder state) advances by the *previous* real ``(s, a)`` exactly once;
2. ``optim_steps`` times: sample ``num_candidates`` action sequences ``[H, act_dim]`` from a
   truncated normal inside the action bounds around the current mean/std, score them with
   ``dynamics.rollout`` (predicted undiscounted reward sum; rewards after a predicted
   termination are masked by the dynamics), keep the ``top_k`` best and smooth:
   ``mean <- alpha * mean + (1 - alpha) * elite_mean`` and the same for the variance;
3. write ``mean[0]`` as ``"action"``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_pcm.keys import PLAN, PLAN_INIT

__all__ = ["CEMController", "cem_update", "truncated_normal"]



def truncated_normal(
    mean: torch.Tensor,
    std: torch.Tensor,
    low: torch.Tensor | float,
    high: torch.Tensor | float,
    shape: Sequence[int] | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Vectorised samples of ``N(mean, std^2)`` truncated to ``[low, high]`` (inverse-CDF method).

    ``mean``, ``std``, ``low`` and ``high`` broadcast against each other and against ``shape``
    (default: their broadcast shape), so every entry has its own mean, std and bounds. The
    arithmetic runs in float64 and, where the whole interval lies above the mean, in the
    mirrored lower tail, so far-tail intervals keep their precision. Results are clamped into
    ``[low, high]`` against rounding.

    Args:
        mean, std: parameters of the untruncated normal (``std > 0``; zeros are floored at 1e-12).
        low, high: bounds, ``low <= high`` elementwise.
        shape: output shape; ``None`` means the broadcast shape of the parameters.
        generator: optional ``torch.Generator`` for reproducible draws.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> x = truncated_normal(torch.zeros(3), torch.ones(3), torch.tensor([-1., 0., 2.]),
        ...                      torch.tensor([1., .5, 3.]), shape=(1000, 3), generator=g)
        >>> bool((x[:, 1] >= 0).all() and (x[:, 1] <= .5).all() and (x[:, 2] >= 2).all())
        True
    """
    ref = mean if isinstance(mean, torch.Tensor) else torch.as_tensor(mean)
    mean, std, low, high = (
        torch.as_tensor(v, dtype=torch.float64, device=ref.device) for v in (mean, std, low, high)
    )
    if shape is None:
        shape = torch.broadcast_shapes(mean.shape, std.shape, low.shape, high.shape)
    shape = torch.Size(shape)
    if bool((low > high).any()):
        raise ValueError("truncated_normal: low must be <= high in every entry")
    std = std.clamp_min(1e-12)
    a = (low - mean) / std
    b = (high - mean) / std
    # Mirror intervals that lie entirely above the mean: ndtr is precise in the lower tail.
    flip = a > 0
    a, b = torch.where(flip, -b, a), torch.where(flip, -a, b)
    cdf_a, cdf_b = torch.special.ndtr(a), torch.special.ndtr(b)
    u = torch.rand(shape, generator=generator, dtype=torch.float64, device=ref.device)
    p = (cdf_a + u * (cdf_b - cdf_a)).clamp(1e-300, 1.0 - 1e-16)
    z = torch.special.ndtri(p)
    z = torch.where(flip, -z, z)
    x = mean + std * z
    x = torch.maximum(torch.minimum(x, high), low)
    out_dtype = ref.dtype if ref.is_floating_point() else torch.float32
    return x.to(out_dtype)


def cem_update(
    mean: torch.Tensor, var: torch.Tensor, elites: torch.Tensor, alpha: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """One smoothed CEM update: ``alpha * old + (1 - alpha) * elite statistic`` for mean and variance.

    Args:
        mean, var: current ``[B, H, A]`` mean and variance.
        elites: ``[B, E, H, A]`` elite action sequences.
        alpha: weight of the old statistics (paper: 0.1).

    Examples:
        >>> m, v = cem_update(torch.zeros(1, 1, 1), torch.ones(1, 1, 1), torch.tensor([[[[1.]], [[3.]]]]), 0.5)
        >>> m.item(), v.item()
        (1.0, 1.0)
    """
    elite_mean = elites.mean(dim=1)
    elite_var = elites.var(dim=1, unbiased=False)
    return alpha * mean + (1.0 - alpha) * elite_mean, alpha * var + (1.0 - alpha) * elite_var


def _where(mask: torch.Tensor, new, old):
    """Row-wise select of a real-trajectory state (a tensor, a TensorDict or ``None``); mask ``[B]``."""
    if new is None or old is None:
        return new if old is None else old
    if isinstance(new, TensorDictBase):
        return new.where(mask, old)
    if isinstance(new, torch.Tensor):
        return torch.where(mask.reshape(mask.shape + (1,) * (new.dim() - 1)), new, old)
    raise TypeError(f"cannot select rows of a real-trajectory state of type {type(new).__name__}")


class CEMController(TensorDictModuleBase):
    """CEM model predictive control, usable as a TorchRL policy (reads ``"observation"``, writes ``"action"``).

    Defaults are the paper's (Table 9): horizon 30, 500 candidates, 50 elites, 25 iterations,
    ``alpha = 0.1``.

    Real-trajectory bookkeeping (what a PCM's encoder sees): the controller keeps, per real env,
    the dynamics' real-trajectory state (``dynamics.reset_history``; for a PCM the encoder state
    summarising ``tau_{0:t-1}``) and the pair ``(s_{t-1}, a_{t-1})`` it acted on last. At the next
    call it receives ``s_t`` and advances the state once with
    ``dynamics.observe(state, s_{t-1}, a_{t-1}, s_t)`` before planning; every candidate then starts
    from that state (tiled) and consumes its own imagined ``(s, a)``. The real pair is consumed
    exactly once (the paper's reference code fed it twice). It assumes the action written is the
    action executed.

    Episode starts reset that state and the warm-start plan. They are detected, per env, from:

    - an ``"is_init"`` key (add ``torchrl.envs.InitTracker()`` to the env; works with
      ``rollout(..., break_when_any_done=False)`` and collectors, which auto-reset), or
    - a ``"step_count"`` key equal to 0 (``torchrl.envs.StepCounter()``), or
    - an explicit :meth:`reset` call (do this before each ``env.rollout`` on a plain env), or
    - a change of the batch shape, or the first call.

    A ``"done"`` flag cannot signal a start: TorchRL resets finished envs before the policy runs.

    Args:
        dynamics: a :class:`~torchrl_pcm.planning.models.PlanningDynamics`.
        action_low, action_high: bounds (default: the dynamics' ``action_low``/``action_high``).
        planning_horizon, num_candidates, top_k, optim_steps: CEM settings, named as in
            ``torchrl.modules.CEMPlanner`` (horizon, candidates per iteration, elites, iterations).
        alpha: weight of the old mean/variance in the smoothed update.
        num_particles: each candidate is evaluated this many times (with sampled predictions
            when the dynamics is stochastic, e.g. ``WorldModelDynamics(model, sample=True)``) and
            its returns averaged.
        warm_start: start each call from the previous final mean shifted by one step (last step
            re-initialised to the middle of the bounds); the std always restarts at ``init_std``.
        init_std: initial std per dimension (default ``(high - low) / 2``).
        min_std: floor on the std during the iterations.
        seed: seeds the controller's own ``torch.Generator`` (candidate sampling); independent of
            the global RNG. Sampled predictions use the planning env's own seeded generator.
        write_plan: also write the final mean plan ``[*B, H, act_dim]`` under ``("pcm", "plan")``
            and the mean CEM started from (warm start or middle of the bounds) under
            ``("pcm", "plan_init")``.

    Examples:
        >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
        >>> from torchrl_pcm.planning import WorldModelDynamics
        >>> from tensordict import TensorDict
        >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=3, act_dim=2, hidden_size=16,
        ...     encoder_hidden_size=8, embedding_size=4, decoder_hidden_size=16))
        >>> ctrl = CEMController(WorldModelDynamics(model), planning_horizon=3, num_candidates=16,
        ...                      top_k=4, optim_steps=2)
        >>> ctrl(TensorDict({"observation": torch.zeros(3)}, []))["action"].shape
        torch.Size([2])
    """

    def __init__(
        self,
        dynamics,
        action_low=None,
        action_high=None,
        planning_horizon: int = 30,
        num_candidates: int = 500,
        top_k: int = 50,
        optim_steps: int = 25,
        alpha: float = 0.1,
        num_particles: int = 1,
        warm_start: bool = True,
        init_std=None,
        min_std: float = 1e-4,
        seed: int = 0,
        write_plan: bool = False,
    ):
        super().__init__()
        for name, value in (("planning_horizon", planning_horizon), ("num_candidates", num_candidates),
                            ("top_k", top_k), ("optim_steps", optim_steps),
                            ("num_particles", num_particles)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"CEMController: {name} must be a positive int, got {value!r}")
        if top_k > num_candidates:
            raise ValueError(
                f"CEMController: top_k ({top_k}) must not exceed num_candidates ({num_candidates})"
            )
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"CEMController: alpha must be in [0, 1), got {alpha}")
        self.dynamics = dynamics
        low = getattr(dynamics, "action_low", None) if action_low is None else action_low
        high = getattr(dynamics, "action_high", None) if action_high is None else action_high
        if low is None or high is None:
            raise ValueError("CEMController: pass action_low/action_high (the dynamics defines no bounds)")
        low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
        act_dim = getattr(dynamics, "act_dim", None) or max(low.numel(), high.numel())
        low, high = low.expand(act_dim).clone(), high.expand(act_dim).clone()
        if not bool((low < high).all()) or not bool(torch.isfinite(low).all() and torch.isfinite(high).all()):
            raise ValueError(
                f"CEMController: action bounds must be finite with low < high, got {low.tolist()} / {high.tolist()}"
            )
        self.act_dim = act_dim
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        std0 = (high - low) / 2 if init_std is None else torch.as_tensor(init_std, dtype=torch.float32)
        self.register_buffer("init_std", std0.expand(act_dim).clone())
        self.planning_horizon, self.num_candidates, self.top_k = planning_horizon, num_candidates, top_k
        self.optim_steps, self.alpha, self.num_particles = optim_steps, float(alpha), num_particles
        self.warm_start, self.min_std, self.seed = bool(warm_start), float(min_std), int(seed)
        self.write_plan = bool(write_plan)
        self.in_keys = ["observation"]
        self.out_keys = ["action"] + ([PLAN, PLAN_INIT] if write_plan else [])
        self._generator: torch.Generator | None = None
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self, seed: int | None = None) -> None:
        """Forget the real trajectory and the warm-start plan (call at episode starts).

        Args:
            seed: if given, also re-seed the controller's generator.
        """
        self._history = None
        self._prev_obs: torch.Tensor | None = None
        self._prev_action: torch.Tensor | None = None
        self._pending: torch.Tensor | None = None  # [B] bool: (prev_obs, prev_action) not consumed yet
        self._plan: torch.Tensor | None = None
        self._batch: int | None = None
        if seed is not None:
            self.seed = int(seed)
            self._generator = None

    def _gen(self, device) -> torch.Generator:
        if self._generator is None or self._generator.device != torch.device(device):
            self._generator = torch.Generator(device=device).manual_seed(self.seed)
        return self._generator

    @property
    def history(self):
        """The dynamics' real-trajectory state after the last :meth:`forward` (``None`` if stateless)."""
        return self._history

    def _episode_starts(self, td: TensorDictBase, batch_shape: torch.Size, B: int, device) -> torch.Tensor:
        starts = torch.zeros(B, dtype=torch.bool, device=device)
        for key, fn in (("is_init", lambda v: v.bool()), ("step_count", lambda v: v == 0)):
            value = td.get(key, None)
            if value is None:
                continue
            if value.shape[: len(batch_shape)] != batch_shape or value[..., 0].numel() != B:
                raise ValueError(
                    f"CEMController: key {key!r} has shape {tuple(value.shape)}, expected "
                    f"{tuple(batch_shape) + (1,)} to match the observation batch"
                )
            starts |= fn(value).reshape(B, -1).any(-1)
        return starts

    # ------------------------------------------------------------------ planning
    def plan(self, obs: torch.Tensor, history=None, init_mean: torch.Tensor | None = None):
        """Run CEM from observations ``[B, obs_dim]`` and real-trajectory state ``history``.

        Pure with respect to the bookkeeping (does not touch the stored state); uses and advances
        the controller's generator.

        Returns:
            ``(mean [B, H, act_dim], std [B, H, act_dim])`` after the last iteration.
        """
        B, device = obs.shape[0], obs.device
        H, K, E, P = self.planning_horizon, self.num_candidates, self.top_k, self.num_particles
        low = self.action_low.to(device)
        high = self.action_high.to(device)
        gen = self._gen(device)
        if init_mean is None:
            mean = ((low + high) / 2).expand(B, H, self.act_dim).clone()
        else:
            mean = init_mean.to(device=device, dtype=torch.float32).clone()
        var = (self.init_std.to(device) ** 2).expand(B, H, self.act_dim).clone()
        min_var = self.min_std ** 2
        plan_state = self.dynamics.initial(obs, history)
        for _ in range(self.optim_steps):
            std = var.clamp_min(min_var).sqrt()
            cand = truncated_normal(
                mean.unsqueeze(1), std.unsqueeze(1), low, high,
                shape=(B, K, H, self.act_dim), generator=gen,
            )
            if P > 1:
                returns = self.dynamics.rollout(
                    plan_state, cand.repeat_interleave(P, dim=1)
                ).reshape(B, K, P).mean(-1)
            else:
                returns = self.dynamics.rollout(plan_state, cand)
            returns = torch.as_tensor(returns, device=device).reshape(B, K)
            returns = torch.nan_to_num(returns.float(), nan=-float("inf"))
            idx = returns.topk(E, dim=1).indices
            elites = cand.gather(1, idx[:, :, None, None].expand(B, E, H, self.act_dim))
            mean, var = cem_update(mean, var, elites, self.alpha)
        return mean, var.sqrt()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        if obs is None:
            raise KeyError("CEMController expects an 'observation' entry in the input TensorDict")
        batch_shape = obs.shape[:-1]
        obs_flat = obs.reshape(-1, obs.shape[-1]).float()
        B, device = obs_flat.shape[0], obs_flat.device
        with torch.no_grad():
            if self._batch != B:
                self.reset()
                self._batch = B
                self._history = self.dynamics.reset_history(B)
                self._pending = torch.zeros(B, dtype=torch.bool, device=device)
            starts = self._episode_starts(tensordict, batch_shape, B, device)
            consume = self._pending & ~starts
            if bool(consume.any()):
                observed = self.dynamics.observe(self._history, self._prev_obs, self._prev_action, obs_flat)
                self._history = _where(consume, observed, self._history)
            if bool(starts.any()):
                self._history = _where(starts, self.dynamics.reset_history(B), self._history)
            mid = ((self.action_low + self.action_high) / 2).to(device)
            init_mean = mid.expand(B, self.planning_horizon, self.act_dim).clone()
            if self.warm_start and self._plan is not None:
                shifted = torch.cat([self._plan[:, 1:], mid.expand(B, 1, self.act_dim)], dim=1)
                init_mean = torch.where(starts[:, None, None], init_mean, shifted)
            mean, _ = self.plan(obs_flat, self._history, init_mean)
            action = mean[:, 0]
            self._plan = mean
            self._prev_obs, self._prev_action = obs_flat.clone(), action.clone()
            self._pending = torch.ones(B, dtype=torch.bool, device=device)
        tensordict.set("action", action.reshape(*batch_shape, self.act_dim).to(obs.dtype))
        if self.write_plan:
            shape = (*batch_shape, self.planning_horizon, self.act_dim)
            tensordict.set(PLAN, mean.reshape(shape))
            tensordict.set(PLAN_INIT, init_mean.reshape(shape))
        return tensordict
