"""Fitted Q Evaluation (FQE) of TorchRL policies through d3rlpy (optional extra ``fqe``).

FQE (Le et al., 2019) fits ``Q(s, a) ~ r + gamma * Q'(s', a' ~ pi(s'))`` on the offline data for
one target policy ``pi``, then estimates its value as the mean over the data's initial states of
``Q(s0, a0)``, ``a0 ~ pi(s0)``. This module feeds our data and policies to
:class:`d3rlpy.ope.FQE` through :mod:`torchrl_pcm.baselines.d3rlpy_adapter`:

- :func:`to_d3rlpy_dataset` turns a :class:`~torchrl_pcm.data.TrajectoryDataset` into a d3rlpy
  ``ReplayBuffer``: terminated episodes end in an absorbing state (no bootstrap); truncated
  episodes (time limits) keep their real last next observation and bootstrap from it.
- :class:`PolicyAlgo` is the "algo" d3rlpy's FQE asks for next actions. It calls our TorchRL
  policy module on *raw* observations: when FQE's Q network uses an observation scaler, d3rlpy
  hands the algo scaled observations, so :class:`PolicyAlgo` undoes the scaling before calling
  the policy. Stochastic policies are sampled (the module is simply called; perturbation
  wrappers and ``ProbabilisticActor``\\ s under ``ExplorationType.RANDOM`` draw a fresh action),
  never replaced by their mean.
- :func:`fqe_evaluate` runs one FQE per target policy with a fixed budget and returns
  :class:`~torchrl_pcm.evaluation.ValueEstimate`\\ s like :func:`torchrl_pcm.evaluation.evaluate`.
- :func:`select_fqe_settings` picks FQE's settings from data alone: the candidate whose
  estimates of the behaviour policies' values come closest to those policies' returns in the data.

d3rlpy is imported inside the functions: ``import torchrl_pcm`` works without it.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from torchrl_pcm.baselines.d3rlpy_adapter import (
    PolicyAlgo,
    TransitionSampler,
    _policy_actions,
    require_d3rlpy,
    to_d3rlpy_dataset,
)
from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.evaluation.returns import behaviour_values
from torchrl_pcm.keys import DEFAULT_GAMMA
from torchrl_pcm.metrics import absolute_error
from torchrl_pcm.policies.perturbations import reset_policy_rng

__all__ = [
    "FQESettings",
    "FittedFQE",
    "PolicyAlgo",
    "TransitionSampler",
    "fit_fqe",
    "fqe_evaluate",
    "possible_values",
    "require_d3rlpy",
    "select_fqe_settings",
    "to_d3rlpy_dataset",
]


@dataclasses.dataclass
class FQESettings:
    """Budget and architecture of one FQE fit (the same for every target policy).

    Args:
        n_steps: gradient steps per target policy.
        max_time_s: optional wall-clock budget per target policy; training stops after it.
        batch_size: transitions per step.
        learning_rate: Adam learning rate.
        hidden_units: Q-network MLP sizes (d3rlpy ``VectorEncoderFactory``).
        target_update_interval: steps between hard target-network updates. With
            ``gamma = 0.995`` a value needs hundreds of backups to propagate, so keep
            ``n_steps / target_update_interval`` in the hundreds.
        n_critics: ensemble size (the estimate is the ensemble mean).
        scale_observations: standardise the Q network's inputs with the dataset mean/std
            (the policy still receives raw observations, see :class:`PolicyAlgo`).
        scale_rewards: divide rewards by ``mean|r| / (1 - gamma)`` so that Q is O(1); values
            are multiplied back.
        action_samples: actions drawn per initial state for the value (stochastic targets).
        seed: seeds the Q-network initialisation and the batch sampling.
        progress: show a tqdm bar per fit.
    """

    n_steps: int = 20_000
    max_time_s: float | None = None
    batch_size: int = 256
    learning_rate: float = 3e-4
    hidden_units: tuple[int, ...] = (256, 256)
    target_update_interval: int = 20
    n_critics: int = 1
    scale_observations: bool = True
    scale_rewards: bool = True
    action_samples: int = 10
    seed: int = 0
    progress: bool = False

    def __post_init__(self):
        for name in ("n_steps", "batch_size", "target_update_interval", "n_critics", "action_samples"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"FQESettings.{name} must be >= 1, got {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise ValueError(f"FQESettings.learning_rate must be > 0, got {self.learning_rate}")


def possible_values(dataset, gamma: float) -> tuple[float, float]:
    """The range FQE's estimates must lie in: ``[min(0, r_min), max(0, r_max)] / (1 - gamma)``.

    FQE backs up the data's own rewards (``r_min``, ``r_max``: their range), and an ended
    episode is worth 0, so any value it can legitimately converge to lies here, however good
    the policy; an estimate far outside has diverged (``(-inf, inf)`` when ``gamma >= 1``).

    Examples:
        >>> from torchrl_pcm.data import TrajectoryDataset, collect
        >>> from torchrl_pcm.policies import ZeroPolicy
        >>> data = TrajectoryDataset(collect("Hopper-v5", {"zero": ZeroPolicy(3)}, num_episodes=1,
        ...                                  max_steps=5, progress=False))
        >>> low, high = possible_values(data, gamma=0.9)
        >>> low, round(high / float(data.data["next", "reward"].max()), 6)
        (0.0, 10.0)
    """
    if gamma >= 1:
        return -math.inf, math.inf
    rewards = dataset.data.get(("next", "reward")).double()
    return min(0.0, float(rewards.min())) / (1.0 - gamma), max(0.0, float(rewards.max())) / (1.0 - gamma)


def _warn_if_diverged(name: str, value: float, bounds: tuple[float, float], settings: FQESettings) -> None:
    low, high = bounds
    slack = 0.1 * (high - low)  # a converged fit may overshoot a bound it sits at a little
    if low - slack <= value <= high + slack:
        return
    warnings.warn(
        f"FQE's estimate for {name!r} is {value:.4g}, outside [{low:.4g}, {high:.4g}], the values "
        f"the data's rewards allow at this gamma: the fit diverged (n_steps={settings.n_steps}, "
        f"learning_rate={settings.learning_rate}, target_update_interval="
        f"{settings.target_update_interval}); try more steps, a lower learning rate or a longer "
        "target update interval", RuntimeWarning, stacklevel=3)


def _reward_scale(dataset, gamma: float, enabled: bool) -> float:
    if not enabled:
        return 1.0
    mean_abs = float(dataset.data.get(("next", "reward")).abs().double().mean())
    return mean_abs / (1.0 - gamma) if mean_abs > 0 and gamma < 1 else 1.0


@dataclasses.dataclass
class FittedFQE:
    """A fitted FQE for one policy. ``value(obs)`` gives ``E_{a ~ pi(obs)} Q(obs, a)``.

    Attributes:
        fqe: the ``d3rlpy.ope.FQE`` object.
        algo: the :class:`PolicyAlgo` it evaluates.
        reward_scale: Q-values are multiplied by this to undo reward scaling.
        steps: gradient steps taken; ``losses``: mean TD loss per 1000 steps; ``time_s``.
    """

    fqe: object
    algo: PolicyAlgo
    reward_scale: float
    steps: int
    losses: list[float]
    time_s: float

    def q_value(self, observations, actions) -> np.ndarray:
        """``Q(s, a)`` in reward units for raw observations/actions ``[B, ...]`` (numpy)."""
        q = self.fqe.predict_value(np.asarray(observations, dtype=np.float32),
                                   np.asarray(actions, dtype=np.float32))
        return np.asarray(q, dtype=np.float64).reshape(-1) * self.reward_scale

    def value(self, observations, num_action_samples: int = 10) -> np.ndarray:
        """Per-observation ``mean_k Q(s, a_k)``, ``a_k ~ pi(s)`` drawn ``num_action_samples`` times."""
        s = torch.as_tensor(np.asarray(observations, dtype=np.float32))
        reps = s.repeat(int(num_action_samples), 1)
        with self.algo.impl._context():
            a = _policy_actions(self.algo.policy, reps)
        q = self.q_value(reps.numpy(), a.numpy())
        return q.reshape(int(num_action_samples), s.shape[0]).mean(0)


def fit_fqe(dataset, policy, gamma: float = DEFAULT_GAMMA, settings: FQESettings | None = None,
            buffer=None, exploration_type=None) -> FittedFQE:
    """Fit d3rlpy's FQE for one target policy on ``dataset``.

    Args:
        dataset: a :class:`~torchrl_pcm.data.TrajectoryDataset`.
        policy: the target policy (TensorDict module ``"observation"`` -> ``"action"``).
        gamma: discount.
        settings: :class:`FQESettings`.
        buffer: a ready :func:`to_d3rlpy_dataset` buffer built with this dataset's reward scale
            (saves rebuilding it for every policy); d3rlpy builds the networks from it. Batches
            come from a :class:`TransitionSampler` over the same transitions.
        exploration_type: see :class:`PolicyAlgo`.

    Returns:
        A :class:`FittedFQE`.

    Examples:
        >>> fitted = fit_fqe(dataset, policy, settings=FQESettings(n_steps=2000))  # doctest: +SKIP
        >>> fitted.value(dataset.initial_observations.numpy()).mean()  # doctest: +SKIP
    """
    d3rlpy = require_d3rlpy()
    from d3rlpy.models.encoders import VectorEncoderFactory
    from d3rlpy.preprocessing import StandardObservationScaler
    from tqdm.auto import tqdm

    s = settings or FQESettings()
    # as collect, true_value and evaluate do: the policy's own random streams start from their
    # seeds, so a fit does not depend on what the policy was used for before (another fit)
    reset_policy_rng(policy)
    scale = _reward_scale(dataset, gamma, s.scale_rewards)
    if buffer is None:
        buffer = to_d3rlpy_dataset(dataset, reward_scale=scale)
    scaler = None
    if s.scale_observations:
        obs = dataset.data.get("observation").double()
        scaler = StandardObservationScaler(mean=obs.mean(0).numpy(), std=obs.std(0).numpy())
    algo = PolicyAlgo(policy, observation_scaler=scaler, exploration_type=exploration_type)
    config = d3rlpy.ope.FQEConfig(
        learning_rate=s.learning_rate, batch_size=s.batch_size, gamma=gamma,
        n_critics=s.n_critics, target_update_interval=s.target_update_interval,
        observation_scaler=scaler,
        encoder_factory=VectorEncoderFactory(hidden_units=list(s.hidden_units)),
    )
    sampler = TransitionSampler(dataset, reward_scale=scale, seed=s.seed)
    np_state = np.random.get_state()
    losses, chunk = [], []
    start = time.perf_counter()
    try:
        with torch.random.fork_rng():
            d3rlpy.seed(s.seed)
            fqe = d3rlpy.ope.FQE(algo=algo, config=config, device=False)
            fqe.build_with_dataset(buffer)
            steps = 0
            for _ in tqdm(range(s.n_steps), disable=not s.progress, desc="FQE", unit="upd"):
                out = fqe.update(sampler.sample(s.batch_size))
                steps += 1
                chunk.append(out["loss"])
                if len(chunk) == 1000:
                    losses.append(float(np.mean(chunk)))
                    chunk = []
                if s.max_time_s is not None and time.perf_counter() - start > s.max_time_s:
                    break
    finally:
        np.random.set_state(np_state)
    if chunk:
        losses.append(float(np.mean(chunk)))
    return FittedFQE(fqe=fqe, algo=algo, reward_scale=scale, steps=steps, losses=losses,
                     time_s=time.perf_counter() - start)


def fqe_evaluate(
    dataset,
    policies: Mapping,
    gamma: float = DEFAULT_GAMMA,
    settings: FQESettings | None = None,
    initial_observations=None,
    progress: bool = True,
    exploration_type=None,
) -> dict[str, ValueEstimate]:
    """FQE value of each policy: mean over initial states of ``E_{a ~ pi} Q(s0, a)``.

    One FQE is fitted per policy with the same :class:`FQESettings` (same budget and seed).

    Args:
        dataset: a :class:`~torchrl_pcm.data.TrajectoryDataset` (the behaviour data).
        policies: ``{name: policy module}``.
        gamma: discount.
        settings: :class:`FQESettings`.
        initial_observations: starts ``[E, obs_dim]``, or ``{name: starts}`` per policy; default:
            the dataset's episode starts.
        progress: print one line per fitted policy.
        exploration_type: see :class:`PolicyAlgo`.

    Returns:
        ``{name: ValueEstimate}``; ``returns`` holds the per-start values, ``undiscounted`` is
        ``nan`` and ``lengths`` are 0 (FQE has no rollouts). A ``RuntimeWarning`` names each
        estimate that lies well outside :func:`possible_values` (a diverged fit).

    Examples:
        >>> est = fqe_evaluate(dataset, {"ppo": ppo}, settings=FQESettings(n_steps=5000))  # doctest: +SKIP
        >>> est["ppo"].value  # doctest: +SKIP
    """
    if not isinstance(policies, Mapping) or not policies:
        raise TypeError(f"policies must be a non-empty mapping name -> policy module, got {type(policies).__name__}")
    s = settings or FQESettings()
    scale = _reward_scale(dataset, gamma, s.scale_rewards)
    buffer = to_d3rlpy_dataset(dataset, reward_scale=scale)
    starts = dataset.initial_observations if initial_observations is None else initial_observations
    if isinstance(starts, Mapping) and set(starts) != set(policies):
        raise ValueError(f"initial_observations per policy must name the same policies as policies: got "
                         f"{sorted(starts)} for {sorted(policies)}")
    bounds = possible_values(dataset, gamma)
    out = {}
    for name, policy in policies.items():
        fitted = fit_fqe(dataset, policy, gamma, s, buffer=buffer, exploration_type=exploration_type)
        own = starts[name] if isinstance(starts, Mapping) else starts
        with torch.random.fork_rng():  # the actions drawn for the value, like the fit, are this policy's own:
            torch.manual_seed(s.seed)  # its estimate is the same alone, in another order or another company
            values = fitted.value(torch.as_tensor(own, dtype=torch.float32).numpy(), s.action_samples)
        n = len(values)
        out[str(name)] = ValueEstimate.from_returns(str(name), values.tolist(), [math.nan] * n, [0] * n,
                                                    gamma, seed=s.seed)
        _warn_if_diverged(str(name), out[str(name)].value, bounds, s)
        if progress:
            print(f"FQE {name}: {out[str(name)].value:.2f} ({fitted.steps} steps, {fitted.time_s:.0f} s, "
                  f"last TD loss {fitted.losses[-1] if fitted.losses else float('nan'):.4g})", flush=True)
    return out


def select_fqe_settings(
    dataset,
    behaviour: Mapping,
    candidates: Sequence[FQESettings],
    gamma: float = DEFAULT_GAMMA,
    progress: bool = True,
) -> tuple[FQESettings, list[dict]]:
    """The candidate settings whose FQE best recovers the behaviour policies' values in the data.

    A behaviour policy's value is known without any target information: the mean discounted
    return of its own episodes in ``dataset``. Each candidate fits one FQE per behaviour policy
    (on all the data, as for a target) and estimates its value from that policy's own episode
    starts; the candidate with the lowest normalised absolute error
    (:func:`~torchrl_pcm.metrics.absolute_error` over the behaviour policies) wins,
    the first one on ties. The targets' values are never looked at. A behaviour policy is
    in-distribution for its own data, so this check catches a budget or learning rate that
    propagates values badly, not every divergence on a target far from the data.

    Args:
        dataset: a :class:`~torchrl_pcm.data.TrajectoryDataset` recorded with policy names.
        behaviour: ``{name: policy module}``, at least 2, each with episodes in ``dataset``
            under that name.
        candidates: the :class:`FQESettings` to choose from (at least one).
        gamma: discount.
        progress: print one line per candidate.

    Returns:
        ``(best, scores)``: the chosen settings and, per candidate in order, a dict of its
        ``learning_rate``, ``target_update_interval``, ``n_steps``, ``absolute_error`` and
        ``values`` (``{name: estimate}``).

    Examples:
        >>> grid = [FQESettings(n_steps=2500, learning_rate=lr) for lr in (3e-4, 1e-4)]
        >>> best, scores = select_fqe_settings(dataset, behaviour, grid)  # doctest: +SKIP
        >>> best.learning_rate, [round(s["absolute_error"], 3) for s in scores]  # doctest: +SKIP
    """
    if not candidates:
        raise ValueError("candidates must list at least one FQESettings")
    if len(behaviour) < 2:
        raise ValueError(f"need at least 2 behaviour policies to score FQE settings on, got {sorted(behaviour)}")
    names = list(dataset.policy_names)
    missing = sorted(set(behaviour) - set(names))
    if missing:
        raise ValueError(f"behaviour policies {missing} have no episodes in the dataset; its policies are {names}")
    ids = dataset.episode_policy_ids
    starts = {n: dataset.initial_observations[ids == names.index(n)] for n in behaviour}
    in_data = behaviour_values(dataset, gamma)
    scores = []
    for settings in candidates:
        est = fqe_evaluate(dataset, behaviour, gamma, settings, initial_observations=starts, progress=False)
        values = {n: e.value for n, e in est.items()}
        error = absolute_error([in_data[n] for n in behaviour], [values[n] for n in behaviour])
        scores.append({"learning_rate": settings.learning_rate, "target_update_interval": settings.target_update_interval,
                       "n_steps": settings.n_steps, "absolute_error": error, "values": values})
        if progress:
            print(f"FQE lr={settings.learning_rate:g} target_update_interval={settings.target_update_interval} "
                  f"n_steps={settings.n_steps}: behaviour-value error {error:.3f}", flush=True)
    best = min(range(len(candidates)), key=lambda i: scores[i]["absolute_error"])
    return candidates[best], scores
