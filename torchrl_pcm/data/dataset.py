"""TrajectoryDataset: validated transitions grouped into episodes, for training a PCM."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_pcm.data.info import DatasetInfo

__all__ = [
    "EPISODE_INDEX_KEY",
    "MASK_KEY",
    "TIME_KEY",
    "VALID_NEXT_KEY",
    "DatasetStats",
    "MissingKeyError",
    "TrajectoryDataset",
]

FORMAT = "torchrl_pcm.trajectory-dataset/1"
_META_FILE = "dataset.json"
_DATA_DIR = "data"

MASK_KEY = ("pcm", "mask")
VALID_NEXT_KEY = ("pcm", "valid_next")
TIME_KEY = ("pcm", "t")
EPISODE_INDEX_KEY = ("pcm", "episode_index")

_FLOAT_KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"))
_BOOL_KEYS = (("next", "terminated"), ("next", "truncated"), ("next", "done"))
_EPISODE_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "terminated"),
    ("next", "truncated"),
    ("next", "done"),
    VALID_NEXT_KEY,
    "episode",
    "policy_id",
)


class MissingKeyError(KeyError):
    """A required key is absent (a ``KeyError`` whose message prints without escaping)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def _kname(key) -> str:
    return repr(key) if isinstance(key, tuple) else f"'{key}'"


