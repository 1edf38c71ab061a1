"""How :mod:`torchrl_pcm.distributed` cuts an OPE over many policies into shards.

A shard is a run of consecutive policies that one worker evaluates as whole batches of
:func:`torchrl_pcm.evaluate`. Its size depends on the policies, rollouts and ensemble only, never
on the number of workers, so a rerun elsewhere (or a retried shard) batches every policy as before.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from torchrl_pcm.keys import OPE_MEMBER_SAMPLING

__all__ = ["SHARD_ROWS", "member_pass", "one_member_per_rollout", "policies_per_shard", "rows_per_policy"]

# rows of one shard's batched rollout by default: ~100 policies of 10 rollouts, about where
# evaluate's batching stops getting cheaper per policy on CPU (measured: 13.9 ms per policy at
# 125 policies, 17.8 ms at 25, tiny model, 50 steps)
SHARD_ROWS = 1024


def rows_per_policy(model, kwargs: Mapping) -> int:
    """Rows one policy takes in evaluate's batch of its chosen way: ``num_rollouts`` per member
    when each rollout follows one member, else ``num_rollouts`` rows that every member steps."""
    return int(kwargs.get("num_rollouts", 10)) * (model.ensemble_size if one_member_per_rollout(kwargs) else 1)


def one_member_per_rollout(kwargs: Mapping) -> bool:
    return kwargs.get("member_sampling", OPE_MEMBER_SAMPLING) == "trajectory"


def member_pass(model, kwargs: Mapping) -> int:
    """Members of the second pass evaluate makes for an ensemble stepped with ``"step"`` or
    ``"mean"`` (every member rolled out alone, for the interval), else 1 (no second pass)."""
    if model.ensemble_size > 1 and not one_member_per_rollout(kwargs) and kwargs.get("member_intervals", True):
        return model.ensemble_size
    return 1


def policies_per_shard(n: int, rows: int, kwargs: Mapping, requested: int | None, members: int = 1) -> int:
    """Policies per shard: at least 16 shards when there are enough policies, each at most one
    batched rollout of ``SHARD_ROWS`` (or ``max_batch_size``) rows. It depends on the policies
    and rows only, never on the number of workers, so a rerun on another cluster (or a retried
    shard) batches every policy as before and gives the same bits.

    ``members > 1``: evaluate's second pass rolls every member alone, ``members`` times the rows
    per policy in batches of the same size (``shard * rows``, the default ``max_batch_size``), so
    ``shard // members`` policies at a time. A shard larger than ``members`` is then a multiple
    of it: its second pass falls into whole batches, cut where a single-process evaluate with the
    same ``max_batch_size`` cuts them. A caller's own ``max_batch_size`` sets the batches itself;
    the size is not rounded then.

    Examples:
        >>> policies_per_shard(112, 10, {}, None), policies_per_shard(112, 10, {}, None, members=3)
        (7, 6)
    """
    if requested is not None:  # the caller's shard_size
        if isinstance(requested, bool) or not isinstance(requested, int) or requested < 1:
            raise ValueError(f"shard_size must be a positive int or None, got {requested!r}")
        return requested
    per_batch = max(1, int(kwargs.get("max_batch_size", SHARD_ROWS)) // max(rows, 1))
    size = max(1, min(math.ceil(n / 16), per_batch))
    if "max_batch_size" in kwargs or size <= members:
        return size
    return size - size % members
