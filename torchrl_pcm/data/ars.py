"""Augmented Random Search (ARS V2-t; Mania, Guy and Recht, 2018) over linear policies.

``action = clip(M @ normalise(obs), -1, 1)``, with running observation statistics. :class:`ARS`
is the one implementation of the algorithm: ``scripts/train_builtin_policies.py`` trains the
built-in policy ladders with it, and :func:`~torchrl_pcm.data.replay_run.collect_training_run`
records every rollout of a run as a multi-policy dataset.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

__all__ = ["ARS", "EpisodeResult", "linear_episode", "linear_normaliser", "training_run_settings"]

#: observation normalisation of the ``mlp-policy/1`` format the snapshots are saved in
OBS_EPS = 1e-8
OBS_CLIP = 1000.0

# Per task family (gymnasium id without the version): the settings that trained the built-in
# ladders (Hopper, HalfCheetah). The alive bonus subtracted from each training reward is ARS's
# trick for tasks that pay for staying alive (the paper does it for Hopper, Walker2d, Ant and
# Humanoid); the recorded rewards are always the env's own.
_ENV_DEFAULTS = {
    "Hopper": {"step_size": 0.01, "noise": 0.025, "alive_bonus": 1.0},
    "HalfCheetah": {"step_size": 0.02, "noise": 0.03, "alive_bonus": 0.0},
    "Walker2d": {"alive_bonus": 1.0},
    "Ant": {"alive_bonus": 1.0},
    "Humanoid": {"alive_bonus": 5.0},
}
_GENERIC = {"step_size": 0.01, "noise": 0.025, "alive_bonus": 0.0}


class _RunningStat:
    """Running mean / variance of observations (parallel Welford update, float64)."""

    def __init__(self, dim: int):
        self.n = 0
        self.mean = np.zeros(dim)
        self.m2 = np.zeros(dim)

    def update(self, batch: np.ndarray) -> None:
        if len(batch) == 0:
            return
        n_b = len(batch)
        mean_b = batch.mean(0)
        m2_b = ((batch - mean_b) ** 2).sum(0)
        n = self.n + n_b
        delta = mean_b - self.mean
        self.mean = self.mean + delta * n_b / n
        self.m2 = self.m2 + m2_b + delta**2 * self.n * n_b / n
        self.n = n

    @property
    def var(self) -> np.ndarray:
        if self.n < 2:
            return np.ones_like(self.mean)
        return self.m2 / self.n


def linear_normaliser(mean: np.ndarray, var: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """The ``mlp-policy/1`` observation normalisation, with float32 statistics.

    Examples:
        >>> norm = linear_normaliser(np.zeros(2), np.ones(2))
        >>> norm(np.array([1.0, -2.0])).tolist()
        [1.0, -2.0]
    """
    mean = mean.astype(np.float32)
    scale = (1.0 / np.sqrt(var.astype(np.float32) + np.float32(OBS_EPS))).astype(np.float32)

    def f(x):
        return np.clip((x.astype(np.float32) - mean) * scale, -OBS_CLIP, OBS_CLIP)

    return f


@dataclasses.dataclass
class EpisodeResult:
    """One episode of a linear policy (:func:`linear_episode`).

    Attributes:
        shaped_return: the sum of ``reward - alive_bonus`` (what ARS maximises).
        total_return: the undiscounted sum of the env's rewards.
        discounted_return: ``sum_t gamma^t r_t``.
        length: steps taken.
        transitions: with ``record=True``, numpy arrays ``observation``, ``action``,
            ``next_observation`` (float32), ``reward`` (float32), ``terminated`` and
            ``truncated`` (bool; ``truncated`` also where ``max_steps`` cut the episode).
    """

    shaped_return: float
    total_return: float
    discounted_return: float
    length: int
    transitions: dict | None = None


def linear_episode(env, weight: np.ndarray, norm, seed: int, max_steps: int, alive_bonus: float = 0.0,
                   gamma: float = 0.995, visited: list | None = None, record: bool = False) -> EpisodeResult:
    """Run one episode of ``action = clip(weight @ norm(obs), -1, 1)`` in a gymnasium env.

    Args:
        env: a gymnasium env (``gymnasium.make(env_id)``); reset with ``seed``.
        weight: ``[act_dim, obs_dim]``.
        norm: the observation normalisation (:func:`linear_normaliser`).
        seed: reset seed.
        max_steps: step limit (the env's own time limit also ends the episode).
        alive_bonus: subtracted from each reward in ``shaped_return`` only.
        gamma: discount of ``discounted_return``.
        visited: if given, every observation an action was taken at is appended to it.
        record: keep the transitions (the executed actions, rounded to float32).

    Examples:
        >>> import gymnasium as gym
        >>> env = gym.make("Pendulum-v1")
        >>> ep = linear_episode(env, np.zeros((1, 3)), linear_normaliser(np.zeros(3), np.ones(3)),
        ...                     seed=0, max_steps=5, record=True)
        >>> ep.length, ep.transitions["truncated"].tolist()
        (5, [False, False, False, False, True])
    """
    obs, _ = env.reset(seed=int(seed))
    total = shaped = disc = 0.0
    g = 1.0
    steps = 0
    rec = {k: [] for k in ("observation", "action", "next_observation", "reward", "terminated", "truncated")}
    for _ in range(max_steps):
        if visited is not None:
            visited.append(obs)
        action = np.clip(weight @ norm(obs), -1.0, 1.0)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        total += reward
        shaped += reward - alive_bonus
        disc += g * reward
        g *= gamma
        steps += 1
        if record:
            rec["observation"].append(obs)
            rec["action"].append(action)
            rec["next_observation"].append(next_obs)
            rec["reward"].append(reward)
            rec["terminated"].append(bool(terminated))
            rec["truncated"].append(bool(truncated) or steps == max_steps)
        obs = next_obs
        if terminated or truncated:
            break
    transitions = None
    if record:
        transitions = {k: np.asarray(v, dtype=bool if k in ("terminated", "truncated") else np.float32)
                       for k, v in rec.items()}
        transitions["truncated"] &= ~transitions["terminated"]
    return EpisodeResult(shaped, total, disc, steps, transitions)


class ARS:
    """Augmented Random Search (ARS V2-t) over linear policies, with running observation statistics.

    Each :meth:`iterate` draws ``directions`` Gaussian directions ``delta_k`` and one reset seed
    per direction, rolls out ``M + noise * delta_k`` and ``M - noise * delta_k`` (one episode
    each, the pair on the same seed), moves ``M`` along the ``top`` best directions by
    ``step_size / (top * sigma_R)``, and adds every visited observation to the normalisation
    statistics. Single-threaded numpy; everything follows from ``seed``.

    Args:
        obs_dim, act_dim: the task's sizes.
        directions: ``N``, directions per iteration.
        top: ``b``, best directions used per update (``<= directions``).
        step_size: ``alpha``.
        noise: ``nu``, the exploration noise.
        alive_bonus: subtracted from each training reward (0 disables).
        seed: seed of the run's generator (directions and reset seeds).

    Attributes:
        weight: the current policy ``M`` ``[act_dim, obs_dim]`` (float64).
        obs_mean, obs_var: the normalisation statistics the next iteration's rollouts use.
        iteration, episodes, env_steps: counts so far.

    Examples:
        >>> import gymnasium as gym
        >>> env = gym.make("Pendulum-v1")
        >>> ars = ARS(obs_dim=3, act_dim=1, directions=2, top=1, seed=0)
        >>> rollouts = ars.iterate(env, max_steps=5)
        >>> ars.iteration, ars.episodes, [(r["direction"], r["sign"]) for r in rollouts]
        (1, 4, [(0, 1), (0, -1), (1, 1), (1, -1)])
    """

    def __init__(self, obs_dim: int, act_dim: int, directions: int = 8, top: int = 4, step_size: float = 0.01,
                 noise: float = 0.025, alive_bonus: float = 0.0, seed: int = 0):
        if directions < 1 or not 1 <= top <= directions:
            raise ValueError(f"need directions >= 1 and 1 <= top <= directions, got directions={directions}, "
                             f"top={top}")
        self.directions, self.top = int(directions), int(top)
        self.step_size, self.noise, self.alive_bonus = float(step_size), float(noise), float(alive_bonus)
        self.weight = np.zeros((act_dim, obs_dim))
        self._stat = _RunningStat(obs_dim)
        self._rng = np.random.default_rng(seed)
        self.iteration = self.episodes = self.env_steps = 0

    @property
    def obs_mean(self) -> np.ndarray:
        return self._stat.mean

    @property
    def obs_var(self) -> np.ndarray:
        return self._stat.var

    def iterate(self, env, max_steps: int, record: bool = False) -> list[dict]:
        """One ARS iteration in ``env``; returns one dict per rollout, in order.

        Each dict holds ``direction``, ``sign`` (+1/-1), ``seed`` (the reset seed), ``weight``
        (the rolled-out ``M +- noise * delta``), ``shaped_return`` and ``result`` (the
        :class:`EpisodeResult`, with its transitions when ``record``).
        """
        act_dim, obs_dim = self.weight.shape
        norm = linear_normaliser(self._stat.mean, self._stat.var)
        deltas = self._rng.standard_normal((self.directions, act_dim, obs_dim))
        seeds = self._rng.integers(0, 2**31 - 1, size=self.directions)
        visited: list[np.ndarray] = []
        r_plus = np.empty(self.directions)
        r_minus = np.empty(self.directions)
        rollouts = []
        for k in range(self.directions):
            for sign, store in ((1.0, r_plus), (-1.0, r_minus)):
                weight = self.weight + sign * self.noise * deltas[k]
                result = linear_episode(env, weight, norm, seeds[k], max_steps, self.alive_bonus,
                                        visited=visited, record=record)
                store[k] = result.shaped_return
                self.env_steps += result.length
                self.episodes += 1
                rollouts.append({"direction": k, "sign": int(sign), "seed": int(seeds[k]), "weight": weight,
                                 "shaped_return": result.shaped_return, "result": result})
        best = np.argsort(-np.maximum(r_plus, r_minus))[: self.top]
        sigma_r = np.concatenate([r_plus[best], r_minus[best]]).std()
        step = np.tensordot(r_plus[best] - r_minus[best], deltas[best], axes=1)
        self.weight = self.weight + self.step_size / (self.top * max(sigma_r, 1e-8)) * step
        self._stat.update(np.asarray(visited))
        self.iteration += 1
        return rollouts


def training_run_settings(env_id: str, directions: int = 8, top: int | None = None, step_size: float | None = None,
                          noise: float | None = None, alive_bonus: float | None = None) -> dict:
    """The ARS settings of a run on ``env_id``: the given ones, the task's defaults for the rest.

    Defaults: ``top = directions // 2``; ``step_size``, ``noise`` and ``alive_bonus`` as the
    built-in ladders were trained (Hopper: 0.01, 0.025, 1; HalfCheetah: 0.02, 0.03, 0), else
    0.01, 0.025 and the task's alive bonus (Walker2d and Ant 1, Humanoid 5, others 0).

    Examples:
        >>> training_run_settings("HalfCheetah-v5")
        {'directions': 8, 'top': 4, 'step_size': 0.02, 'noise': 0.03, 'alive_bonus': 0.0}
    """
    family = env_id.split("/")[-1].rsplit("-v", 1)[0]
    defaults = {**_GENERIC, **_ENV_DEFAULTS.get(family, {})}
    given = {"step_size": step_size, "noise": noise, "alive_bonus": alive_bonus}
    out = {"directions": int(directions), "top": int(top) if top is not None else max(1, int(directions) // 2)}
    out.update({k: float(defaults[k] if v is None else v) for k, v in given.items()})
    return out
