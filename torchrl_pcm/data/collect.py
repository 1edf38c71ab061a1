"""Collect transitions and Monte-Carlo ground-truth values from a real gymnasium env via TorchRL.

Episodes run batched in one vectorised TorchRL env (a gymnasium ``SyncVectorEnv`` with
auto-reset disabled, wrapped by :class:`torchrl.envs.GymWrapper`). A slot whose episode ends is
reset at once, with that next episode's own seed, so every episode is exactly the one a plain
``gymnasium.make(env_id)`` gives after ``reset(seed=s)``: no auto-reset garbage, no transition
after an episode's end.

Reset seeds (documented so that independent checks can reproduce them):

* :func:`collect`: the episode with global index ``k`` (``k = policy_id * episodes_per_policy + j``)
  is reset with ``seed + k``.
* :func:`true_value`: episode ``i`` is reset with ``seed + TRUE_VALUE_SEED_OFFSET + i``, disjoint
  from what :func:`collect` uses with the same ``seed`` (for fewer than a million episodes).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.keys import STEP_COUNT

__all__ = [
    "DatasetInfo",
    "INFO_KEY",
    "TRUE_VALUE_SEED_OFFSET",
    "collect",
    "collect_seeds",
    "make_env",
    "true_value",
    "true_value_seeds",
]

#: Offset added to the reset seeds of :func:`true_value`, so they never meet :func:`collect`'s.
TRUE_VALUE_SEED_OFFSET = 1_000_000

#: Where :func:`collect` stores its :class:`DatasetInfo` (a JSON string, non-tensor data).
INFO_KEY = ("pcm", "info")

_DEFAULT_MAX_ENVS = 32


@dataclasses.dataclass
class DatasetInfo:
    """Metadata that travels with a dataset (kept through save/load).

    Attributes:
        env_id: the gymnasium id the data came from, if known.
        policy_names: name of each ``policy_id`` (index ``i`` names ``policy_id == i``).
        episodes_per_policy: episodes collected per policy, if collected by :func:`collect`.
        max_steps: the step limit used when collecting, if known.
        seed: the base seed of the collection, if known.
        source: where the data came from (``"collect"``, ``"tensordict"``, ``"replay_buffer"``,
            ``"d4rl"``, ``"minari"``).
        extra: free-form JSON-serialisable details.

    Examples:
        >>> info = DatasetInfo(env_id="Hopper-v5", policy_names=["ppo"])
        >>> DatasetInfo.from_json(info.to_json()) == info
        True
    """

    env_id: str | None = None
    policy_names: list[str] = dataclasses.field(default_factory=list)
    episodes_per_policy: int | None = None
    max_steps: int | None = None
    seed: int | None = None
    source: str = "tensordict"
    extra: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> DatasetInfo:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown DatasetInfo fields {sorted(unknown)}; expected a subset of {sorted(known)}")
        return cls(**dict(d))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, s: str) -> DatasetInfo:
        return cls.from_dict(json.loads(s))

    def attach(self, td: TensorDictBase) -> TensorDictBase:
        """Store this info inside ``td`` (as non-tensor data under ``("pcm", "info")``)."""
        td.set_non_tensor(INFO_KEY, self.to_json())
        return td

    @classmethod
    def from_tensordict(cls, td: TensorDictBase) -> DatasetInfo | None:
        """The info attached by :meth:`attach`, or ``None`` when there is none."""
        if INFO_KEY not in td.keys(include_nested=True):
            return None
        return cls.from_json(td.get_non_tensor(INFO_KEY))


def env_action_bounds(env_id: str) -> tuple[list[float], list[float]]:
    """``(low, high)`` of a gymnasium env's 1-D Box action space, as lists of floats.

    Examples:
        >>> low, high = env_action_bounds("Hopper-v5")
        >>> low, high
        ([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0])
    """
    import gymnasium as gym

    try:
        env = gym.make(env_id)
    except Exception as err:  # noqa: BLE001 - name the env in the message
        raise ValueError(f"cannot make env {env_id!r} to find its action bounds: {err}") from err
    try:
        space = env.action_space
    finally:
        env.close()
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"env {env_id!r}: expected a 1-D Box action space, got {space}")
    return [float(x) for x in space.low], [float(x) for x in space.high]


def collect_seeds(seed: int, num_episodes: int) -> list[int]:
    """Reset seeds :func:`collect` uses for global episode indices ``0 .. num_episodes - 1``."""
    return [int(seed) + k for k in range(num_episodes)]


def true_value_seeds(seed: int, episodes: int) -> list[int]:
    """Reset seeds :func:`true_value` uses for its ``episodes`` episodes."""
    return [int(seed) + TRUE_VALUE_SEED_OFFSET + i for i in range(episodes)]


def _float32_obs(env):
    """Cast a gymnasium env's Box observations to float32 at the gymnasium boundary.

    Cheaper than a TorchRL ``DoubleToFloat`` transform on the batched env (one transform call
    less per step) and the same float32 values.
    """
    import gymnasium as gym
    import numpy as np

    space = env.observation_space
    if not isinstance(space, gym.spaces.Box) or space.dtype == np.float32:
        return env
    low = space.low.astype(np.float32)
    high = space.high.astype(np.float32)
    return gym.wrappers.TransformObservation(
        env, lambda o: np.asarray(o, dtype=np.float32), gym.spaces.Box(low, high, space.shape, np.float32)
    )


def _vector_env(env_id: str, num_envs: int, device):
    """Batched TorchRL env over a ``SyncVectorEnv`` with auto-reset disabled, float32 obs."""
    import gymnasium as gym
    from torchrl.envs import GymWrapper

    venv = gym.vector.SyncVectorEnv(
        [lambda: _float32_obs(gym.make(env_id)) for _ in range(num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
    )
    return GymWrapper(venv, device=device)


def make_env(env_id: str, num_envs: int = 1, device: str | torch.device = "cpu", seed: int | None = None):
    """A TorchRL env for a gymnasium id, with float32 observations.

    ``num_envs == 1`` gives ``GymEnv(env_id)`` + ``DoubleToFloat`` (batch size ``[]``);
    ``num_envs > 1`` gives a vectorised env (batch size ``[num_envs]``) over a gymnasium
    ``SyncVectorEnv`` with auto-reset disabled (observations cast to float32 inside each
    gymnasium env): reset finished rows yourself with a ``"_reset"``
    mask (``env.reset(td, seed=[...])`` seeds each row).

    Args:
        env_id: a registered gymnasium id, e.g. ``"Hopper-v5"``.
        num_envs: number of environments stepped together.
        device: device of the TorchRL tensors.
        seed: if given, passed to ``env.set_seed`` (rows get ``seed, seed + 1, ...``).

    Examples:
        >>> env = make_env("Pendulum-v1", num_envs=2)
        >>> env.reset()["observation"].dtype, env.batch_size
        (torch.float32, torch.Size([2]))
    """
    from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if num_envs == 1:
        env = TransformedEnv(GymEnv(env_id, device=device), DoubleToFloat())
    else:
        env = _vector_env(env_id, num_envs, device)
    if seed is not None:
        env.set_seed(int(seed))
    return env


def _check_policies(policies) -> list[tuple[str, object]]:
    if not isinstance(policies, Mapping) or not policies:
        raise TypeError(
            f"policies must be a non-empty mapping name -> policy module, got {type(policies).__name__}"
        )
    return [(str(k), v) for k, v in policies.items()]


def _reset_policy_rng(policy) -> None:
    """Rewind seeded random policies (modules with ``reset_rng()``, e.g. the package's
    perturbations) to their own seed, so that the same call gives the same data."""
    mods = policy.modules() if isinstance(policy, torch.nn.Module) else [policy]
    for m in mods:
        if callable(getattr(m, "reset_rng", None)):
            m.reset_rng()


def _run_episodes(
    env,
    policy,
    seeds: Sequence[int],
    max_steps: int,
    record_obs: bool,
    pbar=None,
):
    """Run ``len(seeds)`` episodes of ``policy`` in the batched ``env``, refilling finished slots.

    Returns a dict of per-step arrays flattened over kept rows (only real transitions), with
    ``"slot_episode"`` (index into ``seeds``) and ``"t"`` (step within the episode).
    """
    B = env.batch_size[0]
    n = len(seeds)
    _reset_policy_rng(policy)
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    # Rows with nothing left to run still step (the vector env steps all rows); they get these
    # seeds and their transitions are dropped.
    spare_seed = 2**31 - 1
    slot_ep = torch.full((B,), -1, dtype=torch.long)
    slot_t = torch.zeros(B, dtype=torch.long)
    first = min(B, n)
    slot_ep[:first] = torch.arange(first)
    next_job = first
    reset_seeds = [int(seeds[i]) if i < first else spare_seed - i for i in range(B)]
    td = env.reset(seed=reset_seeds)

    rec: dict[str, list[torch.Tensor]] = {k: [] for k in ("ep", "t", "reward", "terminated", "truncated")}
    if record_obs:
        rec.update(observation=[], action=[], next_observation=[])
    remaining = n
    while remaining > 0:
        # steps since reset, as torchrl.envs.StepCounter writes it: time-feature policies read it
        td.set(STEP_COUNT, slot_t.unsqueeze(-1).clone())
        with torch.no_grad():
            td = policy(td)
        td = env.step(td)
        nxt = td.get("next")
        terminated = nxt.get("terminated").reshape(B)
        truncated = nxt.get("truncated").reshape(B)
        env_done = terminated | truncated
        active = slot_ep >= 0
        slot_t += 1
        # the step limit is ours, not the env's: flag it as a truncation in the data
        truncated_rec = truncated | (slot_t >= max_steps)
        finished = active & (env_done | truncated_rec)

        rec["ep"].append(slot_ep.clone())
        rec["t"].append(slot_t - 1)
        rec["reward"].append(nxt.get("reward").reshape(B, -1))
        rec["terminated"].append(terminated.clone())
        rec["truncated"].append(truncated_rec)
        if record_obs:
            rec["observation"].append(td.get("observation"))
            rec["action"].append(td.get("action"))
            rec["next_observation"].append(nxt.get("observation"))

        reset_mask = env_done.clone()
        new_seeds = [spare_seed] * B
        if finished.any():
            for b in finished.nonzero().flatten().tolist():
                remaining -= 1
                if pbar is not None:
                    pbar.update(1)
                if next_job < n:
                    slot_ep[b] = next_job
                    new_seeds[b] = int(seeds[next_job])
                    next_job += 1
                else:
                    slot_ep[b] = -1
                slot_t[b] = 0
                reset_mask[b] = True
        td = TensorDict({"observation": nxt.get("observation")}, batch_size=env.batch_size, device=env.device)
        if remaining > 0 and reset_mask.any():
            td.set("_reset", reset_mask.unsqueeze(-1))
            for b in reset_mask.nonzero().flatten().tolist():
                if new_seeds[b] == spare_seed:
                    new_seeds[b] = spare_seed - B - b
            td = env.reset(td, seed=new_seeds)
            td = TensorDict({"observation": td.get("observation")}, batch_size=env.batch_size, device=env.device)

    out = {k: torch.stack(v, 0).flatten(0, 1) for k, v in rec.items()}
    keep = out["ep"] >= 0
    out = {k: v[keep] for k, v in out.items()}
    # rows of one episode are in step order already; a stable sort groups the episodes
    order = torch.sort(out["ep"], stable=True).indices
    return {k: v[order] for k, v in out.items()}


def collect(
    env_id: str,
    policies: Mapping[str, object],
    episodes_per_policy: int,
    max_steps: int = 1000,
    seed: int = 0,
    progress: bool = True,
    num_envs: int | None = None,
    device: str | torch.device = "cpu",
) -> TensorDict:
    """Roll out each policy in the real env and return all transitions as a flat TensorDict.

    Episode ``k`` (global index, ``k = policy_id * episodes_per_policy + j``) is reset with seed
    ``seed + k``. An episode stops at termination, at the env's own time limit or after
    ``max_steps`` steps (then ``truncated = done = True``). Seeded random policies (modules
    with a ``reset_rng()`` method, such as :class:`~torchrl_pcm.policies.GaussianNoise`) are
    rewound to their own seed first, so the same call gives the same data.

    Args:
        env_id: gymnasium id, e.g. ``"Hopper-v5"``.
        policies: ``{name: module}``; each module reads ``"observation"`` from a TensorDict of
            batch ``[B]`` and writes ``"action"``. ``policy_id`` follows the mapping's order.
        episodes_per_policy: episodes per policy.
        max_steps: step limit per episode.
        seed: base reset seed.
        progress: show a tqdm bar (one tick per finished episode).
        num_envs: envs stepped together (default ``min(episodes_per_policy, 32)``).
        device: device of the env tensors (the result is on CPU).

    Returns:
        TensorDict ``[N]`` with ``observation``, ``action``, ``("next", "observation")``,
        ``("next", "reward")`` ``[N, 1]``, ``("next", "terminated"|"truncated"|"done")`` bool
        ``[N, 1]``, ``episode`` and ``policy_id`` (int64), and a :class:`DatasetInfo` under
        ``("pcm", "info")`` (read it with ``DatasetInfo.from_tensordict``). Pass it to
        :class:`~torchrl_pcm.data.TrajectoryDataset`.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> pi = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 1), torch.nn.Tanh()),
        ...                       in_keys=["observation"], out_keys=["action"])
        >>> td = collect("Pendulum-v1", {"lin": pi}, episodes_per_policy=2, max_steps=10, progress=False)
        >>> td.batch_size, td["episode"].unique().tolist()
        (torch.Size([20]), [0, 1])
    """
    named = _check_policies(policies)
    if episodes_per_policy < 1:
        raise ValueError(f"episodes_per_policy must be >= 1, got {episodes_per_policy}")
    B = int(num_envs or min(episodes_per_policy, _DEFAULT_MAX_ENVS))
    env = _vector_env(env_id, B, device)
    total = len(named) * episodes_per_policy
    all_seeds = collect_seeds(seed, total)
    parts = []
    pbar = tqdm(total=total, desc=f"collect {env_id}", unit="ep", disable=not progress)
    try:
        for pid, (_name, pol) in enumerate(named):
            lo = pid * episodes_per_policy
            r = _run_episodes(env, pol, all_seeds[lo : lo + episodes_per_policy], max_steps, True, pbar)
            n = r["ep"].shape[0]
            term = r["terminated"].unsqueeze(-1)
            trunc = r["truncated"].unsqueeze(-1) & ~term
            parts.append(
                TensorDict(
                    {
                        "observation": r["observation"],
                        "action": r["action"],
                        "next": {
                            "observation": r["next_observation"],
                            "reward": r["reward"],
                            "terminated": term,
                            "truncated": trunc,
                            "done": term | trunc,
                        },
                        "episode": r["ep"] + lo,
                        "policy_id": torch.full((n,), pid, dtype=torch.long),
                    },
                    batch_size=[n],
                ).to("cpu")
            )
    finally:
        pbar.close()
        env.close()
    td = torch.cat(parts, 0)
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        if td.get(key).dtype.is_floating_point:
            td.set(key, td.get(key).float())
    DatasetInfo(
        env_id=env_id,
        policy_names=[n for n, _ in named],
        episodes_per_policy=int(episodes_per_policy),
        max_steps=int(max_steps),
        seed=int(seed),
        source="collect",
    ).attach(td)
    return td


def true_value(
    env_id: str,
    policy,
    episodes: int,
    gamma: float = 0.995,
    max_steps: int = 1000,
    seed: int = 0,
    name: str | None = None,
    progress: bool = False,
    num_envs: int | None = None,
    device: str | torch.device = "cpu",
) -> ValueEstimate:
    """Monte-Carlo value of ``policy`` in the real env: mean of ``sum_t gamma^t r_t`` over episodes.

    Episode ``i`` is reset with seed ``seed + TRUE_VALUE_SEED_OFFSET + i`` (see
    :func:`true_value_seeds`), disjoint from :func:`collect`'s seeds for the same ``seed``.

    Args:
        env_id: gymnasium id.
        policy: module reading ``"observation"`` and writing ``"action"``.
        episodes: number of episodes.
        gamma: discount.
        max_steps: step limit per episode.
        seed: base seed.
        name: name in the result (default ``"policy"``).
        progress: tqdm bar over episodes.
        num_envs: envs stepped together (default ``min(episodes, 32)``).
        device: device of the env tensors.

    Returns:
        :class:`~torchrl_pcm.evaluation.ValueEstimate` with per-episode discounted and
        undiscounted returns and lengths.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> zero = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 1),
        ...                         in_keys=["observation"], out_keys=["action"])
        >>> est = true_value("Pendulum-v1", zero, episodes=2, max_steps=5)
        >>> est.lengths
        [5, 5]
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    B = int(num_envs or min(episodes, _DEFAULT_MAX_ENVS))
    env = _vector_env(env_id, B, device)
    pbar = tqdm(total=episodes, desc=f"true value {env_id}", unit="ep", disable=not progress)
    try:
        r = _run_episodes(env, policy, true_value_seeds(seed, episodes), max_steps, False, pbar)
    finally:
        pbar.close()
        env.close()
    ep = r["ep"].numpy()
    t = r["t"].numpy().astype(np.float64)
    rew = r["reward"].reshape(-1).double().numpy()
    disc = np.zeros(episodes)
    undisc = np.zeros(episodes)
    np.add.at(disc, ep, rew * np.power(float(gamma), t))
    np.add.at(undisc, ep, rew)
    lengths = np.bincount(ep, minlength=episodes)
    return ValueEstimate.from_returns(
        name or "policy", disc, undisc, lengths, gamma=gamma, seed=seed
    )
