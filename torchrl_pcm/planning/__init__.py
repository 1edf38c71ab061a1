"""Model predictive control with CEM inside a learned (PCM/PAM) or true (MuJoCo) model."""

from torchrl_pcm.planning.cem import (
    CEMController,
    cem_update,
    truncated_normal,
)
from torchrl_pcm.planning.comparison import MPCComparison, MPCRun, run_mpc_comparison
from torchrl_pcm.planning.models import (
    MujocoDynamics,
    PlanningDynamics,
    WorldModelDynamics,
    as_dynamics,
)

__all__ = [
    "CEMController",
    "MPCComparison",
    "MPCRun",
    "MujocoDynamics",
    "PlanningDynamics",
    "WorldModelDynamics",
    "as_dynamics",
    "cem_update",
    "run_mpc_comparison",
    "truncated_normal",
]
