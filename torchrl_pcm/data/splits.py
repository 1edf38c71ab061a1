"""Which episodes a training run holds out: random episodes, whole behaviour policies, or the latest."""

from __future__ import annotations

import torch

__all__ = ["HOLDOUT_SPLITS", "held_out_episodes"]

#: what :meth:`~torchrl_pcm.data.TrajectoryDataset.split` can hold out (its ``by=``)
HOLDOUT_SPLITS = ("episodes", "policies", "latest")


def held_out_episodes(policy_ids: torch.Tensor, holdout_fraction: float = 0.1, seed: int = 0,
                      by: str = "episodes") -> torch.Tensor:
    """The holdout of :meth:`~torchrl_pcm.data.TrajectoryDataset.split`: a bool mask ``[E]``.

    Args:
        policy_ids: each episode's ``policy_id`` ``[E]``, in the dataset's order.
        holdout_fraction, seed, by: as in ``split``.

    Examples:
        >>> held_out_episodes(torch.tensor([0, 0, 1, 1, 2]), 0.4, by="latest").tolist()
        [False, False, False, True, True]
        >>> held = held_out_episodes(torch.tensor([0, 0, 1, 1, 2]), 0.4, seed=0, by="policies")
        >>> sorted(set(torch.tensor([0, 0, 1, 1, 2])[held].tolist())) in ([0], [1], [0, 2], [1, 2])
        True
    """
    E = len(policy_ids)
    if E < 2:
        raise ValueError(f"split needs at least 2 episodes, the dataset has {E}")
    if not 0.0 < holdout_fraction < 1.0:
        raise ValueError(f"holdout_fraction must be in (0, 1), got {holdout_fraction}")
    if by not in HOLDOUT_SPLITS:
        raise ValueError(f"split(by=) must be one of {HOLDOUT_SPLITS}, got {by!r}")
    n_hold = min(max(round(E * holdout_fraction), 1), E - 1)
    generator = torch.Generator().manual_seed(int(seed))
    held = torch.zeros(E, dtype=torch.bool)
    if by == "episodes":
        held[torch.randperm(E, generator=generator)[:n_hold]] = True
        return held
    if by == "latest":
        held[E - n_hold:] = True
        return held
    policies = policy_ids.unique()
    if len(policies) < 2:
        raise ValueError(f"split(by='policies') needs episodes of at least 2 behaviour policies "
                         f"(policy_id), the dataset has {len(policies)}")
    policies = policies[torch.randperm(len(policies), generator=generator)]
    # random policies, each with all its episodes, until they reach n_hold; one is left to train on
    episodes_so_far = torch.cumsum((policy_ids[None, :] == policies[:, None]).sum(-1), 0)
    n_policies = min(int((episodes_so_far < n_hold).sum()) + 1, len(policies) - 1)
    return torch.isin(policy_ids, policies[:n_policies])
