"""DatasetStats: the normalisation statistics a world model is built with."""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterable, Mapping

import torch
from tensordict import TensorDictBase

from torchrl_pcm import keys

__all__ = ["DatasetStats", "compute_stats", "compute_stats_chunked"]


@dataclasses.dataclass
class DatasetStats:
    """Normalisation statistics of a dataset (float32 tensors, std floored at ``eps``).

    Attributes:
        obs_mean, obs_std: over every step's ``observation``.
        delta_mean, delta_std: of ``next_obs - obs`` over transitions with a valid next observation.
        reward_mean, reward_std: of ``("next", "reward")``, shape ``[1]``.
        obs_min, obs_max: elementwise range of every state in the data: ``observation`` and the
            valid ``("next", "observation")`` (which alone hold the terminal states).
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


def compute_stats(data: TensorDictBase, eps: float = 1e-6) -> DatasetStats:
    """Statistics of validated transitions ``[N]``, standard deviations floored at ``eps``.

    The deltas ``next_obs - obs`` count only transitions with ``("pcm", "valid_next")``.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.tensor([[0.0], [2.0]]), "next": {
        ...     "observation": torch.tensor([[1.0], [0.0]]), "reward": torch.ones(2, 1)},
        ...     "pcm": {"valid_next": torch.tensor([True, False])}}, [2])
        >>> s = compute_stats(td)
        >>> s.obs_mean.tolist(), s.delta_mean.tolist()
        ([1.0], [1.0])
    """
    obs = data.get(keys.OBSERVATION).double()
    valid = data.get(keys.VALID_NEXT)
    delta = (data.get(keys.NEXT_OBSERVATION).double() - obs)[valid]
    # the range every state in the data reaches: terminal states exist only as next observations
    # (a fallen Hopper), and an imagined state clamped to the observations' range alone could
    # never reach them, so a termination rule could not fire
    seen = torch.cat([obs, data.get(keys.NEXT_OBSERVATION).double()[valid]])
    rew = data.get(keys.REWARD).double()
    width = obs.shape[-1]

    def ms(x, width):
        if x.shape[0] == 0:
            return torch.zeros(width), torch.ones(width)
        std = x.std(0, unbiased=False) if x.shape[0] > 1 else torch.zeros(width, dtype=x.dtype)
        return x.mean(0).float(), std.clamp_min(eps).float()

    om, os_ = ms(obs, width)
    dm, ds = ms(delta, width)
    rm, rs = ms(rew, 1)
    return DatasetStats(
        obs_mean=om, obs_std=os_, delta_mean=dm, delta_std=ds, reward_mean=rm, reward_std=rs,
        obs_min=seen.min(0).values.float(), obs_max=seen.max(0).values.float(), eps=eps,
    )


class _Moments:
    """Count, mean and sum of squared deviations of rows, merged block by block (Chan et al.)."""

    def __init__(self, width: int):
        self.n, self.mean, self.m2 = 0, torch.zeros(width, dtype=torch.float64), torch.zeros(width, dtype=torch.float64)

    def add(self, x: torch.Tensor) -> None:
        nb = x.shape[0]
        if nb == 0:
            return
        mb = x.mean(0)
        m2b = (x - mb).pow(2).sum(0)
        n = self.n + nb
        delta = mb - self.mean
        self.mean = self.mean + delta * (nb / n)
        self.m2 = self.m2 + m2b + delta.pow(2) * (self.n * nb / n)
        self.n = n

    def mean_std(self, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
        if self.n == 0:
            return torch.zeros(len(self.mean)), torch.ones(len(self.mean))
        return self.mean.float(), (self.m2 / self.n).sqrt().clamp_min(eps).float()


def compute_stats_chunked(blocks: Iterable[TensorDictBase], eps: float = 1e-6) -> DatasetStats:
    """:func:`compute_stats` over rows that arrive in blocks, holding one block at a time.

    One block gives exactly :func:`compute_stats`'s result; several are merged in float64 (means
    and variances by Chan et al.'s pairwise update), equal to it up to float64 rounding before
    the cast to float32.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.randn(10, 2), "next": {
        ...     "observation": torch.randn(10, 2), "reward": torch.randn(10, 1)},
        ...     "pcm": {"valid_next": torch.ones(10, dtype=torch.bool)}}, [10])
        >>> whole, parts = compute_stats(td), compute_stats_chunked([td[:3], td[3:7], td[7:]])
        >>> all(torch.allclose(getattr(whole, f), getattr(parts, f)) for f in ("obs_std", "delta_mean"))
        True
    """
    blocks = iter(blocks)
    first = next(blocks, None)
    if first is None:
        raise ValueError("compute_stats_chunked needs at least one block of rows")
    second = next(blocks, None)
    if second is None:
        return compute_stats(first, eps)
    width = first.get(keys.OBSERVATION).shape[-1]
    obs_m, delta_m, rew_m = _Moments(width), _Moments(width), _Moments(1)
    low = torch.full((width,), float("inf"), dtype=torch.float64)
    high = torch.full((width,), float("-inf"), dtype=torch.float64)
    for block in itertools.chain((first, second), blocks):  # one block in memory at a time
        obs = block.get(keys.OBSERVATION).double()
        valid = block.get(keys.VALID_NEXT)
        nxt = block.get(keys.NEXT_OBSERVATION).double()
        obs_m.add(obs)
        delta_m.add((nxt - obs)[valid])
        rew_m.add(block.get(keys.REWARD).double())
        seen = torch.cat([obs, nxt[valid]])  # every state in the data, as compute_stats
        low, high = torch.minimum(low, seen.min(0).values), torch.maximum(high, seen.max(0).values)
    om, os_ = obs_m.mean_std(eps)
    dm, ds = delta_m.mean_std(eps)
    rm, rs = rew_m.mean_std(eps)
    return DatasetStats(
        obs_mean=om, obs_std=os_, delta_mean=dm, delta_std=ds, reward_mean=rm, reward_std=rs,
        obs_min=low.float(), obs_max=high.float(), eps=eps,
    )
