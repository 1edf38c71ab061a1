"""Datasets larger than RAM: a saved dataset read through memory maps, episode by episode.

:class:`MemmapTrajectoryDataset` is what ``TrajectoryDataset.load(directory, mmap=True)``
returns. It maps the dataset's raw tensor files copy-on-write (``MAP_PRIVATE``, as
``torch.from_file(..., shared=False)`` under tensordict's ``MemoryMappedTensor`` would): nothing
is read until it is indexed, and a write to a loaded tensor never reaches the files. The
training loop gathers only the episodes of each batch (:meth:`MemmapTrajectoryDataset.episodes`)
and then releases the mapped pages it touched (``madvise(MADV_DONTNEED)``: the kernel maps
pages around every fault, so an epoch of scattered episodes would otherwise leave most of the
files resident); splits and subsets are views that hold episode bounds, not rows. The passes
over everything (the hash checks, the validation, the statistics, the content fingerprint,
:meth:`~MemmapTrajectoryDataset.save`) and the scattered rows of the episodes' first steps are
read with ordinary file reads, which leave nothing mapped. Resident memory stays flat in the
size of the data.
"""

from __future__ import annotations

import dataclasses
import mmap
import os
import sys
import warnings
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_pcm.data.dataset import (
    _NO_ENV_ID,
    TrajectoryDataset,
    _caller_stacklevel,
    _pad_episodes,
)
from torchrl_pcm.data.info import DatasetInfo
from torchrl_pcm.data.stats import DatasetStats, compute_stats_chunked
from torchrl_pcm.data.validation import validate_transitions

__all__ = ["BLOCK_ROWS", "MemmapTrajectoryDataset"]

#: rows per block of the passes over the whole dataset (about 7 MB of a Hopper dataset's fields)
BLOCK_ROWS = 1 << 16


