"""How far states lie from a dataset's states: whether a model's rollouts stay where it was trained.

A model's estimate of a policy is only as good as its predictions on the states the policy
visits. Where those lie far from every state of the training data the model extrapolates, and
neither a rollout interval nor an ensemble's spread says so when the members extrapolate alike.
:class:`StateSupport` measures the distance from states (real, or imagined in a model) to the
nearest state of the data, in units of the data's per-dimension standard deviation, and
:meth:`StateSupport.heldout_distance` gives a yardstick: how far the data's own episodes lie
from the rest of the data; :meth:`StateSupport.heldout_policy_distances` the one for OPE: how far
each behaviour policy's states lie from the other policies' (a new policy is not a new episode of
a known one). :func:`~torchrl_pcm.evaluate` with ``support=`` reports, per policy,
the median distance of its imagined states (``ValueEstimate.support_distance``).
"""

from __future__ import annotations

import statistics
from collections.abc import Mapping, Sequence

import torch

__all__ = ["StateSupport", "policy_yardstick"]

_CHUNK_ELEMENTS = 1 << 24  # query rows x reference rows per distance matrix: 64 MiB of float32


class StateSupport:
    """The states of a dataset, as a reference to measure other states against.

    Args:
        states: the data's states, ``[..., obs_dim]`` (e.g. ``dataset.data["observation"]``).
        episodes: optional episode index per state (same leading shape), for
            :meth:`heldout_distance`.
        policies: optional behaviour-policy index per state, for :meth:`heldout_policy_distances`.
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
                 policies: torch.Tensor | None = None, max_reference: int = 200_000, seed: int = 0):
        states = torch.as_tensor(states).detach().float().cpu()
        if states.ndim < 2 or states.shape[0] == 0:
            raise ValueError(f"states must be a non-empty [N, obs_dim] tensor, got shape {list(states.shape)}")
        states = states.reshape(-1, states.shape[-1])
        if not bool(torch.isfinite(states).all()):
            raise ValueError("states hold non-finite values (NaN/inf)")
        episodes, policies = (self._per_state(ids, label, states.shape[0])
                              for ids, label in ((episodes, "episodes"), (policies, "policies")))
        # a constant dimension carries no distance: a unit floor keeps it from dividing by zero
        std = states.std(0) if states.shape[0] > 1 else torch.zeros(states.shape[-1])
        self.scale = torch.where(std > 1e-6, std, torch.ones_like(std))
        self._states, self._episodes, self._policies = states, episodes, policies
        self.reference = states[self._subset(torch.arange(states.shape[0]), max_reference, seed)] / self.scale
        self.max_reference, self.seed = max_reference, seed

    @classmethod
    def from_dataset(cls, dataset, **kwargs) -> StateSupport:
        """The support of a :class:`~torchrl_pcm.data.TrajectoryDataset`'s observations, with its
        episode and policy indices (so both yardsticks work)."""
        return cls(dataset.data["observation"], dataset.data["episode"], policies=dataset.data["policy_id"], **kwargs)

    @property
    def policy_count(self) -> int:
        """How many behaviour policies the states come from (0: not given)."""
        return 0 if self._policies is None else int(self._policies.unique().numel())

    @staticmethod
    def _per_state(ids, label: str, count: int) -> torch.Tensor | None:
        if ids is None:
            return None
        ids = torch.as_tensor(ids).reshape(-1).cpu()
        if ids.numel() != count:
            raise ValueError(f"{label} must give one index per state ({count}), got {ids.numel()}")
        return ids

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
        """A yardstick: the median distance of some episodes' states to the rest of the data (the
        reference without them). New episodes of the data's own policies lie about this far.

        Args:
            episodes: how many episodes to hold out, chosen at random (at most all but one), or
                the episode indices themselves (e.g. a training run's latest).
            seed: seeds the choice and the states measured.
        """
        if self._episodes is None:
            raise ValueError("heldout_distance needs the episode of each state (StateSupport(states, episodes))")
        return self._heldout(self._episodes, episodes, "episodes", seed)

    def heldout_policy_distances(self, policies: int = 8, seed: int = 0) -> dict[int, float]:
        """The yardstick for a policy the data has not seen: ``{policy index: distance}``, the
        median distance of each behaviour policy's states to the other policies' states, for
        ``policies`` of them chosen at random (all, if fewer), one held out at a time. A target
        policy no further than these is as near the data as its own policies are to each other.

        Examples:
            >>> support = StateSupport(torch.tensor([[0.0], [0.1], [1.0], [1.1]]),
            ...                        policies=torch.tensor([0, 0, 1, 1]))
            >>> {p: round(d, 2) for p, d in support.heldout_policy_distances().items()}  # 0.9 / std 0.58
            {0: 1.55, 1: 1.55}
        """
        if self._policies is None:
            raise ValueError("heldout_policy_distances needs the policy of each state "
                             "(StateSupport(states, policies=...))")
        chosen = self._subset(self._policies.unique(), policies, seed)
        return {int(p): self._heldout(self._policies, [int(p)], "policies", seed) for p in chosen.sort().values}

    def _heldout(self, groups: torch.Tensor, held: int | Sequence[int], label: str, seed: int) -> float:
        """The median distance of the ``held`` groups' states (a count at random, or ids) to the rest's."""
        ids = groups.unique()
        if len(ids) < 2:
            raise ValueError(f"holding out {label} needs at least 2 of them, the data has {len(ids)}")
        if isinstance(held, int):
            held = ids[torch.randperm(len(ids), generator=torch.Generator().manual_seed(seed))[:min(held, len(ids) - 1)]]
        else:
            held = torch.as_tensor(list(held), dtype=ids.dtype)
            if not bool(torch.isin(held, ids).all()) or bool(torch.isin(ids, held).all()):
                raise ValueError(f"{label} to hold out must be some, not all, of the data's {len(ids)} {label}")
        inside = torch.isin(groups, held)
        # subsets of row indices first: a memory-mapped dataset is read only where needed
        rest = self._states[self._subset(torch.nonzero(~inside).squeeze(-1), self.max_reference, self.seed)]
        query = self._states[self._subset(torch.nonzero(inside).squeeze(-1), 4096, seed)]
        return float(self._distances(query, rest / self.scale).median())


def policy_yardstick(distances: Mapping[object, float]) -> float:
    """The one number of :meth:`StateSupport.heldout_policy_distances` (keyed by index or name):
    the median over the held-out behaviour policies.

    Examples:
        >>> policy_yardstick({"a": 0.6, "b": 0.9, "c": 1.5})
        0.9
    """
    if not distances:
        raise ValueError("policy_yardstick needs the distance of at least one held-out policy")
    return float(statistics.median(distances.values()))
