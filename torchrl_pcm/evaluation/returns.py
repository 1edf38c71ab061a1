"""The one implementation of a (discounted) return, used by OPE, ground truth and benchmarks, and
the behaviour policies' values it gives on a dataset."""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["behaviour_values", "discounted_return"]


def discounted_return(
    reward: torch.Tensor, gamma: float, done: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Returns of reward sequences ``[..., T]``, counting steps up to and including the first done.

    Args:
        reward: ``[..., T]`` (a trailing singleton reward dim is squeezed by the caller).
        gamma: discount, in ``[0, 1]``.
        done: optional bool ``[..., T]``; rewards after each row's first ``True`` are ignored
            (TorchRL may auto-reset finished rows; an absorbing row repeats its last step).

    Returns:
        ``(discounted [...], undiscounted [...], lengths [...] int64)`` in float64; ``lengths``
        counts the steps up to and including the first done (``T`` if none).

    Examples:
        >>> r = torch.ones(2, 4)
        >>> done = torch.tensor([[False, True, False, False], [False] * 4])
        >>> [x.tolist() for x in discounted_return(r, 0.5, done)]
        [[1.5, 1.875], [2.0, 4.0], [2, 4]]
    """
    if not 0.0 <= float(gamma) <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    reward = torch.as_tensor(reward).double()
    if done is None:
        mask = torch.ones_like(reward, dtype=torch.bool)
    else:
        done = torch.as_tensor(done, device=reward.device).bool().reshape(reward.shape)
        mask = (torch.cumsum(done.long(), -1) - done.long()) == 0
    steps = torch.arange(reward.shape[-1], dtype=torch.float64, device=reward.device)
    masked = torch.where(mask, reward, torch.zeros_like(reward))
    discount = torch.as_tensor(float(gamma), dtype=torch.float64) ** steps
    return (masked * discount).sum(-1), masked.sum(-1), mask.sum(-1)


def behaviour_values(dataset, gamma: float) -> dict[str, float]:
    """Per behaviour policy, the mean discounted return of its episodes in the data
    (a check of the value scale that needs no target information).

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_pcm.data import DatasetInfo, TrajectoryDataset
        >>> td = TensorDict({"observation": torch.zeros(3, 1), "action": torch.zeros(3, 1),
        ...     "next": {"observation": torch.zeros(3, 1), "reward": torch.ones(3, 1),
        ...              "done": torch.tensor([False, True, True])}}, [3])
        >>> behaviour_values(TrajectoryDataset(td, info=DatasetInfo(env_id="x", policy_names=["pi"])), 0.5)
        {'pi': 1.25}
    """
    padded = dataset.padded  # zeros after each episode's end
    disc = discounted_return(padded.get(("next", "reward")).squeeze(-1), gamma)[0]
    out: dict[str, list[float]] = {}
    for value, pid in zip(disc.tolist(), dataset.episode_policy_ids.tolist()):
        name = dataset.policy_names[pid] if pid < len(dataset.policy_names) else str(pid)
        out.setdefault(name, []).append(value)
    return {k: float(np.mean(v)) for k, v in out.items()}
