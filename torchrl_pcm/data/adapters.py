"""Format adapters: TorchRL replay buffers, D4RL and Minari layouts -> :class:`TrajectoryDataset`.

Each function is also a classmethod of :class:`~torchrl_pcm.data.TrajectoryDataset`
(``TrajectoryDataset.from_d4rl(td)`` and so on); they only reshape the input into the layout the
dataset validates, and mark the steps whose next observation is unknown with
``("pcm", "valid_next") = False`` so that no loss trains on them.
"""

from __future__ import annotations

import dataclasses
import warnings

import torch
from tensordict import TensorDictBase

from torchrl_pcm import keys
from torchrl_pcm.data.info import DatasetInfo
from torchrl_pcm.data.validation import MissingKeyError, as_flag

__all__ = ["from_d4rl", "from_minari", "from_replay_buffer"]


def _dataset_cls(cls):
    if cls is not None:
        return cls
    from torchrl_pcm.data.dataset import TrajectoryDataset

    return TrajectoryDataset


def _episode_ends(data: TensorDictBase) -> torch.Tensor | None:
    """``[N]`` bool: rows flagged done, terminated or truncated (``None`` without any flag)."""
    n = data.batch_size[0]
    present = set(data.keys(include_nested=True, leaves_only=True))
    flags = [as_flag(data.get(k), n, k).reshape(n) for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED)
             if k in present]
    if not flags:
        return None
    return torch.stack(flags).any(0)


def _mark_zeroed_next_observations(data: TensorDictBase) -> TensorDictBase:
    """Mark episode ends whose ``("next", "observation")`` is all zeros as not valid.

    D4RL-style data (``D4RLExperienceReplay``, or any buffer filled from it) stores zeros where
    the real next observation of a timeout is unknown; a model trained on them learns to predict
    zeros. A real next observation is never exactly the zero vector in the MuJoCo tasks.
    """
    n = data.batch_size[0]
    end = _episode_ends(data)
    if end is None or keys.NEXT_OBSERVATION not in data.keys(include_nested=True):
        return data
    zeroed = end & (data.get(keys.NEXT_OBSERVATION).reshape(n, -1) == 0).all(-1)
    if not zeroed.any():
        return data
    data = data.clone(False)
    if keys.VALID_NEXT in data.keys(include_nested=True):
        zeroed = zeroed | ~as_flag(data.get(keys.VALID_NEXT).reshape(n), n, keys.VALID_NEXT).reshape(n)
    data.set(keys.VALID_NEXT, ~zeroed)
    warnings.warn(
        f"{int(zeroed.sum())} episode-end step(s) have an all-zero ('next', 'observation') (the "
        "D4RL convention for an unknown next observation): marked ('pcm', 'valid_next') = False, "
        "so no model trains on those zeros",
        UserWarning,
        stacklevel=3,
    )
    return data


def from_d4rl(data: TensorDictBase, info: DatasetInfo | None = None, truncate_unfinished: bool = True,
              cls=None):
    """Adapt the layout of :class:`torchrl.data.datasets.D4RLExperienceReplay` (its storage).

    That layout has no ``episode`` key and zeroes ``("next", "observation")`` wherever
    ``("next", "done")``: episodes are split at ``done``/``truncated`` and those steps get
    ``("pcm", "valid_next") = False``. D4RL files often stop mid-episode, so the last
    unfinished episode is marked truncated by default.

    Args:
        data: flat TensorDict ``[N]`` in the D4RL layout.
        info: metadata (``source`` is set to ``"d4rl"``).
        truncate_unfinished: see :class:`~torchrl_pcm.data.TrajectoryDataset`.
        cls: the dataset class to build (default :class:`~torchrl_pcm.data.TrajectoryDataset`).

    Examples:
        >>> # rb = D4RLExperienceReplay("hopper-medium-v2", batch_size=256)
        >>> # ds = TrajectoryDataset.from_d4rl(rb[:])
    """
    data = data.exclude("episode") if "episode" in data.keys() else data
    n = data.batch_size[0] if data.batch_dims == 1 else 0
    if n and keys.DONE in data.keys(include_nested=True):
        end = as_flag(data.get(keys.DONE), n, keys.DONE).reshape(n)
        if keys.TRUNCATED in data.keys(include_nested=True):
            end = end | as_flag(data.get(keys.TRUNCATED), n, keys.TRUNCATED).reshape(n)
        data = data.clone(False)
        data.set(keys.VALID_NEXT, ~end)
    info = dataclasses.replace(info or DatasetInfo(), source="d4rl")
    return _dataset_cls(cls)(data, info=info, truncate_unfinished=truncate_unfinished)


