"""TrajectoryDataset: validated transitions grouped into episodes, with the views a PCM needs.

The concepts live in their own modules: :mod:`~torchrl_pcm.data.validation` (the checks),
:mod:`~torchrl_pcm.data.adapters` (replay buffers, D4RL, Minari),
:mod:`~torchrl_pcm.data.storage` (save/load) and :mod:`~torchrl_pcm.data.splits` (which episodes
are held out); this module holds the dataset itself (episodes, statistics, splits, padding).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_pcm import keys
from torchrl_pcm.data.info import DatasetInfo
from torchrl_pcm.data.splits import held_out_episodes
from torchrl_pcm.data.stats import DatasetStats, compute_stats
from torchrl_pcm.data.validation import MissingKeyError, validate_transitions

__all__ = [
    "EPISODE_INDEX_KEY",
    "MASK_KEY",
    "TIME_KEY",
    "VALID_NEXT_KEY",
    "DatasetStats",
    "MissingKeyError",
    "TrajectoryDataset",
]

MASK_KEY = keys.MASK
VALID_NEXT_KEY = keys.VALID_NEXT
TIME_KEY = ("pcm", "t")
EPISODE_INDEX_KEY = ("pcm", "episode_index")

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

_NO_ENV_ID = (
    "this dataset has no env_id (DatasetInfo.env_id is None), so a model trained on it has no "
    "termination rule (imagined rollouts end only at the horizon) and its action bounds are "
    "guessed from the data's actions; pass info=DatasetInfo(env_id=\"Hopper-v5\", ...) (the "
    "gymnasium id the data came from) to fix both"
)


def _caller_stacklevel() -> int:
    """``stacklevel`` naming the first frame outside this package (the user's line), for the
    caller of :func:`warnings.warn`; adapters and ``load`` build datasets on the user's behalf."""
    package = os.path.dirname(os.path.abspath(__file__))
    frame, level = sys._getframe(2), 2
    while frame is not None and os.path.dirname(os.path.abspath(frame.f_code.co_filename)) == package:
        frame, level = frame.f_back, level + 1
    return level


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
        ValueError: empty data, a missing key, mismatched shapes, NaN/inf values, a float
            ``done``/``terminated``/``truncated`` flag, an episode without an end, or a ``done``
            in the middle of an episode.

    Warns:
        UserWarning: once, when ``info.env_id`` is unknown: a model trained on the dataset then
            has no termination rule and guesses its action bounds from the data.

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
        self._data = validate_transitions(data, truncate_unfinished)
        self._padded: TensorDict | None = None
        self._stats: DatasetStats | None = None
        if info.env_id is None:
            warnings.warn(_NO_ENV_ID, UserWarning, stacklevel=_caller_stacklevel())

    def _derived(self, data: TensorDict) -> TrajectoryDataset:
        """A dataset over already validated rows (whole episodes, in order) with a copy of this info."""
        new = object.__new__(type(self))
        new.info = dataclasses.replace(self.info)
        new._data = data
        new._padded = None
        new._stats = None
        return new

    # ------------------------------------------------------------------ format adapters
    @classmethod
    def from_d4rl(cls, data: TensorDictBase, info: DatasetInfo | None = None, truncate_unfinished: bool = True):
        """D4RL layout (``D4RLExperienceReplay`` storage); see :func:`~torchrl_pcm.data.adapters.from_d4rl`.

        Examples:
            >>> # ds = TrajectoryDataset.from_d4rl(D4RLExperienceReplay("hopper-medium-v2", batch_size=256)[:])
        """
        from torchrl_pcm.data.adapters import from_d4rl

        return from_d4rl(data, info, truncate_unfinished, cls=cls)

    @classmethod
    def from_minari(cls, data: TensorDictBase, info: DatasetInfo | None = None, truncate_unfinished: bool = False):
        """Minari layout (``MinariExperienceReplay`` storage); see :func:`~torchrl_pcm.data.adapters.from_minari`.

        Examples:
            >>> # ds = TrajectoryDataset.from_minari(MinariExperienceReplay("mujoco/hopper/expert-v0", batch_size=256)[:])
        """
        from torchrl_pcm.data.adapters import from_minari

        return from_minari(data, info, truncate_unfinished, cls=cls)

    @classmethod
    def from_replay_buffer(cls, buffer, info: DatasetInfo | None = None, truncate_unfinished: bool = False):
        """Every transition of a TorchRL replay buffer; see :func:`~torchrl_pcm.data.adapters.from_replay_buffer`.

        Examples:
            >>> # rb.extend(collect(...)); ds = TrajectoryDataset.from_replay_buffer(rb)
        """
        from torchrl_pcm.data.adapters import from_replay_buffer

        return from_replay_buffer(buffer, info, truncate_unfinished, cls=cls)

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
        return compute_stats(self._data, eps)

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
        return self._derived(self._data[rows])

    def split(
        self, holdout_fraction: float = 0.1, seed: int = 0, by: str = "episodes"
    ) -> tuple[TrajectoryDataset, TrajectoryDataset]:
        """Split into ``(train, holdout)`` by whole episodes; each side gets at least one episode.

        Args:
            holdout_fraction: share of episodes in the holdout (rounded, then clamped to
                ``[1, E - 1]``).
            seed: seed of the episode (or policy) permutation.
            by: what is held out (:data:`~torchrl_pcm.data.splits.HOLDOUT_SPLITS`):
                ``"episodes"`` (default), random episodes; ``"policies"``, every episode of
                random behaviour policies (``policy_id``), added until their episodes reach the
                fraction, and at least one policy each side, so the holdout scores a model on
                policies it did not train on, as OPE does;
                ``"latest"``, the last episodes in the dataset's order (``seed`` unused): for a
                training run's data (``info.source == "training_run"``), its latest policies.

        Examples:
            >>> # train, holdout = ds.split(0.1, seed=0)
            >>> # train, holdout = ds.split(0.1, by="latest")  # a replay run's last 10%
        """
        held = held_out_episodes(self.episode_policy_ids, holdout_fraction, seed, by)
        return self.subset(torch.nonzero(~held).squeeze(-1)), self.subset(torch.nonzero(held).squeeze(-1))

    # ------------------------------------------------------------------ padded episodes
    @property
    def padded(self) -> TensorDict:
        """All episodes padded to the longest, ``[E, Tmax]``, built once.

        Keys: those of :meth:`episodes`. Padding is zeros with ``("pcm", "mask") = False``.
        """
        if self._padded is None:
            lengths = self._bounds()[1]
            self._padded = _pad_episodes(self._data, lengths, torch.arange(self.num_episodes))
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

    def _row_blocks(self):
        """The validated rows, as TensorDicts of whole episodes in order (here: one block)."""
        yield self._data

    def _field_keys(self) -> list:
        """The keys of the stored fields (every tensor of :attr:`data`)."""
        return [k for k in self._data.keys(True, True) if isinstance(self._data.get(k), torch.Tensor)]

    def _field_blocks(self, key):
        """One field's rows, in order, as CPU tensors (here: one block)."""
        yield self._data.get(key)

    # ------------------------------------------------------------------ persistence
    def save(self, directory: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write the dataset to ``directory`` (raw tensor files + ``dataset.json``), atomically.

        The data is written to a temporary sibling directory that is renamed into place, so a
        crash never leaves a half-written dataset. See :mod:`torchrl_pcm.data.storage`.

        Args:
            directory: target directory; must be absent or empty unless ``overwrite=True``.
            overwrite: replace an existing non-empty directory.

        Examples:
            >>> # ds.save("runs/hopper-data"); ds2 = TrajectoryDataset.load("runs/hopper-data")
        """
        from torchrl_pcm.data.writer import save_dataset

        return save_dataset(self, directory, overwrite=overwrite)

    @classmethod
    def load(cls, directory: str | os.PathLike, mmap: bool = False) -> TrajectoryDataset:
        """Load a dataset written by :meth:`save`: tensors only, read-only, every file checked.

        Args:
            directory: a directory written by :meth:`save` or
                :class:`~torchrl_pcm.data.writer.DatasetWriter`.
            mmap: map the files instead of reading them into memory: a
                :class:`~torchrl_pcm.data.memmap.MemmapTrajectoryDataset` with the same
                episodes, for data larger than RAM (training then reads only the episodes it
                samples).

        Raises:
            FileNotFoundError: ``directory`` is not a saved dataset.
            ValueError: an unknown format, or a file that is missing, truncated, corrupted, or
                disagrees with ``dataset.json`` (the message names the file).

        Examples:
            >>> # ds = TrajectoryDataset.load("runs/hopper-data")
        """
        from torchrl_pcm.data.storage import load_dataset

        return load_dataset(directory, cls=cls, mmap=mmap)


def _pad_episodes(flat: TensorDictBase, lengths: torch.Tensor, episode_index: torch.Tensor,
                 length: int | None = None) -> TensorDict:
    """Episodes ``[E, T]`` padded with zeros from their rows laid end to end (``flat``, ``[sum(lengths)]``).

    Keys: those of :meth:`TrajectoryDataset.episodes`; ``("pcm", "episode_index")`` is
    ``episode_index`` ``[E]``, and ``T`` is ``length`` (default: the longest episode).

    Examples:
        >>> from tensordict import TensorDict
        >>> flat = TensorDict({"observation": torch.arange(5.0).unsqueeze(-1)}, [5])
        >>> p = _pad_episodes(flat, torch.tensor([2, 3]), torch.tensor([7, 8]))
        >>> p["observation"].squeeze(-1).tolist(), p["pcm", "mask"].tolist()
        ([[0.0, 1.0, 0.0], [2.0, 3.0, 4.0]], [[True, True, False], [True, True, True]])
    """
    E = len(lengths)
    T = int(lengths.max()) if length is None else int(length)
    flat = flat.select(*(k for k in _EPISODE_KEYS if k in flat.keys(True, True)))
    mask = torch.arange(T).unsqueeze(0) < lengths.unsqueeze(1)
    padded = flat[:1].expand(E * T).reshape(E, T).clone().zero_()
    # the mask's row-major order is the order of the rows of `flat`
    padded[mask] = flat
    padded.set(MASK_KEY, mask)
    padded.set(TIME_KEY, torch.arange(T).expand(E, T).clone())
    padded.set(EPISODE_INDEX_KEY, episode_index.unsqueeze(1).expand(E, T).clone())
    return padded
