"""Real environments: TorchRL envs over gymnasium ids, with float32 observations.

:func:`make_env` is the one way the package builds a real env (data collection, ground truth,
MPC, start states). Batched envs are gymnasium ``SyncVectorEnv``\\ s with auto-reset disabled,
so the caller resets finished rows with their own seeds and no episode ever sees auto-reset
garbage.

Envs are built with TorchRL's gymnasium backend and without ever importing the legacy ``gym``
package (installed alongside, e.g. for d3rlpy), whose import prints an "unmaintained" banner
(:func:`_gymnasium_only`).
"""

from __future__ import annotations

import contextlib
import sys

import torch

__all__ = ["check_model_matches_env", "env_action_bounds", "make_env"]


def env_action_bounds(env_id: str) -> tuple[list[float], list[float]]:
    """``(low, high)`` of a gymnasium env's 1-D Box action space, as lists of floats.

    Examples:
        >>> low, high = env_action_bounds("Hopper-v5")
        >>> low, high
        ([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0])
    """
    import gymnasium as gym

    try:
        env = gym.make(env_id)
    except Exception as err:  # noqa: BLE001 - name the env in the message
        raise ValueError(f"cannot make env {env_id!r} to find its action bounds: {err}") from err
    try:
        space = env.action_space
    finally:
        env.close()
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"env {env_id!r}: expected a 1-D Box action space, got {space}")
    return [float(x) for x in space.low], [float(x) for x in space.high]


def _float32_obs(env):
    """Cast a gymnasium env's Box observations to float32 at the gymnasium boundary.

    Cheaper than a TorchRL ``DoubleToFloat`` transform on the batched env (one transform call
    less per step) and the same float32 values.
    """
    import gymnasium as gym
    import numpy as np

    space = env.observation_space
    if not isinstance(space, gym.spaces.Box) or space.dtype == np.float32:
        return env
    low = space.low.astype(np.float32)
    high = space.high.astype(np.float32)
    return gym.wrappers.TransformObservation(
        env, lambda o: np.asarray(o, dtype=np.float32), gym.spaces.Box(low, high, space.shape, np.float32)
    )


@contextlib.contextmanager
def _gymnasium_only():
    """Build TorchRL gym envs with the gymnasium backend, the legacy ``gym`` left unimported.

    ``set_gym_backend("gymnasium")`` picks TorchRL's gymnasium code paths, but two imports made
    while a ``GymWrapper`` is built would still import ``gym`` when it is installed:
    ``torchrl.envs.libs.utils`` (its pixel wrapper prefers ``gym``) and, through TorchRL's
    batch check, ``stable_baselines3`` (``patch_gym`` tries ``import gym``). Both fall back to
    gymnasium on ``ImportError``, so while the env is built ``sys.modules["gym"]`` is ``None``
    (Python's way to make an import fail) unless ``gym`` was imported already; the entry is
    removed afterwards, so a later ``import gym`` by the user works as usual.
    """
    from torchrl.envs.libs.gym import set_gym_backend

    block = "gym" not in sys.modules
    if block:
        sys.modules["gym"] = None
    try:
        with set_gym_backend("gymnasium"):
            yield
    finally:
        if block and sys.modules.get("gym", 0) is None:
            del sys.modules["gym"]


def _vector_env(env_id: str, num_envs: int, device):
    """Batched TorchRL env over a ``SyncVectorEnv`` with auto-reset disabled, float32 obs."""
    import gymnasium as gym
    from torchrl.envs import GymWrapper

    venv = gym.vector.SyncVectorEnv(
        [lambda: _float32_obs(gym.make(env_id)) for _ in range(num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
    )
    with _gymnasium_only():
        return GymWrapper(venv, device=device)


def make_env(env_id: str, num_envs: int = 1, device: str | torch.device = "cpu", seed: int | None = None):
    """A TorchRL env for a gymnasium id, with float32 observations.

    ``num_envs == 1`` gives ``GymEnv(env_id)`` + ``DoubleToFloat`` (batch size ``[]``);
    ``num_envs > 1`` gives a vectorised env (batch size ``[num_envs]``) over a gymnasium
    ``SyncVectorEnv`` with auto-reset disabled (observations cast to float32 inside each
    gymnasium env): reset finished rows yourself with a ``"_reset"``
    mask (``env.reset(td, seed=[...])`` seeds each row).

    Args:
        env_id: a registered gymnasium id, e.g. ``"Hopper-v5"``.
        num_envs: number of environments stepped together.
        device: device of the TorchRL tensors.
        seed: if given, passed to ``env.set_seed`` (rows get ``seed, seed + 1, ...``).

    Examples:
        >>> env = make_env("Pendulum-v1", num_envs=2)
        >>> env.reset()["observation"].dtype, env.batch_size
        (torch.float32, torch.Size([2]))
    """
    from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if num_envs == 1:
        with _gymnasium_only():
            env = TransformedEnv(GymEnv(env_id, device=device), DoubleToFloat())
    else:
        env = _vector_env(env_id, num_envs, device)
    if seed is not None:
        env.set_seed(int(seed))
    return env


def check_model_matches_env(model, env_id: str, source: str = "the model") -> None:
    """Raise a ``ValueError`` naming both sides when ``model`` cannot run on ``env_id``.

    The model's recorded task (``model.env_id``) must equal ``env_id`` when it has one, and its
    observation and action sizes must match the env's spaces.

    Examples:
        >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
        >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=11, act_dim=3))
        >>> check_model_matches_env(model, "Hopper-v5")  # fine: no error
        >>> try:
        ...     check_model_matches_env(model, "HalfCheetah-v5")
        ... except ValueError as err:
        ...     print(str(err)[:60])
        the model has 11 observation and 3 action dimensions, but Ha
    """
    import gymnasium as gym

    recorded = getattr(model, "env_id", None)
    if recorded is not None and recorded != env_id:
        raise ValueError(f"{source} was trained on {recorded}, not {env_id}; pass --env {recorded} "
                         "or a model of this task")
    try:
        env = gym.make(env_id)
    except Exception as err:  # noqa: BLE001 - name the env in the message
        raise ValueError(f"cannot make env {env_id!r}: {err}") from err
    try:
        obs_dim = int(env.observation_space.shape[0])
        act_dim = int(env.action_space.shape[0])
    finally:
        env.close()
    if (model.obs_dim, model.act_dim) != (obs_dim, act_dim):
        raise ValueError(
            f"{source} has {model.obs_dim} observation and {model.act_dim} action dimensions, but "
            f"{env_id} has {obs_dim} and {act_dim}"
        )
