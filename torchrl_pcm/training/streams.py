"""Batches made of independent episode streams (``TrainingConfig(batch_composition="streams")``).

Each row of a batch is a stream: it holds one episode (padded to the dataset's longest) and a
position in it, reads the chunk at that position at every update, and moves to a fresh random
episode once its episode is read to the end (the trainer draws it). A row at position 0 starts an
episode: the chunk marks it with ``"is_init"`` and :class:`~torchrl_pcm.PCMLoss` starts its
encoder from the initial state there, so z_t always depends on the whole history from the
episode's start, as with whole-episode batches.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_pcm.keys import MASK
    >>> episodes = TensorDict({"observation": torch.arange(10.).reshape(2, 5, 1),
    ...                        MASK: torch.tensor([[True] * 5, [True] * 3 + [False] * 2])}, [2, 5])
    >>> chunk = stream_chunk(episodes, torch.tensor([4, 0]), chunk_len=2)
    >>> chunk["observation"].squeeze(-1).tolist(), chunk[MASK].tolist(), chunk["is_init"].tolist()
    ([[4.0, 4.0], [5.0, 6.0]], [[True, False], [True, True]], [[False, False], [True, False]])
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_pcm.keys import IS_INIT, MASK

__all__ = ["burn_in_state", "start_positions", "stream_chunk"]


def stream_chunk(episodes: TensorDictBase, positions: torch.Tensor, chunk_len: int) -> TensorDictBase:
    """Each stream's ``chunk_len`` steps from its position: ``episodes`` ``[*S, T]``, ``positions`` ``[*S]``.

    Steps past the end of the padded episode repeat its last step, masked out.
    """
    T = episodes.shape[-1]
    steps = positions.unsqueeze(-1) + torch.arange(chunk_len, device=positions.device)
    chunk = torch.gather(episodes, episodes.ndim - 1, steps.clamp(max=T - 1))
    chunk.set(MASK, chunk.get(MASK) & (steps < T))
    chunk.set(IS_INIT, steps == 0)
    return chunk


def start_positions(lengths: torch.Tensor, chunk_len: int, generator: torch.Generator) -> torch.Tensor:
    """A random chunk boundary inside each episode (``lengths`` ``[*S]``): where the streams begin,
    so that they end their episodes at different updates even when every episode is as long."""
    chunks = (lengths + chunk_len - 1) // chunk_len
    return (torch.rand(lengths.shape, generator=generator) * chunks.cpu()).long().to(lengths.device) * chunk_len


@torch.no_grad()
def burn_in_state(model, episodes: TensorDictBase, positions: torch.Tensor, chunk_len: int):
    """The encoder state of every stream at its position, from its episode's start (``None`` for PAM).

    One encoder pass per chunk up to the furthest position; a stream keeps the state reached at
    its own position. Streams at position 0 get the initial state.
    """
    if not model.policy_conditioned:
        return None
    batch = episodes.shape[:-1]
    state = model.initial_state(batch)
    for c in range(int(positions.max()) // chunk_len):
        chunk = episodes[..., c * chunk_len:(c + 1) * chunk_len]
        _, after = model.sequence(chunk.get("observation"), chunk.get("action"), state)
        state = torch.where(positions > c * chunk_len, after, state)
    return state
