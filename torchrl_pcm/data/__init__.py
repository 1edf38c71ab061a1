"""Data: collecting transitions from real envs (from given policies, or every transition of a
policy-training run: ARS or SAC), and TrajectoryDataset (validation, episodes, format adapters, storage),
in memory or memory-mapped for data larger than RAM.

Real-env factories live in :mod:`torchrl_pcm.envs.factory` and ground-truth values in
:mod:`torchrl_pcm.evaluation.true_value`; this package never imports ``torchrl_pcm.evaluation``.
"""

import importlib

from torchrl_pcm.data.collect import collect, collect_seeds
from torchrl_pcm.data.dataset import (
    EPISODE_INDEX_KEY,
    MASK_KEY,
    TIME_KEY,
    VALID_NEXT_KEY,
    DatasetStats,
    TrajectoryDataset,
)
from torchrl_pcm.data.info import DatasetInfo
from torchrl_pcm.data.memmap import MemmapTrajectoryDataset
from torchrl_pcm.data.replay_run import collect_training_run
from torchrl_pcm.data.sac_run import collect_sac_run
from torchrl_pcm.data.splits import HOLDOUT_SPLITS
from torchrl_pcm.data.writer import DatasetWriter

__all__ = [
    "EPISODE_INDEX_KEY",
    "HOLDOUT_SPLITS",
    "MASK_KEY",
    "TIME_KEY",
    "VALID_NEXT_KEY",
    "DatasetInfo",
    "DatasetStats",
    "DatasetWriter",
    "MemmapTrajectoryDataset",
    "TrajectoryDataset",
    "collect",
    "collect_sac_run",
    "collect_seeds",
    "collect_training_run",
]

# Moved elsewhere; still importable from here for one release (resolved lazily, so that
# importing this package does not import the evaluation package).
_MOVED = {
    "make_env": "torchrl_pcm.envs.factory",
    "env_action_bounds": "torchrl_pcm.envs.factory",
    "true_value": "torchrl_pcm.evaluation.true_value",
    "true_value_seeds": "torchrl_pcm.evaluation.true_value",
}


def __getattr__(name: str):
    if name in _MOVED:
        return getattr(importlib.import_module(_MOVED[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
