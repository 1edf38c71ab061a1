"""The time feature of policies trained with RL-Zoo's ``TimeFeatureWrapper``.

Such a policy sees ``concat(observation, [1 - t / max_steps])``, where ``t`` counts the steps
since the episode's reset (0 at the first observation). Here ``t`` is the TorchRL key
``"step_count"`` (int64 ``[*B, 1]``, what :class:`torchrl.envs.StepCounter` writes), so a
time-feature policy's ``in_keys`` are ``["observation", "step_count"]``.
"""

from __future__ import annotations

import torch

from torchrl_pcm.keys import STEP_COUNT

__all__ = ["append_time_feature", "check_max_steps"]


def check_max_steps(max_steps, where: str = "time_feature") -> int:
    """``max_steps`` as a positive int, or a ``ValueError`` naming ``where``.

    Examples:
        >>> check_max_steps(1000)
        1000
    """
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, float)) or max_steps <= 0 \
            or int(max_steps) != max_steps:
        raise ValueError(f"{where}: max_steps must be a positive integer, got {max_steps!r}")
    return int(max_steps)


def append_time_feature(observation: torch.Tensor, step_count: torch.Tensor | None,
                        max_steps: int) -> torch.Tensor:
    """``concat(observation, [1 - step_count / max_steps])`` in the observation's dtype.

    The feature is computed in float64 and then cast, as ``TimeFeatureWrapper`` does.

    Args:
        observation: ``[*B, obs_dim]``.
        step_count: steps since reset, ``[*B, 1]`` (or ``[*B]``); ``None`` raises a ``KeyError``
            that says to add ``torchrl.envs.StepCounter()`` to the env.
        max_steps: the wrapper's ``max_steps``.

    Examples:
        >>> append_time_feature(torch.zeros(2, 3), torch.tensor([[0], [250]]), 1000)[:, -1]
        tensor([1.0000, 0.7500])
    """
    if step_count is None:
        raise KeyError(
            f"this policy has a time feature (1 - t / {max_steps}) and reads the key "
            f"{STEP_COUNT!r} (steps since reset) from its input, which has none: add "
            f"torchrl.envs.StepCounter() to the env (TransformedEnv(env, StepCounter()))"
        )
    steps = torch.as_tensor(step_count, device=observation.device)
    if steps.shape == observation.shape[:-1]:
        steps = steps.unsqueeze(-1)
    feature = (1.0 - steps.to(torch.float64) / float(max_steps)).to(observation.dtype)
    feature = feature.expand(*observation.shape[:-1], 1)
    return torch.cat([observation, feature], dim=-1)