@dataclasses.dataclass
class DatasetStats:
    """Normalisation statistics of a dataset (float32 tensors, std floored at ``eps``).

    Attributes:
        obs_mean, obs_std: over every step's ``observation``.
        delta_mean, delta_std: of ``next_obs - obs`` over transitions with a valid next observation.
        reward_mean, reward_std: of ``("next", "reward")``, shape ``[1]``.
        obs_min, obs_max: elementwise range of ``observation``.
        eps: the floor applied to the standard deviations.

    Examples:
        >>> s = DatasetStats.from_dict(DatasetStats.from_dict(dict(
        ...     obs_mean=[0.0], obs_std=[1.0], delta_mean=[0.0], delta_std=[1.0], reward_mean=[0.0],
        ...     reward_std=[1.0], obs_min=[-1.0], obs_max=[1.0], eps=1e-6)).to_dict())
        >>> s.obs_std
        tensor([1.])
    """

    obs_mean: torch.Tensor
    obs_std: torch.Tensor
    delta_mean: torch.Tensor
    delta_std: torch.Tensor
    reward_mean: torch.Tensor
    reward_std: torch.Tensor
    obs_min: torch.Tensor
    obs_max: torch.Tensor
    eps: float = 1e-6

    def to_dict(self) -> dict:
        """JSON-ready dict (tensors as lists)."""
        return {
            f.name: (getattr(self, f.name).tolist() if f.name != "eps" else self.eps)
            for f in dataclasses.fields(self)
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> DatasetStats:
        kw = {k: (torch.as_tensor(v, dtype=torch.float32) if k != "eps" else float(v)) for k, v in d.items()}
        return cls(**kw)


def _as_column(x: torch.Tensor, n: int, key, what: str) -> torch.Tensor:
    if x.shape == (n,):
        return x.unsqueeze(-1)
    if x.shape != (n, 1):
        raise ValueError(f"key {_kname(key)}: expected {what} of shape [{n}] or [{n}, 1], got {list(x.shape)}")
    return x


class TrajectoryDataset:
    """Transitions grouped into whole episodes, validated, with the views a PCM needs.

    The input is a flat TensorDict ``[N]`` of transitions with TorchRL keys: ``observation``
    ``[N, obs_dim]``, ``action`` ``[N, act_dim]``, ``("next", "observation")``,
    ``("next", "reward")``, ``("next", "terminated")`` and/or ``("next", "done")``, optionally
    ``("next", "truncated")``, ``episode`` and ``policy_id``. Floats are cast to float32. Without
    an ``episode`` key, episodes are split after every step with ``done`` or ``truncated``. With
    one, rows are grouped by ``episode`` (a stable sort: steps keep their order). Other keys are
    dropped. Each transition gets a bool ``("pcm", "valid_next")``: ``False`` where its next
    observation is unknown (see :meth:`from_d4rl`); dynamics losses should mask those steps.

    Args:
        data: the transitions (e.g. the output of :func:`~torchrl_pcm.data.collect`).
        info: metadata; by default read from ``data`` (``("pcm", "info")``) or empty.
        truncate_unfinished: if ``True``, an episode whose last step is neither done nor truncated
            is marked truncated; if ``False`` (default) that raises ``ValueError``.

    Raises:
        ValueError: empty data, a missing key, mismatched shapes, NaN/inf values, an episode
            without an end, or a ``done`` in the middle of an episode.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> n = 5
        >>> td = TensorDict({"observation": torch.randn(n, 3), "action": torch.randn(n, 1),
        ...     "next": {"observation": torch.randn(n, 3), "reward": torch.randn(n, 1),
        ...              "done": torch.tensor([[False], [True], [False], [False], [True]])}}, [n])
        >>> ds = TrajectoryDataset(td)
        >>> ds.num_episodes, ds.episode_bounds.tolist()
        (2, [[0, 2], [2, 3]])
        >>> ds.episodes([0, 1])[("pcm", "mask")].sum(-1).tolist()
        [2, 3]
    """

    def __init__(
        self,
        data: TensorDictBase,
        info: DatasetInfo | None = None,
        truncate_unfinished: bool = False,
    ):
        if not isinstance(data, TensorDictBase):
            raise TypeError(f"data must be a TensorDict of transitions, got {type(data).__name__}")
        if info is None:
            info = DatasetInfo.from_tensordict(data) or DatasetInfo()
        self.info = info
        self._data = self._validate(data, truncate_unfinished)
        self._padded: TensorDict | None = None
        self._stats: DatasetStats | None = None

    # ------------------------------------------------------------------ construction
    @staticmethod
    def _validate(data: TensorDictBase, truncate_unfinished: bool) -> TensorDict:
        if data.batch_dims != 1:
            raise ValueError(
                f"expected a flat TensorDict of transitions with batch size [N], got batch size "
                f"{list(data.batch_size)}; flatten it first (e.g. td.reshape(-1))"
            )
        n = data.batch_size[0]
        if n == 0:
            raise ValueError("dataset is empty: 0 transitions")
        keys = set(data.keys(include_nested=True, leaves_only=True))
        required = ["observation", "action", ("next", "observation"), ("next", "reward")]
        missing = [_kname(k) for k in required if k not in keys]
        if ("next", "terminated") not in keys and ("next", "done") not in keys:
            missing.append("('next', 'terminated') or ('next', 'done')")
        if missing:
            names = ", ".join(missing)
            present = ", ".join(sorted(_kname(k) for k in keys))
            raise MissingKeyError(f"dataset is missing required key(s) {names}; present keys: {present}")

        obs = data.get("observation")
        nobs = data.get(("next", "observation"))
        if obs.ndim != 2:
            raise ValueError(f"key 'observation': expected shape [N, obs_dim], got {list(obs.shape)}")
        if nobs.shape != obs.shape:
            raise ValueError(
                f"key ('next', 'observation') has shape {list(nobs.shape)} but 'observation' has "
                f"shape {list(obs.shape)}; they must match"
            )
        act = data.get("action")
        if act.ndim == 1:
            act = act.unsqueeze(-1)
        if act.ndim != 2 or act.shape[0] != n:
            raise ValueError(f"key 'action': expected shape [{n}, act_dim], got {list(act.shape)}")
        rew = _as_column(data.get(("next", "reward")), n, ("next", "reward"), "rewards")

        def flag(key):
            return _as_column(data.get(key), n, key, "flags").bool() if key in keys else None

        term, trunc, done = flag(("next", "terminated")), flag(("next", "truncated")), flag(("next", "done"))
        if trunc is None:
            trunc = done & ~term if (done is not None and term is not None) else torch.zeros(n, 1, dtype=torch.bool)
        if term is None:
            term = done & ~trunc
        trunc = trunc & ~term
        done = term | trunc

        out = TensorDict(
            {
                "observation": obs.float(),
                "action": act.float(),
                "next": {"observation": nobs.float(), "reward": rew.float()},
            },
            batch_size=[n],
        )
        for key in _FLOAT_KEYS:
            x = out.get(key)
            bad = ~torch.isfinite(x)
            if bad.any():
                rows = bad.reshape(n, -1).any(-1)
                first = int(rows.nonzero()[0, 0])
                raise ValueError(
                    f"key {_kname(key)} has {int(bad.sum())} non-finite value(s) (NaN or inf) in "
                    f"{int(rows.sum())} transition(s); first at index {first}"
                    + (" (after casting to float32)" if torch.isfinite(data.get(key)[first]).all() else "")
                )

        if VALID_NEXT_KEY in keys:
            valid_next = data.get(VALID_NEXT_KEY).reshape(n).bool()
        else:
            valid_next = torch.ones(n, dtype=torch.bool)
        policy_id = data.get("policy_id").reshape(n).long() if "policy_id" in keys else torch.zeros(n, dtype=torch.long)

        end = done.reshape(n)
        if "episode" in keys:
            episode = data.get("episode").reshape(n).long()
            order = torch.sort(episode, stable=True).indices
            if not torch.equal(order, torch.arange(n)):
                episode, end, term, trunc = episode[order], end[order], term[order], trunc[order]
                out, valid_next, policy_id = out[order], valid_next[order], policy_id[order]
            last = torch.ones(n, dtype=torch.bool)
            last[:-1] = episode[1:] != episode[:-1]
            inner = end & ~last
            if inner.any():
                i = int(inner.nonzero()[0, 0])
                raise ValueError(
                    f"episode {int(episode[i])} has done=True at a step that is not its last "
                    f"(row {i} after grouping by 'episode'); expected done only at an episode's end"
                )
        else:
            last = end.clone()
            last[-1] = True
            episode = torch.zeros(n, dtype=torch.long)
            episode[1:] = torch.cumsum(last[:-1].long(), 0)

        unfinished = last & ~end
        if unfinished.any():
            ids = episode[unfinished].tolist()
            if not truncate_unfinished:
                shown = ", ".join(map(str, ids[:10])) + (" ..." if len(ids) > 10 else "")
                raise ValueError(
                    f"{len(ids)} episode(s) without an end (last step neither done nor truncated): "
                    f"episode id(s) {shown}; pass truncate_unfinished=True to treat them as truncated"
                )
            trunc = trunc | unfinished.unsqueeze(-1)

        ep_change = torch.ones(n, dtype=torch.bool)
        ep_change[1:] = last[:-1]
        ep_index = torch.cumsum(ep_change.long(), 0) - 1
        pid_first = policy_id[ep_change][ep_index]
        if (pid_first != policy_id).any():
            i = int((pid_first != policy_id).nonzero()[0, 0])
            raise ValueError(f"episode {int(episode[i])} mixes several policy_id values (row {i})")

        out.set(("next", "terminated"), term)
        out.set(("next", "truncated"), trunc)
        out.set(("next", "done"), term | trunc)
        out.set(VALID_NEXT_KEY, valid_next)
        out.set("episode", episode)
        out.set("policy_id", policy_id)
        return out

    @classmethod
    def from_d4rl(cls, data: TensorDictBase, info: DatasetInfo | None = None, truncate_unfinished: bool = True):
        """Adapt the layout of :class:`torchrl.data.datasets.D4RLExperienceReplay` (its storage).

        That layout has no ``episode`` key and zeroes ``("next", "observation")`` wherever
        ``("next", "done")``: episodes are split at ``done``/``truncated`` and those steps get
        ``("pcm", "valid_next") = False``. D4RL files often stop mid-episode, so the last
        unfinished episode is marked truncated by default.

        Args:
            data: flat TensorDict ``[N]`` in the D4RL layout.
            info: metadata (``source`` is set to ``"d4rl"``).
            truncate_unfinished: see :class:`TrajectoryDataset`.

        Examples:
            >>> # rb = D4RLExperienceReplay("hopper-medium-v2", batch_size=256)
            >>> # ds = TrajectoryDataset.from_d4rl(rb[:])
        """
        data = data.exclude("episode") if "episode" in data.keys() else data
        n = data.batch_size[0] if data.batch_dims == 1 else 0
        if n and ("next", "done") in data.keys(include_nested=True):
            end = data.get(("next", "done")).reshape(n).bool()
            if ("next", "truncated") in data.keys(include_nested=True):
                end = end | data.get(("next", "truncated")).reshape(n).bool()
            data = data.clone(False)
            data.set(VALID_NEXT_KEY, ~end)
        info = dataclasses.replace(info or DatasetInfo(), source="d4rl")
        return cls(data, info=info, truncate_unfinished=truncate_unfinished)

    @classmethod
    def from_minari(cls, data: TensorDictBase, info: DatasetInfo | None = None, truncate_unfinished: bool = False):
        """Adapt the layout of :class:`torchrl.data.datasets.MinariExperienceReplay` (its storage).

        That layout has an ``episode`` key, real next observations and often float64 values
        (cast to float32 here). Extra keys (``info``, ``index``, ...) are dropped.

        Args:
            data: flat TensorDict ``[N]`` in the Minari layout.
            info: metadata (``source`` is set to ``"minari"``).
            truncate_unfinished: see :class:`TrajectoryDataset`.

        Examples:
            >>> # rb = MinariExperienceReplay("mujoco/hopper/expert-v0", batch_size=256)
            >>> # ds = TrajectoryDataset.from_minari(rb[:])
        """
        if data.batch_dims == 1 and "episode" not in data.keys():
            raise MissingKeyError("Minari layout expects an 'episode' key; use TrajectoryDataset(td) for data without one")
        info = dataclasses.replace(info or DatasetInfo(), source="minari")
        return cls(data, info=info, truncate_unfinished=truncate_unfinished)

    @classmethod
    def from_replay_buffer(cls, buffer, info: DatasetInfo | None = None, truncate_unfinished: bool = False):
        """Read every transition stored in a TorchRL ``ReplayBuffer`` / ``TensorDictReplayBuffer``.

        A ring buffer that has wrapped around is read oldest first. Without an ``episode`` key,
        ``("collector", "traj_ids")`` is used when present, else episodes are split at ``done``.

        Args:
            buffer: the replay buffer (its storage must hold TensorDicts).
            info: metadata (``source`` is set to ``"replay_buffer"``).
            truncate_unfinished: see :class:`TrajectoryDataset`.

        Examples:
            >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
            >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
            >>> # rb.extend(collect(...)); ds = TrajectoryDataset.from_replay_buffer(rb)
        """
        storage = buffer.storage if hasattr(buffer, "storage") else buffer
        n = len(storage)
        if n == 0:
            raise ValueError("dataset is empty: the replay buffer holds 0 transitions")
        data = storage[torch.arange(n)]
        if not isinstance(data, TensorDictBase):
            raise TypeError(f"replay buffer storage must hold TensorDicts, got {type(data).__name__}")
        # a full ring buffer: the oldest row sits at the writer's next position
        writer = getattr(buffer, "_writer", None) or getattr(buffer, "writer", None)
        cursor = getattr(writer, "_cursor", None)
        if cursor is None and getattr(storage, "_last_cursor", None) is not None:
            cursor = int(torch.as_tensor(storage._last_cursor).flatten()[-1]) + 1
        if n == getattr(storage, "max_size", None) and isinstance(cursor, int) and cursor % n:
            start = cursor % n
            data = torch.cat([data[start:], data[:start]], 0)
        if data.batch_dims > 1:
            data = data.reshape(-1)
        if "episode" not in data.keys() and ("collector", "traj_ids") in data.keys(include_nested=True):
            data = data.clone(False)
            data.set("episode", data.get(("collector", "traj_ids")).long())
        if info is None:  # a buffer filled from collect(...) still holds its metadata
            try:
                info = DatasetInfo.from_tensordict(data[0])
            except Exception:  # non-tensor metadata that did not survive the storage
                info = None
        info = dataclasses.replace(info or DatasetInfo(), source="replay_buffer")
        return cls(data, info=info, truncate_unfinished=truncate_unfinished)

    # ------------------------------------------------------------------ basic views
    @property
    def data(self) -> TensorDict:
        """The flat, validated transitions ``[N]`` (episodes contiguous, in order)."""
        return self._data

    def __len__(self) -> int:
        return self._data.batch_size[0]

    def __repr__(self) -> str:
        return (
            f"TrajectoryDataset(transitions={len(self)}, episodes={self.num_episodes}, "
            f"obs_dim={self.obs_dim}, act_dim={self.act_dim}, env_id={self.info.env_id!r})"
        )

    @property
    def obs_dim(self) -> int:
        return self._data.get("observation").shape[-1]

    @property
    def act_dim(self) -> int:
        return self._data.get("action").shape[-1]

    @property
    def policy_names(self) -> list[str]:
        return list(self.info.policy_names)

    def _bounds(self):
        if not hasattr(self, "_bounds_cache"):
            ep = self._data.get("episode")
            change = torch.ones(len(self), dtype=torch.bool)
            change[1:] = ep[1:] != ep[:-1]
            starts = change.nonzero().flatten()
            lengths = torch.diff(torch.cat([starts, torch.tensor([len(self)])]))
            self._bounds_cache = (starts, lengths)
        return self._bounds_cache

    @property
    def num_episodes(self) -> int:
        return int(self._bounds()[0].numel())

    @property
    def episode_bounds(self) -> torch.Tensor:
        """``[E, 2]`` int64: (start row, length) of each episode."""
        starts, lengths = self._bounds()
        return torch.stack([starts, lengths], -1)

    @property
    def episode_lengths(self) -> torch.Tensor:
        return self._bounds()[1].clone()

    @property
    def episode_ids(self) -> torch.Tensor:
        """The ``episode`` value of each episode ``[E]``."""
        return self._data.get("episode")[self._bounds()[0]]

    @property
    def episode_policy_ids(self) -> torch.Tensor:
        """The ``policy_id`` of each episode ``[E]``."""
        return self._data.get("policy_id")[self._bounds()[0]]

    @property
    def initial_observations(self) -> torch.Tensor:
        """First observation of each episode, ``[E, obs_dim]``."""
        return self._data.get("observation")[self._bounds()[0]]

    @property
    def stats(self) -> DatasetStats:
        """Normalisation statistics (see :class:`DatasetStats`), computed once."""
        if self._stats is None:
            self._stats = self.compute_stats()
        return self._stats

    def compute_stats(self, eps: float = 1e-6) -> DatasetStats:
        """Statistics over this dataset, with standard deviations floored at ``eps``."""
        d = self._data
        obs = d.get("observation").double()
        valid = d.get(VALID_NEXT_KEY)
        delta = (d.get(("next", "observation")).double() - obs)[valid]
        rew = d.get(("next", "reward")).double()

        def ms(x, width):
            if x.shape[0] == 0:
                return torch.zeros(width), torch.ones(width)
            std = x.std(0, unbiased=False) if x.shape[0] > 1 else torch.zeros(width, dtype=x.dtype)
            return x.mean(0).float(), std.clamp_min(eps).float()

        om, os_ = ms(obs, self.obs_dim)
        dm, ds = ms(delta, self.obs_dim)
        rm, rs = ms(rew, 1)
        return DatasetStats(
            obs_mean=om, obs_std=os_, delta_mean=dm, delta_std=ds, reward_mean=rm, reward_std=rs,
            obs_min=obs.min(0).values.float(), obs_max=obs.max(0).values.float(), eps=eps,
        )

    # ------------------------------------------------------------------ subsets
    def subset(self, episode_indices: Sequence[int] | torch.Tensor) -> TrajectoryDataset:
        """A new dataset holding the given episodes (indices into ``0 .. num_episodes - 1``)."""
        idx = torch.as_tensor(episode_indices, dtype=torch.long).flatten()
        if idx.numel() == 0:
            raise ValueError("subset needs at least one episode index")
        if idx.min() < 0 or idx.max() >= self.num_episodes:
            raise IndexError(f"episode indices must lie in [0, {self.num_episodes}), got {idx.tolist()}")
        starts, lengths = self._bounds()
        rows = torch.cat([torch.arange(int(s), int(s + n)) for s, n in zip(starts[idx], lengths[idx])])
        return TrajectoryDataset(self._data[rows], info=dataclasses.replace(self.info))

    def split(self, holdout_fraction: float = 0.1, seed: int = 0) -> tuple[TrajectoryDataset, TrajectoryDataset]:
        """Split by episode into ``(train, holdout)``, seeded; each side gets at least one episode.

        Args:
            holdout_fraction: share of episodes in the holdout (rounded, then clamped to
                ``[1, E - 1]``).
            seed: seed of the episode permutation.

        Examples:
            >>> # train, holdout = ds.split(0.1, seed=0)
        """
        E = self.num_episodes
        if E < 2:
            raise ValueError(f"split needs at least 2 episodes, the dataset has {E}")
        if not 0.0 < holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {holdout_fraction}")
        n_hold = min(max(round(E * holdout_fraction), 1), E - 1)
        perm = torch.randperm(E, generator=torch.Generator().manual_seed(int(seed)))
        hold = perm[:n_hold].sort().values
        train = perm[n_hold:].sort().values
        return self.subset(train), self.subset(hold)

    # ------------------------------------------------------------------ padded episodes
    @property
    def padded(self) -> TensorDict:
        """All episodes padded to the longest, ``[E, Tmax]``, built once.

        Keys: those of :meth:`episodes`. Padding is zeros with ``("pcm", "mask") = False``.
        """
        if self._padded is None:
            starts, lengths = self._bounds()
            E, T = self.num_episodes, int(lengths.max())
            flat = self._data.select(*_EPISODE_KEYS)
            mask = torch.arange(T).unsqueeze(0) < lengths.unsqueeze(1)
            padded = flat[:1].expand(E * T).reshape(E, T).clone().zero_()
            # the mask's row-major order is the order of the rows of `flat`
            padded[mask] = flat
            padded.set(MASK_KEY, mask)
            padded.set(TIME_KEY, torch.arange(T).expand(E, T).clone())
            padded.set(EPISODE_INDEX_KEY, torch.arange(E).unsqueeze(1).expand(E, T).clone())
            self._padded = padded
        return self._padded

    def episodes(self, indices: Sequence[int] | torch.Tensor | None = None) -> TensorDict:
        """Episodes as a ``[B, T]`` TensorDict padded to the longest of them.

        Keys: ``observation``, ``action``, ``("next", "observation"|"reward"|"terminated"|
        "truncated"|"done")``, ``("pcm", "valid_next")``, ``("pcm", "mask")`` (real steps),
        ``("pcm", "t")``, ``("pcm", "episode_index")``, ``episode``, ``policy_id``.

        Args:
            indices: episode indices (default: all).
        """
        p = self.padded
        if indices is None:
            return p.clone()
        idx = torch.as_tensor(indices, dtype=torch.long).flatten()
        if idx.numel() and (idx.min() < -self.num_episodes or idx.max() >= self.num_episodes):
            raise IndexError(f"episode indices must lie in [0, {self.num_episodes}), got {idx.tolist()}")
        T = int(self._bounds()[1][idx].max()) if idx.numel() else 0
        return p[idx, :T]

    def sample_episodes(
        self,
        batch_size: int,
        chunk_len: int | None = None,
        generator: torch.Generator | None = None,
        replacement: bool | None = None,
    ) -> TensorDict:
        """Sample a training batch of ``batch_size`` episodes from the padded storage.

        Without ``chunk_len`` the batch is ``[B, Tmax]`` (whole episodes). With ``chunk_len=L``
        it is ``[B, L]``: steps ``[t0, t0 + L)`` of each episode, ``t0`` uniform in
        ``[0, max(len - L, 0)]``, padded (mask ``False``) where an episode is shorter; the
        ``("pcm", "t")`` key gives each step's time index (for truncated BPTT).

        Args:
            batch_size: number of episodes.
            chunk_len: length of a chunk, or ``None`` for whole episodes.
            generator: torch generator for reproducible batches.
            replacement: sample with replacement (default: only if ``batch_size > E``).

        Examples:
            >>> # batch = ds.sample_episodes(32, chunk_len=64, generator=torch.Generator().manual_seed(0))
        """
        E = self.num_episodes
        if replacement is None:
            replacement = batch_size > E
        if replacement:
            ep = torch.randint(E, (batch_size,), generator=generator)
        else:
            if batch_size > E:
                raise ValueError(f"batch_size {batch_size} > {E} episodes without replacement")
            ep = torch.randperm(E, generator=generator)[:batch_size]
        return self._gather(ep, chunk_len, generator)

    def iter_episodes(
        self,
        batch_size: int,
        shuffle: bool = True,
        chunk_len: int | None = None,
        generator: torch.Generator | None = None,
        drop_last: bool = False,
    ) -> Iterator[TensorDict]:
        """One epoch: every episode once, in batches of ``batch_size`` (see :meth:`sample_episodes`)."""
        E = self.num_episodes
        order = torch.randperm(E, generator=generator) if shuffle else torch.arange(E)
        for i in range(0, E, batch_size):
            ep = order[i : i + batch_size]
            if drop_last and ep.numel() < batch_size:
                return
            yield self._gather(ep, chunk_len, generator)

    def _gather(self, ep: torch.Tensor, chunk_len: int | None, generator) -> TensorDict:
        p = self.padded
        if chunk_len is None:
            return p[ep]
        if chunk_len < 1:
            raise ValueError(f"chunk_len must be >= 1, got {chunk_len}")
        T = p.batch_size[1]
        lengths = self._bounds()[1][ep]
        span = (lengths - chunk_len).clamp_min(0)
        t0 = (torch.rand(ep.shape, generator=generator) * (span + 1)).long().clamp_max(span)
        t = t0.unsqueeze(1) + torch.arange(chunk_len).unsqueeze(0)
        inside = t < T
        out = p[ep.unsqueeze(1).expand_as(t), t.clamp_max(T - 1)]
        if not inside.all():
            out.set(MASK_KEY, out.get(MASK_KEY) & inside)
            out.set(TIME_KEY, t)
        return out

    # ------------------------------------------------------------------ persistence
    def save(self, directory: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write the dataset to ``directory`` (tensordict memmap + ``dataset.json``), atomically.

        The data is written to a temporary sibling directory that is renamed into place, so a
        crash never leaves a half-written dataset.

        Args:
            directory: target directory; must be absent or empty unless ``overwrite=True``.
            overwrite: replace an existing non-empty directory.

        Examples:
            >>> # ds.save("runs/hopper-data"); ds2 = TrajectoryDataset.load("runs/hopper-data")
        """
        target = Path(directory)
        if target.exists() and not target.is_dir():
            raise FileExistsError(f"{target} exists and is not a directory")
        if target.is_dir() and any(target.iterdir()) and not overwrite:
            raise FileExistsError(f"{target} is not empty; pass overwrite=True to replace it")
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
        try:
            self._data.memmap(str(tmp / _DATA_DIR))
            meta = {
                "format": FORMAT,
                "info": self.info.to_dict(),
                "num_transitions": len(self),
                "num_episodes": self.num_episodes,
                "obs_dim": self.obs_dim,
                "act_dim": self.act_dim,
            }
            (tmp / _META_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True))
            if target.exists():
                trash = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
                os.replace(target, trash)
                os.replace(tmp, target)
                shutil.rmtree(trash, ignore_errors=True)
            else:
                os.replace(tmp, target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return target

    @classmethod
    def load(cls, directory: str | os.PathLike) -> TrajectoryDataset:
        """Load a dataset written by :meth:`save`.

        Raises:
            FileNotFoundError: ``directory`` is not a saved dataset.
            ValueError: the format is unknown.

        Examples:
            >>> # ds = TrajectoryDataset.load("runs/hopper-data")
        """
        path = Path(directory)
        meta_file = path / _META_FILE
        if not meta_file.is_file() or not (path / _DATA_DIR).is_dir():
            raise FileNotFoundError(
                f"{path} is not a TrajectoryDataset directory (expected {_META_FILE} and {_DATA_DIR}/ in it)"
            )
        try:
            meta = json.loads(meta_file.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{meta_file} is not valid JSON: {err}") from err
        if meta.get("format") != FORMAT:
            raise ValueError(f"{meta_file}: unknown format {meta.get('format')!r}, expected {FORMAT!r}")
        data = TensorDict.load_memmap(str(path / _DATA_DIR))
        data = data.to_tensordict() if hasattr(data, "to_tensordict") else data.clone()
        return cls(data, info=DatasetInfo.from_dict(meta["info"]))

