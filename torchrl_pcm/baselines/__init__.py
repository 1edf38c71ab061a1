"""Peer off-policy evaluation methods to compare PCM with (optional extras).

- :mod:`torchrl_pcm.baselines.fqe`: Fitted Q Evaluation through d3rlpy (extra ``fqe``:
  ``pip install "torchrl-pcm[fqe]"``), with :mod:`torchrl_pcm.baselines.d3rlpy_adapter` turning
  our datasets and policies into d3rlpy's. Importing this package never imports d3rlpy.
"""

from torchrl_pcm.baselines.fqe import (
    FittedFQE,
    FQESettings,
    PolicyAlgo,
    TransitionSampler,
    fit_fqe,
    fqe_evaluate,
    require_d3rlpy,
    to_d3rlpy_dataset,
)

__all__ = [
    "FQESettings",
    "FittedFQE",
    "PolicyAlgo",
    "TransitionSampler",
    "fit_fqe",
    "fqe_evaluate",
    "require_d3rlpy",
    "to_d3rlpy_dataset",
]
