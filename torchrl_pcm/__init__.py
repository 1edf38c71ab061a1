"""torchrl_pcm: policy-conditioned environment models for TorchRL.

Judge (OPE), pick (OPS) and plan with (MPC) policies inside a learned model that adapts to the
policy rolled out in it. The top level holds the everyday API; the subpackages (``data``,
``envs``, ``evaluation``, ``planning``, ``policies``) hold the rest.

Examples:
    >>> import torchrl_pcm as pcm
    >>> config = pcm.WorldModelConfig(obs_dim=11, act_dim=3)
    >>> model = pcm.PolicyConditionedWorldModel(config)
    >>> model.policy_conditioned
    True
"""

__version__ = "0.1.0"

from torchrl_pcm import keys, metrics  # noqa: E402
from torchrl_pcm.data import TrajectoryDataset, collect  # noqa: E402
from torchrl_pcm.envs import PCMEnv  # noqa: E402
from torchrl_pcm.evaluation import evaluate, select, true_value  # noqa: E402
from torchrl_pcm.objectives import PCMLoss  # noqa: E402
from torchrl_pcm.planning import CEMController  # noqa: E402
from torchrl_pcm.policies import load_policy  # noqa: E402
from torchrl_pcm.training import TrainingConfig, train  # noqa: E402
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig  # noqa: E402

__all__ = [
    "CEMController",
    "PCMEnv",
    "PCMLoss",
    "PolicyConditionedWorldModel",
    "TrainingConfig",
    "TrajectoryDataset",
    "WorldModelConfig",
    "__version__",
    "collect",
    "evaluate",
    "keys",
    "load_policy",
    "metrics",
    "select",
    "train",
    "true_value",
]
