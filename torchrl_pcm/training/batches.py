"""The chunks a trainer learns from: which episodes, from which positions, with which carried state.

:class:`TrainingBatches` holds the training episodes and hands out one chunk of ``chunk_len``
steps per update, in one of two compositions (``TrainingConfig.batch_composition``):

- ``"streams"`` (default): each row is an episode stream that moves to a fresh random episode
  when its own is read to the end (:mod:`~torchrl_pcm.training.streams`);
- ``"episodes"``: ``batch_episodes`` random episodes read together from their first step, a new
  draw once the longest is read.

Either way the encoder state reached at the end of a chunk is carried, detached, into the next
(truncated BPTT). Ensembles draw ``[K, B]`` rows (member k's in row k, from its own bootstrap
pool with ``config.bootstrap``). With shard sampling across processes the episode indices and
positions are the whole batch's and each rank holds its own rows of the episodes.

Examples:
    >>> import torch
    >>> from torchrl_pcm.data import TrajectoryDataset, collect
    >>> from torchrl_pcm.policies import ZeroPolicy
    >>> from torchrl_pcm.training import TrainingConfig, build_model
    >>> data = TrajectoryDataset(collect("Hopper-v5", {"zero": ZeroPolicy(3)}, num_episodes=3,
    ...                                  max_steps=30, progress=False))
    >>> model = build_model(data, hidden_size=16, encoder_hidden_size=8, embedding_size=4,
    ...                     decoder_hidden_size=16)
    >>> batches = TrainingBatches(model, data, TrainingConfig(batch_episodes=2, chunk_len=10),
    ...                           torch.Generator().manual_seed(0))
    >>> chunk = batches.next_chunk()
    >>> chunk.shape, batches.positions.shape
    (torch.Size([2, 10]), torch.Size([2]))
    >>> batches.advance(state=None); bool((batches.positions % 10 == 0).all())
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_pcm.data.memmap import MemmapTrajectoryDataset
from torchrl_pcm.keys import MASK
from torchrl_pcm.training.streams import burn_in_state, start_positions, stream_chunk

__all__ = ["TrainingBatches"]


class TrainingBatches:
    """One chunk per update from ``train_set``, in the composition ``config.batch_composition``.

    An in-memory dataset is padded into one TensorDict once (:attr:`data`), so a batch is one
    index operation; a memory-mapped one is never held whole: each batch, and each episode a
    stream moves to, is gathered from the files, with the same values.

    Args:
        model: the world model being trained (its ensemble size, device, and encoder for the
            streams' burn-in).
        train_set: the training episodes, a :class:`~torchrl_pcm.data.TrajectoryDataset` or a
            :class:`~torchrl_pcm.data.memmap.MemmapTrajectoryDataset`.
        config: the trainer's :class:`~torchrl_pcm.training.TrainingConfig`.
        generator: draws the episodes (and the bootstrap pools); the trainer checkpoints it.
        dist: the :class:`~torchrl_pcm.training.distributed.DistributedContext`, or ``None``.

    Attributes:
        batch: the current batch's episodes (this rank's rows), or ``None`` before the first draw
            and, for whole episodes, once they are read.
        indices: their dataset indices, ``[B]`` or ``[K, B]`` (the whole batch's with shard sampling).
        positions: where the next chunk starts: an int (whole episodes) or one per row (streams).
        state: the encoder state carried into the next chunk (``None`` for PAM and fresh episodes).
    """

    def __init__(self, model, train_set, config, generator: torch.Generator, dist=None):
        self.model, self.config, self.generator, self.dist = model, config, generator, dist
        device = next(model.parameters()).device
        if isinstance(train_set, MemmapTrajectoryDataset):
            self.data, self._source = None, train_set
            self.lengths = train_set.episode_lengths.to(device)
        else:
            self.data, self._source = train_set.episodes(range(train_set.num_episodes)).to(device), None
            self.lengths = self.data.get(MASK).sum(-1)
        K, n = model.ensemble_size, len(self.lengths)
        # the episodes each member samples from: all of them, or its own bootstrap resample
        self.member_pools = (torch.randint(n, (K, n), generator=generator)
                             if config.bootstrap and K > 1 else None)
        self.batch: TensorDictBase | None = None
        self.indices: torch.Tensor | None = None
        self.positions: int | torch.Tensor = 0
        self.state: TensorDictBase | None = None

    @property
    def streams(self) -> bool:
        return self.config.batch_composition == "streams"

    @property
    def sharded(self) -> bool:
        """Across processes with shard sampling: indices and positions are the whole batch's."""
        return self.dist is not None and self.config.distributed_sampling == "shard"

    def draw(self) -> torch.Tensor:
        """Random training episodes: ``[B]``, or ``[K, B]`` (member k's in row k)."""
        K, n = self.model.ensemble_size, len(self.lengths)
        B = self.config.batch_episodes
        if self.dist is not None and not self.sharded:
            B = self.dist.share(B)  # this rank's share, from its own stream
        idx = torch.randint(n, (B,) if K == 1 else (K, B), generator=self.generator)
        if self.member_pools is not None:
            idx = self.member_pools.gather(1, idx)
        return idx.to(self.lengths.device)

    def next_chunk(self) -> TensorDictBase:
        """This update's chunk, with the carried encoder state at step 0 under ``"pcm"``."""
        L = self.config.chunk_len
        if self.batch is None:
            idx = self.draw()
            if self.streams:
                self.set(idx, start_positions(self.lengths[idx], L, self.generator))
                self.state = burn_in_state(self.model, self.batch, self.mine(self.positions), L)
            else:
                self.set(idx)
        if self.streams:
            chunk = stream_chunk(self.batch, self.mine(self.positions), L)
        else:
            chunk = self.batch[..., self.positions:self.positions + L]
        if self.state is not None:  # the loss reads the carried state at step 0 (a free view)
            chunk = chunk.clone(recurse=False)
            chunk.set("pcm", chunk.get("pcm").clone(recurse=False).update(
                self.state.unsqueeze(-1).expand(*chunk.shape)))
        return chunk

    def set(self, indices: torch.Tensor, positions: int | torch.Tensor = 0, state=None) -> None:
        """Make episodes ``indices`` the batch, cut to the longest (a checkpoint's, on resume).

        Streams: ``positions`` holds each stream's, and the episodes are padded to the longest
        training episode, so that any stream can take any episode next. With shard sampling,
        ``indices`` and ``state`` are the whole batch's and this rank keeps its share; every rank
        runs as many chunks as the batch's longest episode.
        """
        longest = int(self.lengths.max() if self.streams else self.lengths[indices].max())
        self.indices = indices
        if self.sharded:
            indices = self.dist.shard(indices)
            state = None if state is None else self.dist.shard(state)
        elif self.dist is not None:
            longest = int(self.dist.all_reduce(torch.tensor(longest), "max"))
        self.batch = self.gather(indices, longest)
        self.positions, self.state = positions, state

    def burn_in(self) -> None:
        """Compute every row's carried encoder state from its episode's start (after an encoder
        warm-up, which carries none)."""
        if self.batch is None:
            return
        positions = (self.mine(self.positions) if self.streams
                     else torch.full(self.batch.shape[:-1], self.positions, device=self.lengths.device))
        self.state = burn_in_state(self.model, self.batch, positions, self.config.chunk_len)

    def gather(self, indices: torch.Tensor, length: int) -> TensorDictBase:
        """Training episodes ``indices`` (any shape), padded or cut to ``length`` steps."""
        if self.data is not None:
            return self.data[indices][..., :length]
        flat = self._source.episodes(indices.flatten().cpu(), length=length)
        return flat.reshape(*indices.shape, length).to(self.lengths.device)

    def advance(self, state: TensorDictBase | None) -> None:
        """Carry ``state`` (the encoder's after this chunk) and move every stream on by a chunk (a
        finished one to a fresh episode), or the whole-episode batch."""
        self.state = state
        L = self.config.chunk_len
        if not self.streams:
            self.positions += L
            if self.positions >= self.batch.shape[-1]:
                self.batch = None
            return
        self.positions = self.positions + L
        done = self.positions >= self.lengths[self.indices]
        if bool(done.any()):
            self.indices = torch.where(done, self.draw(), self.indices)
            self.positions = torch.where(done, 0, self.positions)
            rows = self.mine(done).nonzero(as_tuple=True)
            self.batch[rows] = self.gather(self.mine(self.indices)[rows], self.batch.shape[-1])

    def mine(self, whole: torch.Tensor) -> torch.Tensor:
        """This rank's rows of a whole-batch tensor (shard sampling), else the tensor itself."""
        return self.dist.shard(whole) if self.sharded else whole