class MemmapTrajectoryDataset(TrajectoryDataset):
    """A saved :class:`~torchrl_pcm.data.TrajectoryDataset` whose tensors stay on disk, memory-mapped.

    Opening checks what :meth:`TrajectoryDataset.load` checks (every file's size and SHA-256,
    and the validation rules, block by block) without holding the data in memory. The dataset
    then behaves as the in-memory one: the same episodes, bounds, statistics (computed in
    blocks; equal to the in-memory ones for data of one block, else up to float64 rounding),
    splits and :func:`~torchrl_pcm.training.data_fingerprint`, so
    :class:`~torchrl_pcm.training.WorldModelTrainer` trains on either with the same results
    and a checkpoint of one resumes with the other. The trainer gathers only each batch's
    episodes from a memory-mapped dataset instead of padding the whole dataset in memory.

    What still reads everything into memory, for data that fits: :attr:`data` of a subset
    (a whole dataset's is the mapped tensors themselves), :attr:`padded` and
    :meth:`episodes` without indices.

    Args:
        directory: a directory written by :meth:`TrajectoryDataset.save` or
            :class:`~torchrl_pcm.data.writer.DatasetWriter` (the files must be little-endian,
            as they are written).

    Raises:
        FileNotFoundError, ValueError: as :meth:`TrajectoryDataset.load`; also a file whose
            rows are not in the canonical form ``save`` writes (load it without ``mmap`` and save
            it again).

    Examples:
        >>> import tempfile
        >>> from tensordict import TensorDict
        >>> from torchrl_pcm.data import DatasetInfo
        >>> n = 6
        >>> td = TensorDict({"observation": torch.randn(n, 3), "action": torch.randn(n, 1),
        ...     "next": {"observation": torch.randn(n, 3), "reward": torch.randn(n, 1),
        ...              "done": torch.tensor([[False], [True], [False], [False], [False], [True]])}}, [n])
        >>> path = TrajectoryDataset(td, info=DatasetInfo(env_id="Hopper-v5")).save(tempfile.mkdtemp() + "/d")
        >>> ds = TrajectoryDataset.load(path, mmap=True)
        >>> ds
        MemmapTrajectoryDataset(transitions=6, episodes=2, obs_dim=3, act_dim=1, env_id='Hopper-v5')
        >>> ds.episodes([1])["observation"].shape, torch.equal(ds.episodes([1])["observation"][0], td["observation"][2:])
        (torch.Size([1, 4, 3]), True)
        >>> train, holdout = ds.split(0.5, seed=0)  # views: no rows are copied
        >>> type(train).__name__, train.num_episodes + holdout.num_episodes
        ('MemmapTrajectoryDataset', 2)
    """

    def __init__(self, directory: str | os.PathLike):
        from torchrl_pcm.data.storage import (
            _FIELDS,
            _check_counts,
            _field_path,
            _read_meta,
        )

        if sys.byteorder != "little":  # pragma: no cover - the files are little-endian
            raise ValueError(f"{directory}: memory-mapped loading needs a little-endian machine; "
                             "load without mmap")
        root = Path(directory)
        meta, fields, by_name = _read_meta(root)
        n = meta["num_transitions"]
        store = TensorDict({}, batch_size=[n])
        self._files, self._maps = {}, []
        for name, key in by_name.items():
            path = _field_path(root, name, fields[name], key, meta)  # sizes and hashes checked
            shape, dtype = fields[name]["shape"], np.dtype(_FIELDS[key][0]).newbyteorder("<")
            with open(path, "rb") as f:  # the map outlives the file object
                mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_COPY)
            self._maps.append(mapped)
            store.set(key, torch.from_numpy(np.frombuffer(mapped, dtype=dtype)).view(shape))
            self._files[key] = (path, dtype, tuple(shape[1:]))
        self.root = root
        self.info = DatasetInfo.from_dict(meta["info"])
        self._store = store
        self._data = None  # never the rows in memory: every view goes through the files
        self._padded = None
        self._stats: DatasetStats | None = None
        self._file_starts, self._lengths = self._scan(n)
        self._whole = True  # this view is every episode of the files, in order
        self._check_rows()
        _check_counts(root, meta, self)
        if self.info.env_id is None:
            warnings.warn(_NO_ENV_ID, UserWarning, stacklevel=_caller_stacklevel())

    # ------------------------------------------------------------------ reading blocks
    def _read(self, key, start: int, stop: int) -> torch.Tensor:
        """Rows ``start:stop`` of one field, read from its file (not through the map)."""
        path, dtype, row_shape = self._files[key]
        per_row = int(np.prod(row_shape))
        with open(path, "rb") as f:
            f.seek(start * per_row * dtype.itemsize)
            array = np.fromfile(f, dtype=dtype, count=(stop - start) * per_row)
        return torch.from_numpy(array.astype(dtype.newbyteorder("="), copy=False)).reshape(stop - start, *row_shape)

    def _read_rows(self, key, rows: torch.Tensor) -> torch.Tensor:
        """Scattered rows of one field, each read from its file: gathering them through the map
        would map far more than the rows (the kernel maps the pages around each fault)."""
        path, dtype, row_shape = self._files[key]
        size = int(np.prod(row_shape)) * dtype.itemsize
        raw = bytearray(len(rows) * size)
        with open(path, "rb", buffering=0) as f:
            for i, row in enumerate(rows.tolist()):
                raw[i * size:(i + 1) * size] = os.pread(f.fileno(), size, row * size)
        array = np.frombuffer(raw, dtype=dtype).astype(dtype.newbyteorder("="))
        return torch.from_numpy(array).reshape(len(rows), *row_shape)

    def _ranges(self, block_rows: int | None = None):
        """File row ranges ``(start, stop)`` of this view's episodes: contiguous episodes merged,
        cut at episode ends into blocks of at most ``block_rows`` (or one longer episode)."""
        block_rows = block_rows or BLOCK_ROWS
        start = stop = None
        for s, n in zip(self._file_starts.tolist(), self._lengths.tolist()):
            if start is not None and s == stop and stop + n - start <= block_rows:
                stop += n
                continue
            if start is not None:
                yield start, stop
            start, stop = s, s + n
        if start is not None:
            yield start, stop

    def _row_blocks(self, block_rows: int | None = None):
        for start, stop in self._ranges(block_rows):
            block = TensorDict({}, batch_size=[stop - start])
            for key in self._files:
                block.set(key, self._read(key, start, stop))
            yield block

    def _field_keys(self) -> list:
        return list(self._files)

    def _field_blocks(self, key, block_rows: int | None = None):
        for start, stop in self._ranges(block_rows):
            yield self._read(key, start, stop)

    def _scan(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Episode starts and lengths from the ``episode`` field, read block by block."""
        starts, previous = [], None
        for start in range(0, n, BLOCK_ROWS):
            ep = self._read("episode", start, min(start + BLOCK_ROWS, n))
            change = torch.ones(len(ep), dtype=torch.bool)
            change[1:] = ep[1:] != ep[:-1]
            if previous is not None and int(ep[0]) == previous:
                change[0] = False
            starts.append(change.nonzero().flatten() + start)
            previous = int(ep[-1])
        starts = torch.cat(starts)
        return starts, torch.diff(torch.cat([starts, torch.tensor([n])]))

    def _check_rows(self) -> None:
        """Every block of whole episodes is in the form validation gives (what ``save`` writes)."""
        previous = None
        for block in self._row_blocks():
            try:
                valid = validate_transitions(block)
            except ValueError as err:
                raise ValueError(f"{self.root}: {err}") from err
            for key in self._files:
                if not torch.equal(valid.get(key), block.get(key)):
                    raise ValueError(
                        f"{self.root}: field {key!r} is not in the canonical form TrajectoryDataset.save "
                        "writes (episodes grouped in order of their ids, flags consistent); load it "
                        "without mmap=True and save it again"
                    )
            first = int(block.get("episode")[0])
            if previous is not None and first <= previous:
                raise ValueError(f"{self.root}: episode {first} follows episode {previous}; a saved "
                                 "dataset holds its episodes in increasing order of their ids")
            previous = int(block.get("episode")[-1])

    # ------------------------------------------------------------------ views
    def _view(self, file_starts: torch.Tensor, lengths: torch.Tensor, whole: bool) -> MemmapTrajectoryDataset:
        new = object.__new__(type(self))
        new.__dict__.update({k: v for k, v in self.__dict__.items() if k != "_bounds_cache"})
        new.info = dataclasses.replace(self.info)
        new._file_starts, new._lengths, new._whole = file_starts, lengths, whole
        new._padded = None
        new._stats = None
        return new


    def _rows(self, episode_indices: torch.Tensor) -> torch.Tensor:
        """File rows of the given episodes, end to end."""
        starts, lengths = self._file_starts[episode_indices], self._lengths[episode_indices]
        if len(lengths) == 0:
            return torch.zeros(0, dtype=torch.long)
        offsets = torch.repeat_interleave(starts - (torch.cumsum(lengths, 0) - lengths), lengths)
        return torch.arange(int(lengths.sum())) + offsets

    @property
    def data(self) -> TensorDict:
        """The flat transitions ``[N]``: the mapped tensors for a whole dataset; a subset's rows
        are gathered into memory.

        The mapped tensors are for reading: a write stays private to this process and is
        dropped when a gather of :meth:`episodes` releases the pages.
        """
        if self._whole:
            return self._store
        return self._store[self._rows(torch.arange(self.num_episodes))]

    def __len__(self) -> int:
        return int(self._lengths.sum())

    def __repr__(self) -> str:
        return "Memmap" + super().__repr__()

    @property
    def obs_dim(self) -> int:
        return self._store.get("observation").shape[-1]

    @property
    def act_dim(self) -> int:
        return self._store.get("action").shape[-1]

    def _bounds(self):
        if not hasattr(self, "_bounds_cache"):
            starts = torch.cumsum(self._lengths, 0) - self._lengths  # rows of this view, end to end
            self._bounds_cache = (starts, self._lengths)
        return self._bounds_cache

    @property
    def episode_ids(self) -> torch.Tensor:
        return self._read_rows("episode", self._file_starts)

    @property
    def episode_policy_ids(self) -> torch.Tensor:
        return self._read_rows("policy_id", self._file_starts)

    @property
    def initial_observations(self) -> torch.Tensor:
        return self._read_rows("observation", self._file_starts)

    def compute_stats(self, eps: float = 1e-6) -> DatasetStats:
        """Statistics over this dataset, computed block by block from the files."""
        return compute_stats_chunked(self._row_blocks(), eps)

    def subset(self, episode_indices) -> MemmapTrajectoryDataset:
        """A view of the given episodes (indices into ``0 .. num_episodes - 1``): no rows are read."""
        idx = torch.as_tensor(episode_indices, dtype=torch.long).flatten()
        if idx.numel() == 0:
            raise ValueError("subset needs at least one episode index")
        if idx.min() < 0 or idx.max() >= self.num_episodes:
            raise IndexError(f"episode indices must lie in [0, {self.num_episodes}), got {idx.tolist()}")
        whole = self._whole and torch.equal(idx, torch.arange(self.num_episodes))
        return self._view(self._file_starts[idx], self._lengths[idx], whole)

    # ------------------------------------------------------------------ padded episodes
    @property
    def padded(self) -> TensorDict:
        """All episodes padded to the longest, ``[E, Tmax]``, gathered into memory (not kept)."""
        return self.episodes(torch.arange(self.num_episodes))

    def episodes(self, indices=None, length: int | None = None) -> TensorDict:
        """Episodes as a ``[B, T]`` TensorDict, gathered from the files: only these episodes are read.

        Args:
            indices: episode indices (default: all, in memory).
            length: ``T`` (default: the longest of these episodes); at least that longest.
        """
        if indices is None:
            indices = torch.arange(self.num_episodes)
        idx = torch.as_tensor(indices, dtype=torch.long).flatten()
        E = self.num_episodes
        if idx.numel() and (idx.min() < -E or idx.max() >= E):
            raise IndexError(f"episode indices must lie in [0, {E}), got {idx.tolist()}")
        idx = idx % max(E, 1)
        lengths = self._lengths[idx]
        if length is None:
            length = int(lengths.max()) if idx.numel() else 0
        batch = _pad_episodes(self._store[self._rows(idx)], lengths, idx, length)
        self._release()
        return batch

    def _release(self) -> None:
        """Unmap the pages the last gather touched from this process (they stay in the page cache)."""
        for mapped in self._maps:
            mapped.madvise(mmap.MADV_DONTNEED)
