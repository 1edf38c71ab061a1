"""Data: collecting transitions from real envs, ground-truth values, and TrajectoryDataset."""

from torchrl_pcm.data.collect import (
    INFO_KEY,
    TRUE_VALUE_SEED_OFFSET,
    DatasetInfo,
    collect,
    collect_seeds,
    env_action_bounds,
    make_env,
    true_value,
    true_value_seeds,
)
from torchrl_pcm.data.dataset import (
    EPISODE_INDEX_KEY,
    MASK_KEY,
    TIME_KEY,
    VALID_NEXT_KEY,
    DatasetStats,
    TrajectoryDataset,
)

__all__ = [
    "EPISODE_INDEX_KEY",
    "INFO_KEY",
    "MASK_KEY",
    "TIME_KEY",
    "TRUE_VALUE_SEED_OFFSET",
    "VALID_NEXT_KEY",
    "DatasetInfo",
    "DatasetStats",
    "TrajectoryDataset",
    "collect",
    "collect_seeds",
    "env_action_bounds",
    "make_env",
    "true_value",
    "true_value_seeds",
]
