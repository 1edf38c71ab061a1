"""Training a world model: :func:`train` builds one sized to the data and fits it.

:class:`~torchrl_pcm.training.trainer.WorldModelTrainer` is the fit loop (truncated BPTT over
the chunks of :mod:`~torchrl_pcm.training.batches`, holdout early stopping, checkpoints, logging)
and :class:`~torchrl_pcm.training.config.TrainingConfig` its settings.
"""

from __future__ import annotations

import os

import torch

from torchrl_pcm.envs.factory import env_action_bounds
from torchrl_pcm.training.config import TrainingConfig
from torchrl_pcm.training.trainer import WorldModelTrainer, as_dataset, data_fingerprint
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

__all__ = ["TrainingConfig", "WorldModelTrainer", "as_dataset", "build_model", "data_fingerprint", "train"]


def train(
    dataset,
    policy_conditioned: bool = True,
    config: TrainingConfig | None = None,
    out_dir: str | os.PathLike | None = None,
    **model_overrides,
) -> PolicyConditionedWorldModel:
    """Build a world model sized to ``dataset``, train it and return it with its best weights.

    Args:
        dataset: a :class:`~torchrl_pcm.data.TrajectoryDataset`, a TensorDict of transitions
            (as :func:`~torchrl_pcm.data.collect` returns) or a TorchRL replay buffer holding them.
        policy_conditioned: ``False`` trains PAM instead of PCM.
        config: a :class:`TrainingConfig` (defaults suit 2 CPU cores).
        out_dir: checkpoints and logs go here when given.
        **model_overrides: fields of :class:`~torchrl_pcm.WorldModelConfig` (e.g. ``embedding_size``).

    Examples:
        >>> from torchrl_pcm.data import TrajectoryDataset, collect
        >>> from torchrl_pcm.policies import RandomPolicy
        >>> data = TrajectoryDataset(collect("Hopper-v5", {"rand": RandomPolicy(3, -1.0, 1.0, seed=0)},
        ...                                  num_episodes=4, max_steps=20, progress=False))
        >>> model = train(data, config=TrainingConfig(max_updates=2, logger=None, progress=False),
        ...               hidden_size=16, encoder_hidden_size=8, embedding_size=4, decoder_hidden_size=16)
        >>> model.env_id, model.initial_observations.shape
        ('Hopper-v5', torch.Size([4, 11]))
    """
    config = config or TrainingConfig()
    dataset = as_dataset(dataset)
    torch.manual_seed(config.seed)
    model = build_model(dataset, policy_conditioned=policy_conditioned, **model_overrides)
    return WorldModelTrainer(model, dataset, config, out_dir=out_dir).fit()


def build_model(dataset, policy_conditioned: bool = True, **overrides) -> PolicyConditionedWorldModel:
    """A :class:`PolicyConditionedWorldModel` with shapes, action bounds and statistics from ``dataset``.

    Examples:
        >>> from torchrl_pcm.data import TrajectoryDataset, collect
        >>> from torchrl_pcm.policies import ZeroPolicy
        >>> data = TrajectoryDataset(collect("Hopper-v5", {"zero": ZeroPolicy(3)}, num_episodes=2,
        ...                                  max_steps=10, progress=False))
        >>> model = build_model(data, policy_conditioned=False, hidden_size=16)
        >>> model.config.obs_dim, model.action_low.tolist(), model.env_id
        (11, [-1.0, -1.0, -1.0], 'Hopper-v5')
    """
    low, high = action_bounds(dataset)
    config = WorldModelConfig(
        obs_dim=dataset.obs_dim, act_dim=dataset.act_dim, policy_conditioned=policy_conditioned,
        action_low=low, action_high=high, **overrides,
    )
    model = PolicyConditionedWorldModel(config, stats=dataset.stats)
    model.env_id = getattr(getattr(dataset, "info", None), "env_id", None)
    model.initial_observations = dataset.initial_observations.clone()
    return model


def action_bounds(dataset) -> tuple[list[float], list[float]]:
    """Action bounds for a dataset: its env's action space when known, else ``[-1, 1]`` if the data
    lie inside it, else the data's own range."""
    env_id = getattr(getattr(dataset, "info", None), "env_id", None)
    if env_id:
        return env_action_bounds(env_id)
    actions = dataset.data.get("action")
    low, high = actions.min(0).values, actions.max(0).values
    if bool((low >= -1).all() and (high <= 1).all()):
        return [-1.0] * dataset.act_dim, [1.0] * dataset.act_dim
    return low.tolist(), high.tolist()


_DEPRECATED = {"Trainer": "WorldModelTrainer", "TrainerConfig": "TrainingConfig"}


def __getattr__(name):
    # old names (they shadowed torchrl.trainers.Trainer) stay importable for one release
    if name in _DEPRECATED:
        import warnings

        new = _DEPRECATED[name]
        warnings.warn(f"torchrl_pcm.training.{name} is deprecated; use {new}", DeprecationWarning,
                      stacklevel=2)
        return globals()[new]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
