"""Record a policy-training run as a multi-policy dataset, like D4RL's medium-replay sets.

D4RL's ``*-medium-replay`` datasets are the replay buffer of one training run: many policies of
rising quality, from the first random-looking ones to a medium one. :func:`collect_training_run`
builds data of that kind from a run of Augmented Random Search (ARS V2-t; Mania, Guy and Recht,
2018) over linear policies ``action = clip(M @ normalise(obs), -1, 1)``, and keeps every
rollout the run makes: each iteration rolls out ``2 * directions`` perturbed policies
``M +- noise * delta_k`` (one episode each), so every recorded episode is its own behaviour
policy.

The algorithm is :class:`~torchrl_pcm.data.ars.ARS`, with which
``scripts/train_builtin_policies.py`` trains the built-in policy ladders (a run with the same settings and seed is the run
that produced them: ``collect_training_run("Hopper-v5", iterations=300)`` records the run
whose snapshots are ``builtin:hopper_ars_010`` ... ``hopper_ars_300``).

Reset seeds: each iteration draws ``directions`` seeds from the run's generator; the ``+`` and
``-`` rollouts of direction ``k`` share seed ``k`` (ARS's antithetic pairs). They are recorded
per episode in ``DatasetInfo.extra["reset_seeds"]``.

A TorchRL SAC run made here is :func:`~torchrl_pcm.data.sac_run.collect_sac_run`; a behaviour
spec ``replay:ars,...`` or ``replay:sac,...`` names either (:func:`parse_replay_spec`,
:func:`record_training_run`). The replay buffer of a run of your own is read by
:meth:`~torchrl_pcm.data.TrajectoryDataset.from_replay_buffer` (see the data guide).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from torchrl_pcm.data.ars import ARS, training_run_settings
from torchrl_pcm.data.info import DatasetInfo
from torchrl_pcm.data.sac_run import SAC_DEFAULTS, collect_sac_run

__all__ = ["REPLAY_SPEC_PREFIX", "collect_training_run", "is_replay_spec", "parse_replay_spec", "record_training_run"]

_ITERATIONS, _RECORD_EVERY = 40, 1


def collect_training_run(
    env_id: str,
    iterations: int = _ITERATIONS,
    directions: int = 8,
    seed: int = 0,
    max_steps: int = 1000,
    record_every: int = _RECORD_EVERY,
    top: int | None = None,
    step_size: float | None = None,
    noise: float | None = None,
    alive_bonus: float | None = None,
    progress: bool = True,
) -> TensorDict:
    """Train linear policies with ARS for ``iterations`` and record the rollouts as transitions.

    The result has the layout of :func:`~torchrl_pcm.data.collect`, so
    :class:`~torchrl_pcm.data.TrajectoryDataset` accepts it. Every recorded rollout is one
    episode of its own policy: ``policy_id == episode``, named ``ars_IT_K+`` / ``ars_IT_K-``
    (iteration ``IT``, direction ``K``, sign of the perturbation). Rewards are the env's own
    (the alive bonus only shapes the training signal); actions are the executed ones (rounded
    to float32). Same arguments, same data.

    Args:
        env_id: gymnasium id, e.g. ``"Hopper-v5"``.
        iterations: ARS iterations to run (``2 * directions`` episodes each).
        directions: ARS's ``N``.
        seed: seed of the run (directions and reset seeds).
        max_steps: step limit per episode, in training as in the data (then
            ``truncated = done = True``).
        record_every: record the rollouts of every ``record_every``-th iteration (0, k, 2k, ...);
            1 keeps them all. The run itself is the same.
        top, step_size, noise, alive_bonus: ARS's ``b``, ``alpha``, ``nu`` and the subtracted
            alive bonus; ``None`` takes :func:`training_run_settings`' defaults for the task.
        progress: show a tqdm bar (one tick per iteration).

    Returns:
        TensorDict ``[N]`` with ``observation``, ``action``, ``("next", "observation")``,
        ``("next", "reward")``, ``("next", "terminated"|"truncated"|"done")``, ``episode`` and
        ``policy_id``, and a :class:`DatasetInfo` (``source="training_run"``; ``extra`` holds
        the algorithm, its settings, each policy's ``iteration`` and each episode's
        ``reset_seeds`` and ``shaped_returns``).

    Examples:
        >>> td = collect_training_run("Pendulum-v1", iterations=2, directions=2, max_steps=5, progress=False)
        >>> td.batch_size, DatasetInfo.from_tensordict(td).policy_names[:2]
        (torch.Size([40]), ['ars_000_0+', 'ars_000_0-'])
    """
    import gymnasium as gym

    if iterations < 1 or record_every < 1 or max_steps < 1:
        raise ValueError(f"iterations, record_every and max_steps must be >= 1, got {iterations}, "
                         f"{record_every} and {max_steps}")
    settings = training_run_settings(env_id, directions, top, step_size, noise, alive_bonus)
    env = gym.make(env_id)
    if any(len(space.shape or ()) != 1 for space in (env.observation_space, env.action_space)):
        raise ValueError(f"{env_id}: ARS needs flat observation and action vectors, got spaces "
                         f"{env.observation_space} and {env.action_space}")
    ars = ARS(env.observation_space.shape[0], env.action_space.shape[0], seed=seed, **settings)
    width = max(3, len(str(iterations - 1)))
    parts, names, policy_iteration, reset_seeds, shaped = [], [], [], [], []
    pbar = tqdm(total=iterations, desc=f"ARS {env_id}", unit="it", disable=not progress)
    try:
        for it in range(iterations):
            record = it % record_every == 0
            for r in ars.iterate(env, max_steps, record=record):
                if not record:
                    continue
                pid = len(names)
                names.append(f"ars_{it:0{width}d}_{r['direction']}{'+' if r['sign'] > 0 else '-'}")
                policy_iteration.append(it)
                reset_seeds.append(r["seed"])
                shaped.append(float(r["shaped_return"]))
                parts.append(_as_tensordict(r["result"].transitions, pid))
            pbar.update(1)
    finally:
        pbar.close()
        env.close()
    td = torch.cat(parts, 0)
    DatasetInfo(
        env_id=env_id,
        policy_names=names,
        episodes_per_policy=1,
        max_steps=int(max_steps),
        seed=int(seed),
        source="training_run",
        extra={"algorithm": "ARS V2-t", "iterations": int(iterations), "record_every": int(record_every),
               "settings": settings, "iteration": policy_iteration, "reset_seeds": reset_seeds,
               "shaped_returns": shaped},
    ).attach(td)
    return td


def _as_tensordict(tr: dict, pid: int) -> TensorDict:
    n = len(tr["reward"])
    term = torch.from_numpy(tr["terminated"]).unsqueeze(-1)
    trunc = torch.from_numpy(tr["truncated"]).unsqueeze(-1)
    return TensorDict(
        {
            "observation": torch.from_numpy(tr["observation"]),
            "action": torch.from_numpy(tr["action"]),
            "next": {
                "observation": torch.from_numpy(tr["next_observation"]),
                "reward": torch.from_numpy(tr["reward"]).unsqueeze(-1),
                "terminated": term,
                "truncated": trunc,
                "done": term | trunc,
            },
            "episode": torch.full((n,), pid, dtype=torch.long),
            "policy_id": torch.full((n,), pid, dtype=torch.long),
        },
        batch_size=[n],
    )


#: A behaviour spec that names a training run instead of a policy (see :func:`parse_replay_spec`).
REPLAY_SPEC_PREFIX = "replay:"
_SPEC_KEYS = {
    "ars": {"iterations": int, "directions": int, "top": int, "record_every": int, "step_size": float,
            "noise": float, "alive_bonus": float},
    "sac": {"steps": int, "random_steps": int, "hidden": int, "batch_size": int, "lr": float, "gamma": float,
            "tau": float, "frames_per_batch": int},
}


def is_replay_spec(spec: str) -> bool:
    """Whether a behaviour spec names a recorded training run (``replay:...``).

    Examples:
        >>> is_replay_spec("replay:ars,iterations=40"), is_replay_spec("builtin:hopper_ars_010")
        (True, False)
    """
    return isinstance(spec, str) and spec.startswith(REPLAY_SPEC_PREFIX)


def parse_replay_spec(spec: str, env_id: str | None = None) -> dict:
    """``replay:ALGORITHM[,KEY=VALUE...]`` -> the settings of the run (see :func:`record_training_run`).

    ``replay:ars``: keyword arguments of :func:`collect_training_run` (keys ``iterations``,
    ``directions``, ``top``, ``record_every``, ``step_size``, ``noise``, ``alive_bonus``).
    ``replay:sac``: ``{"algorithm": "sac"}`` and keyword arguments of
    :func:`~torchrl_pcm.data.sac_run.collect_sac_run` (keys ``steps``, ``random_steps``,
    ``hidden``, ``batch_size``, ``lr``, ``gamma``, ``tau``, ``frames_per_batch``). The env, the
    seed and the step limit come from where the spec is used (the benchmark's ``env_id``,
    ``data_seed`` and ``max_steps``). With ``env_id``, every key is filled in (the defaults for
    that task), so the result names the whole run.

    Examples:
        >>> parse_replay_spec("replay:ars,iterations=40,record_every=2")
        {'iterations': 40, 'record_every': 2}
        >>> parse_replay_spec("replay:ars", "Hopper-v5")["alive_bonus"]
        1.0
        >>> parse_replay_spec("replay:sac,steps=2000")
        {'algorithm': 'sac', 'steps': 2000}
    """
    if not is_replay_spec(spec):
        raise ValueError(f"a training-run spec starts with {REPLAY_SPEC_PREFIX!r}, got {spec!r}")
    algorithm, *items = spec[len(REPLAY_SPEC_PREFIX):].split(",")
    if algorithm not in _SPEC_KEYS:
        raise ValueError(f"training-run spec {spec!r}: unknown algorithm {algorithm!r}; expected one of "
                         f"{sorted(_SPEC_KEYS)} (e.g. replay:ars,iterations=40 or replay:sac,steps=100000)")
    types = _SPEC_KEYS[algorithm]
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in types:
            raise ValueError(f"training-run spec {spec!r}: expected KEY=VALUE with KEY one of "
                             f"{sorted(types)}, got {item!r}")
        try:
            out[key] = types[key](value)
        except ValueError:
            raise ValueError(f"training-run spec {spec!r}: {key} must be a "
                             f"{types[key].__name__}, got {value!r}") from None
    if algorithm == "sac":  # ARS's settings carry no algorithm key: older saved runs keep their keys
        return {"algorithm": "sac", **(SAC_DEFAULTS if env_id is not None else {}), **out}
    if env_id is not None:
        run = {"iterations": out.pop("iterations", _ITERATIONS), "record_every": out.pop("record_every", _RECORD_EVERY)}
        out = {**run, **training_run_settings(env_id, **out)}
    return out


def record_training_run(env_id: str, run: dict, seed: int = 0, max_steps: int = 1000,
                        progress: bool = True) -> TensorDict:
    """The data of the training run that :func:`parse_replay_spec` describes: an ARS run
    (:func:`collect_training_run`; ``run["algorithm"]`` absent or ``"ars"``) or a SAC run
    (:func:`~torchrl_pcm.data.sac_run.collect_sac_run`; ``"sac"``).

    Examples:
        >>> run = parse_replay_spec("replay:ars,iterations=1,directions=1", "Pendulum-v1")
        >>> record_training_run("Pendulum-v1", run, max_steps=5, progress=False).batch_size
        torch.Size([10])
    """
    run = dict(run)
    collect_run = collect_sac_run if run.pop("algorithm", "ars") == "sac" else collect_training_run
    return collect_run(env_id, **run, seed=seed, max_steps=max_steps, progress=progress)
