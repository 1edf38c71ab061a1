"""torchrl_pcm: policy-conditioned environment models for TorchRL.

Judge (OPE), pick (OPS) and plan with (MPC) policies inside a learned model that adapts to the
policy rolled out in it.

Examples:
    >>> import torchrl_pcm as pcm
    >>> config = pcm.WorldModelConfig(obs_dim=11, act_dim=3)
    >>> model = pcm.PolicyConditionedWorldModel(config)
    >>> model.policy_conditioned
    True
"""

__version__ = "0.1.0"

from torchrl_pcm import metrics  # noqa: E402
from torchrl_pcm.data import (  # noqa: E402
    DatasetInfo,
    DatasetStats,
    TrajectoryDataset,
    collect,
    make_env,
    true_value,
)
from torchrl_pcm.envs import PCMEnv, observations_from_env, termination_fn  # noqa: E402
from torchrl_pcm.evaluation import SelectionResult, ValueEstimate, evaluate, select  # noqa: E402
from torchrl_pcm.objectives import PCMLoss  # noqa: E402
from torchrl_pcm.planning import CEMController, run_mpc_comparison  # noqa: E402
from torchrl_pcm.policies import (  # noqa: E402
    EpsilonRandom,
    GaussianNoise,
    ParameterNoise,
    RandomPolicy,
    ZeroPolicy,
    load_builtin_policy,
    load_policy,
    make_policy,
)
from torchrl_pcm.training import Trainer, TrainerConfig, build_model, train  # noqa: E402
from torchrl_pcm.world_model import EncoderState, PolicyConditionedWorldModel, WorldModelConfig  # noqa: E402

__all__ = [
    "CEMController",
    "DatasetInfo",
    "DatasetStats",
    "EncoderState",
    "EpsilonRandom",
    "GaussianNoise",
    "PCMEnv",
    "PCMLoss",
    "ParameterNoise",
    "PolicyConditionedWorldModel",
    "RandomPolicy",
    "SelectionResult",
    "Trainer",
    "TrainerConfig",
    "TrajectoryDataset",
    "ValueEstimate",
    "WorldModelConfig",
    "ZeroPolicy",
    "__version__",
    "build_model",
    "collect",
    "evaluate",
    "load_builtin_policy",
    "load_policy",
    "make_env",
    "make_policy",
    "metrics",
    "observations_from_env",
    "run_mpc_comparison",
    "select",
    "termination_fn",
    "train",
    "true_value",
]
