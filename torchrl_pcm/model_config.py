"""The architecture of a world model: :class:`WorldModelConfig` (also importable from
:mod:`torchrl_pcm.world_model`)."""

from __future__ import annotations

import dataclasses

__all__ = ["WorldModelConfig"]


@dataclasses.dataclass
class WorldModelConfig:
    """Architecture of a :class:`PolicyConditionedWorldModel` (defaults: the paper's appendix B).

    Args:
        obs_dim, act_dim: observation and action sizes.
        policy_conditioned: ``False`` builds PAM, the same dynamics network without encoder/decoder.
        hidden_size, num_layers, dropout: the dynamics residual MLP.
        encoder_hidden_size, encoder_layers, embedding_size: the GRU policy encoder and z's size.
        decoder_hidden_size, decoder_layers: the policy decoder p(a | s, z).
        learned_termination: add a termination-probability head to the dynamics.
        action_low, action_high: action bounds (the decoder's tanh-Gaussian support).
        init_max_logvar, init_min_logvar: initial soft bounds of the predicted log-variance.
        ensemble_size: ``K`` independently initialised members held in batched weights.
    """

    obs_dim: int
    act_dim: int
    policy_conditioned: bool = True
    hidden_size: int = 200
    num_layers: int = 4
    dropout: float = 0.1
    encoder_hidden_size: int = 128
    encoder_layers: int = 3
    embedding_size: int = 128
    decoder_hidden_size: int = 200
    decoder_layers: int = 4
    learned_termination: bool = False
    action_low: list[float] | float = -1.0
    action_high: list[float] | float = 1.0
    init_max_logvar: float = 0.5
    init_min_logvar: float = -10.0
    ensemble_size: int = 1

    def __post_init__(self):
        for name in ("obs_dim", "act_dim", "hidden_size", "num_layers", "encoder_hidden_size",
                     "encoder_layers", "embedding_size", "decoder_hidden_size", "decoder_layers",
                     "ensemble_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"WorldModelConfig.{name} must be a positive int, got {value!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"WorldModelConfig.dropout must be in [0, 1), got {self.dropout}")
