"""Where imagined episodes start: a pool of observations from a dataset, a tensor or a real env."""

from __future__ import annotations

import torch

__all__ = ["as_initial_observations", "observations_from_env"]


def as_initial_observations(initial_observations, obs_dim: int):
    """``(tensor [E, obs_dim] or None, env_id or None)`` from a tensor or a TrajectoryDataset.

    Examples:
        >>> obs, env_id = as_initial_observations(torch.zeros(4, 3), obs_dim=3)
        >>> obs.shape, env_id
        (torch.Size([4, 3]), None)
    """
    if initial_observations is None:
        return None, None
    env_id = None
    if hasattr(initial_observations, "initial_observations") and not isinstance(
        initial_observations, torch.Tensor
    ):
        info = getattr(initial_observations, "info", None)
        env_id = getattr(info, "env_id", None)
        initial_observations = initial_observations.initial_observations
    obs = torch.as_tensor(initial_observations, dtype=torch.float32)
    if obs.ndim != 2 or obs.shape[-1] != obs_dim or obs.shape[0] == 0:
        raise ValueError(
            f"initial_observations must have shape [E, {obs_dim}] with E >= 1 (the model's "
            f"obs_dim), got {list(obs.shape)}"
        )
    if not bool(torch.isfinite(obs).all()):
        raise ValueError("initial_observations contain NaN or inf values")
    return obs, env_id


def observations_from_env(env, num: int, seed: int = 0) -> torch.Tensor:
    """Initial observations ``[num, obs_dim]`` from ``num`` seeded resets of a real TorchRL env.

    The recipe for PCM rollouts that start where the simulator starts (as the paper's reference
    code did) instead of at dataset episode starts: pass the result as ``initial_observations``
    or as ``"observation"`` with ``set_state=True``.

    Args:
        env: a TorchRL env with batch size ``[]`` or ``[k]`` (e.g. ``torchrl_pcm.envs.make_env``).
        num: number of observations.
        seed: reset ``i`` of a batch-``[]`` env uses seed ``seed + i``.

    Examples:
        >>> from torchrl_pcm.envs import PCMEnv, make_env
        >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
        >>> starts = observations_from_env(make_env("Hopper-v5"), 10)
        >>> env = PCMEnv(PolicyConditionedWorldModel(WorldModelConfig(obs_dim=11, act_dim=3)),
        ...              starts, env_id="Hopper-v5")
        >>> starts.shape, env.termination
        (torch.Size([10, 11]), 'rule')
    """
    out = []
    count = 0
    i = 0
    while count < num:
        env.set_seed(int(seed) + i)
        obs = env.reset().get("observation").reshape(-1, env.observation_spec["observation"].shape[-1])
        out.append(obs.to(torch.float32))
        count += obs.shape[0]
        i += obs.shape[0]
    return torch.cat(out, 0)[:num].cpu()
