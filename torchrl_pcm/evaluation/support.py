"""How far states lie from a dataset's states: whether a model's rollouts stay where it was trained.

A model's estimate of a policy is only as good as its predictions on the states the policy
visits. Where those lie far from every state of the training data the model extrapolates, and
neither a rollout interval nor an ensemble's spread says so when the members extrapolate alike.
:class:`StateSupport` measures the distance from states (real, or imagined in a model) to the
nearest state of the data, in units of the data's per-dimension standard deviation, and
:meth:`StateSupport.heldout_distance` gives the yardstick: how far the data's own episodes lie
from the rest of the data. :func:`~torchrl_pcm.evaluate` with ``support=`` reports, per policy,
the median distance of its imagined states (``ValueEstimate.support_distance``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["StateSupport"]

_CHUNK_ELEMENTS = 1 << 24  # query rows x reference rows per distance matrix: 64 MiB of float32


class StateSupport:
    """The states of a dataset, as a reference to measure other states against.

    Args:
        states: the data's states, ``[..., obs_dim]`` (e.g. ``dataset.data["observation"]``).
        episodes: optional episode index per state (same leading shape), for
            :meth:`heldout_distance`.
        max_reference: at most this many states are kept as the reference (a seeded random
            subset; the scale is always the whole data's).
        seed: seeds that subset.

    Examples:
        >>> support = StateSupport(torch.tensor([[0.0, 0.0], [2.0, 0.0], [0.0, 4.0]]))
        >>> support.scale.tolist()
        [1.154700517654419, 2.309401035308838]
        >>> [round(d, 3) for d in support.distances(torch.tensor([[2.0, 0.0], [2.0, 4.0]])).tolist()]
        [0.0, 1.732]
    """

    def __init__(self, states: torch.Tensor, episodes: torch.Tensor | None = None, *,
                 max_reference: int = 200_000, seed: int = 0):
        states = torch.as_tensor(states).detach().float().cpu()
        if states.ndim < 2 or states.shape[0] == 0:
            raise ValueError(f"states must be a non-empty [N, obs_dim] tensor, got shape {list(states.shape)}")
        states = states.reshape(-1, states.shape[-1])
        if not bool(torch.isfinite(states).all()):
            raise ValueError("states hold non-finite values (NaN/inf)")
        if episodes is not None:
            episodes = torch.as_tensor(episodes).reshape(-1).cpu()
            if episodes.numel() != states.shape[0]:
                raise ValueError(f"episodes must give one index per state ({states.shape[0]}), got {episodes.numel()}")
        # a constant dimension carries no distance: a unit floor keeps it from dividing by zero
        std = states.std(0) if states.shape[0] > 1 else torch.zeros(states.shape[-1])
        self.scale = torch.where(std > 1e-6, std, torch.ones_like(std))
        self._states, self._episodes = states, episodes
        self.reference = states[self._subset(torch.arange(states.shape[0]), max_reference, seed)] / self.scale
        self.max_reference, self.seed = max_reference, seed

    @classmethod
    def from_dataset(cls, dataset, **kwargs) -> StateSupport:
        """The support of a :class:`~torchrl_pcm.data.TrajectoryDataset`'s observations, with its
        episode index (so :meth:`heldout_distance` works)."""
        return cls(dataset.data["observation"], dataset.data["episode"], **kwargs)

    @staticmethod
    def _subset(rows: torch.Tensor, size: int, seed: int) -> torch.Tensor:
        """At most ``size`` of ``rows``, a seeded random choice (all of them, in order, if fewer)."""
        if rows.shape[0] <= size:
            return rows
        return rows[torch.randperm(rows.shape[0], generator=torch.Generator().manual_seed(seed))[:size]]

    def distances(self, states: torch.Tensor) -> torch.Tensor:
        """Distance from each state ``[..., obs_dim]`` to its nearest data state, in the data's
        standard deviations (shape ``[...]``)."""
        return self._distances(states, self.reference)

    def _distances(self, states: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        states = torch.as_tensor(states).detach().float().cpu()
        if states.shape[-1] != reference.shape[-1]:
            raise ValueError(f"states have {states.shape[-1]} dimensions, the data's {reference.shape[-1]}")
        flat = states.reshape(-1, states.shape[-1]) / self.scale
        rows = max(1, _CHUNK_ELEMENTS // reference.shape[0])
        # an empty query splits into one empty part, so no case of its own
        out = torch.cat([torch.cdist(part, reference).min(-1).values for part in flat.split(rows)])
        return out.reshape(states.shape[:-1])

    def median_distance(self, states: torch.Tensor, max_states: int = 1024, seed: int = 0) -> float:
        """The median of :meth:`distances` over the states (a seeded random ``max_states`` of them)."""
        flat = torch.as_tensor(states).reshape(-1, self.reference.shape[-1])
        if flat.shape[0] == 0:
            raise ValueError("no states to measure")
        return float(self.distances(self._subset(flat, max_states, seed)).median())

    def heldout_distance(self, episodes: int | Sequence[int] = 15, seed: int = 0) -> float:
        """The yardstick: the median distance of some episodes' states to the rest of the data
        (the reference without them). States of policies like the data's lie about this far; a
        policy's imagined states several times further are extrapolated.

        Args:
            episodes: how many episodes to hold out, chosen at random (at most all but one), or
                the episode indices themselves (e.g. a training run's latest).
            seed: seeds the choice and the states measured.
        """
        if self._episodes is None:
            raise ValueError("heldout_distance needs the episode of each state (StateSupport(states, episodes))")
        ids = self._episodes.unique()
        if len(ids) < 2:
            raise ValueError(f"heldout_distance needs at least 2 episodes, the data has {len(ids)}")
        if isinstance(episodes, int):
            order = torch.randperm(len(ids), generator=torch.Generator().manual_seed(seed))
            held = ids[order[:min(episodes, len(ids) - 1)]]
        else:
            held = torch.as_tensor(list(episodes), dtype=ids.dtype)
            if not bool(torch.isin(held, ids).all()) or bool(torch.isin(ids, held).all()):
                raise ValueError(f"episodes to hold out must be some, not all, of the data's {len(ids)} episodes")
        inside = torch.isin(self._episodes, held)
        # subsets of row indices first: a memory-mapped dataset is read only where needed
        rest = self._states[self._subset(torch.nonzero(~inside).squeeze(-1), self.max_reference, self.seed)]
        query = self._states[self._subset(torch.nonzero(inside).squeeze(-1), 4096, seed)]
        return float(self._distances(query, rest / self.scale).median())
