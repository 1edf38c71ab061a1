"""Ground truth: the Monte-Carlo value of a policy in the real env.

Episode ``i`` is reset with seed ``seed + TRUE_VALUE_SEED_OFFSET + i`` (see
:func:`true_value_seeds`), disjoint from the seeds :func:`~torchrl_pcm.data.collect` uses with
the same ``seed`` (for fewer than a million episodes), so a policy's true value is never
measured on the episodes of its own training data.
"""

from __future__ import annotations

import torch
from tqdm.auto import tqdm

from torchrl_pcm._deprecation import renamed_kwargs
from torchrl_pcm.data.collect import _DEFAULT_MAX_ENVS, _run_episodes
from torchrl_pcm.envs.factory import _vector_env
from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.evaluation.returns import discounted_return
from torchrl_pcm.keys import DEFAULT_GAMMA

__all__ = ["true_value", "true_value_seeds"]

#: Offset added to the reset seeds of :func:`true_value`, so they never meet ``collect``'s.
TRUE_VALUE_SEED_OFFSET = 1_000_000


def true_value_seeds(seed: int, num_episodes: int) -> list[int]:
    """Reset seeds :func:`true_value` uses for its ``num_episodes`` episodes.

    Examples:
        >>> true_value_seeds(0, 2)
        [1000000, 1000001]
    """
    return [int(seed) + TRUE_VALUE_SEED_OFFSET + i for i in range(num_episodes)]


@renamed_kwargs(episodes="num_episodes")
def true_value(
    env_id: str,
    policy,
    num_episodes: int,
    gamma: float = DEFAULT_GAMMA,
    max_steps: int = 1000,
    seed: int = 0,
    name: str | None = None,
    progress: bool = False,
    num_envs: int | None = None,
    device: str | torch.device = "cpu",
) -> ValueEstimate:
    """Monte-Carlo value of ``policy`` in the real env: mean of ``sum_t gamma^t r_t`` over episodes.

    Episode ``i`` is reset with seed ``seed + TRUE_VALUE_SEED_OFFSET + i`` (see
    :func:`true_value_seeds`), disjoint from ``collect``'s seeds for the same ``seed``. Actions
    are clipped to the env's bounds before each step, as in ``collect`` and in imagined steps.

    Args:
        env_id: gymnasium id.
        policy: module reading ``"observation"`` and writing ``"action"``.
        num_episodes: number of episodes (``episodes=`` is a deprecated alias).
        gamma: discount.
        max_steps: step limit per episode.
        seed: base seed.
        name: name in the result (default ``"policy"``).
        progress: tqdm bar over episodes.
        num_envs: envs stepped together (default ``min(num_episodes, 32)``).
        device: device of the env tensors.

    Returns:
        :class:`~torchrl_pcm.evaluation.ValueEstimate` with per-episode discounted and
        undiscounted returns and lengths.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> zero = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 1),
        ...                         in_keys=["observation"], out_keys=["action"])
        >>> est = true_value("Pendulum-v1", zero, num_episodes=2, max_steps=5)
        >>> est.lengths
        [5, 5]
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    B = int(num_envs or min(num_episodes, _DEFAULT_MAX_ENVS))
    env = _vector_env(env_id, B, device)
    pbar = tqdm(total=num_episodes, desc=f"true value {env_id}", unit="ep", disable=not progress)
    try:
        r = _run_episodes(env, policy, true_value_seeds(seed, num_episodes), max_steps, False, pbar)
    finally:
        pbar.close()
        env.close()
    # rows are grouped by episode, in step order: lay them out as [episodes, steps]
    ep, t = r["ep"], r["t"]
    lengths = torch.bincount(ep, minlength=num_episodes)
    reward = torch.zeros(num_episodes, int(lengths.max()), dtype=torch.float64)
    reward[ep, t] = r["reward"].reshape(-1).double()
    last = torch.zeros_like(reward, dtype=torch.bool)
    last[torch.arange(num_episodes), lengths - 1] = True
    disc, undisc, _ = discounted_return(reward, gamma, last)
    return ValueEstimate.from_returns(
        name or "policy", disc.numpy(), undisc.numpy(), lengths.numpy(), gamma=gamma, seed=seed
    )
