"""Every TensorDict key and shared constant the package reads or writes, in one place.

TorchRL's own names are used where TorchRL has one (``"observation"``, ``"action"``,
``("next", "reward")``, ``"step_count"`` as written by :class:`torchrl.envs.StepCounter`,
``"is_init"`` as written by :class:`torchrl.envs.InitTracker`); the package's own entries live
under the ``"pcm"`` namespace so they never collide with a user's keys.

Examples:
    >>> from torchrl_pcm import keys
    >>> keys.HIDDEN, keys.STEP_COUNT
    (('pcm', 'hidden'), 'step_count')
"""

OBSERVATION = "observation"
ACTION = "action"
NEXT_OBSERVATION = ("next", "observation")
REWARD = ("next", "reward")
DONE = ("next", "done")
TERMINATED = ("next", "terminated")
TRUNCATED = ("next", "truncated")
#: steps since the episode's reset, int64 ``[*B, 1]`` (TorchRL ``StepCounter`` semantics)
STEP_COUNT = "step_count"
#: ``True`` on the first step of an episode (TorchRL ``InitTracker`` semantics)
IS_INIT = "is_init"

#: the policy encoder's GRU state ``[*B, layers, H]``: summarises the trajectory before this step
HIDDEN = ("pcm", "hidden")
#: the policy embedding z_t ``[*B, E]``
EMBEDDING = ("pcm", "embedding")
#: ``True`` on the imagined step where the model predicted a NaN/inf (that row terminates)
NONFINITE = ("pcm", "nonfinite")
#: ensembles: which member an imagined row follows, int64 ``[*B, 1]``
MEMBER = ("pcm", "member")
#: the model's termination probability ``[*B, 1]`` (models with a learned termination head)
TERMINATION_PROB = ("pcm", "termination_prob")
#: training batches: ``True`` for real (unpadded) steps
MASK = ("pcm", "mask")
#: training batches: ``False`` where the next observation is unknown (e.g. D4RL timeouts)
VALID_NEXT = ("pcm", "valid_next")
#: MPC: the final mean plan ``[*B, H, act_dim]`` and the mean CEM started from
PLAN = ("pcm", "plan")
PLAN_INIT = ("pcm", "plan_init")

#: the discount used throughout unless the caller gives another (the paper's 0.995)
DEFAULT_GAMMA = 0.995
#: how an ensemble's members step in OPE (evaluate, select, the CLI, the benchmark): their mean
#: prediction, which estimated better than one member per rollout on the zoo benchmarks; the
#: members' own rollouts still give the interval (docs/benchmarks.md). PCMEnv keeps "trajectory".
OPE_MEMBER_SAMPLING = "mean"