def from_minari(data: TensorDictBase, info: DatasetInfo | None = None, truncate_unfinished: bool = False,
                cls=None):
    """Adapt the layout of :class:`torchrl.data.datasets.MinariExperienceReplay` (its storage).

    That layout has an ``episode`` key, real next observations and often float64 values (cast to
    float32 here). Extra keys (``info``, ``index``, ...) are dropped.

    Args:
        data: flat TensorDict ``[N]`` in the Minari layout.
        info: metadata (``source`` is set to ``"minari"``).
        truncate_unfinished: see :class:`~torchrl_pcm.data.TrajectoryDataset`.
        cls: the dataset class to build (default :class:`~torchrl_pcm.data.TrajectoryDataset`).

    Examples:
        >>> # rb = MinariExperienceReplay("mujoco/hopper/expert-v0", batch_size=256)
        >>> # ds = TrajectoryDataset.from_minari(rb[:])
    """
    if data.batch_dims == 1 and "episode" not in data.keys():
        raise MissingKeyError("Minari layout expects an 'episode' key; use TrajectoryDataset(td) for data without one")
    info = dataclasses.replace(info or DatasetInfo(), source="minari")
    return _dataset_cls(cls)(data, info=info, truncate_unfinished=truncate_unfinished)


def _read_storage(buffer) -> TensorDictBase:
    """Every stored transition, oldest first (a ring buffer that wrapped around is rotated)."""
    storage = buffer.storage if hasattr(buffer, "storage") else buffer
    n = len(storage)
    if n == 0:
        raise ValueError("dataset is empty: the replay buffer holds 0 transitions")
    data = storage[torch.arange(n)]
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"replay buffer storage must hold TensorDicts, got {type(data).__name__}")
    # a full ring buffer: the oldest row sits at the writer's next position
    writer = getattr(buffer, "_writer", None) or getattr(buffer, "writer", None)
    cursor = getattr(writer, "_cursor", None)
    if cursor is None and getattr(storage, "_last_cursor", None) is not None:
        cursor = int(torch.as_tensor(storage._last_cursor).flatten()[-1]) + 1
    if n == getattr(storage, "max_size", None) and isinstance(cursor, int) and cursor % n:
        start = cursor % n
        data = torch.cat([data[start:], data[:start]], 0)
    return data.reshape(-1) if data.batch_dims > 1 else data


def from_replay_buffer(buffer, info: DatasetInfo | None = None, truncate_unfinished: bool = False,
                       cls=None):
    """Read every transition stored in a TorchRL ``ReplayBuffer`` / ``TensorDictReplayBuffer``.

    A ring buffer that has wrapped around is read oldest first. Without an ``episode`` key,
    ``("collector", "traj_ids")`` is used when present, else episodes are split at ``done``.
    Episode ends whose ``("next", "observation")`` is all zeros (the D4RL convention for an
    unknown next observation, e.g. a buffer filled from ``D4RLExperienceReplay``) get
    ``("pcm", "valid_next") = False``, with a warning.

    Args:
        buffer: the replay buffer (its storage must hold TensorDicts).
        info: metadata (``source`` is set to ``"replay_buffer"``).
        truncate_unfinished: see :class:`~torchrl_pcm.data.TrajectoryDataset`.
        cls: the dataset class to build (default :class:`~torchrl_pcm.data.TrajectoryDataset`).

    Examples:
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
        >>> # rb.extend(collect(...)); ds = TrajectoryDataset.from_replay_buffer(rb)
    """
    data = _read_storage(buffer)
    if "episode" not in data.keys() and ("collector", "traj_ids") in data.keys(include_nested=True):
        data = data.clone(False)
        data.set("episode", data.get(("collector", "traj_ids")).long())
    if data.batch_dims == 1:
        data = _mark_zeroed_next_observations(data)
    if info is None:  # a buffer filled from collect(...) still holds its metadata
        try:
            info = DatasetInfo.from_tensordict(data[0])
        except Exception:  # non-tensor metadata that did not survive the storage
            info = None
    info = dataclasses.replace(info or DatasetInfo(), source="replay_buffer")
    return _dataset_cls(cls)(data, info=info, truncate_unfinished=truncate_unfinished)
