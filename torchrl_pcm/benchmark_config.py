"""What one benchmark run (:mod:`torchrl_pcm.benchmark`) depends on: :class:`BenchmarkConfig`.

Every setting is checked when the config is made, before any collection or training.
"""

from __future__ import annotations

import dataclasses

from torchrl_pcm._deprecation import renamed_kwargs
from torchrl_pcm.baselines.fqe import FQESettings
from torchrl_pcm.benchmark_presets import CPU_MODEL
from torchrl_pcm.data.replay_run import is_replay_spec, parse_replay_spec
from torchrl_pcm.envs.step import MEMBER_SAMPLING
from torchrl_pcm.keys import DEFAULT_GAMMA, OPE_MEMBER_SAMPLING
from torchrl_pcm.training.config import TrainingConfig

__all__ = ["METHODS", "METRICS", "BenchmarkConfig"]

METHODS = ("PCM", "PAM", "FQE")
METRICS = ("absolute_error", "rank_correlation", "regret@1")
_RENAMED = {"rollouts": "num_rollouts", "horizon": "eval_max_steps"}  # old field name -> new


@dataclasses.dataclass
class BenchmarkConfig:
    """Everything one benchmark run depends on.

    Args:
        env_id: gymnasium task.
        behaviour: policy specs that collect the dataset, or one training-run spec
            ``replay:ars[,KEY=VALUE...]`` or ``replay:sac[,KEY=VALUE...]`` alone
            (:func:`~torchrl_pcm.data.replay_run.parse_replay_spec`): the dataset is then every
            transition of an ARS or SAC run on ``env_id``
            (:func:`~torchrl_pcm.data.replay_run.record_training_run` with seed ``data_seed``
            and step limit ``max_steps``; ``episodes_per_policy`` is not used), like D4RL's
            medium-replay sets.
        targets: held-out policy specs to evaluate (none may also be a behaviour policy).
        policy_dir: directory where bare spec sources (``ppo``) are looked up as ``NAME.json``.
        episodes_per_policy, max_steps, data_seed: the dataset (``max_steps``: the step limit of
            a collected episode, as in :func:`~torchrl_pcm.data.collect`).
        true_value_episodes: simulator episodes per target for the ground truth.
        seeds: training/evaluation seeds (>= 3 for the reported std over seeds).
        methods: subset of ``("PCM", "PAM", "FQE")``.
        max_updates, max_time_s, batch_episodes, chunk_len, lr, action_weight: training (identical
            for PCM and PAM; ``action_weight`` is the paper's lambda, used by PCM only).
        eval_every, patience: holdout checks (``None``: every ``max_updates // 4`` updates, at
            most 200) and early stopping (``None``: none, the whole budget is used).
        training_logs: keep each model's checkpoints and CSV log in ``out_dir/seedS/pcm/`` etc.
        model: WorldModelConfig overrides for both models (``{}``: the paper's sizes).
        ensemble_size, bootstrap: PCM and PAM as ensembles of this many members (each member
            on its own bootstrap resample of episodes with ``bootstrap``); the report then adds
            each method's interval coverage, the members' own errors and how their errors
            correlate.
        member_sampling: how an ensemble steps in OPE (``evaluate(member_sampling=)``):
            ``"mean"`` (default), ``"step"`` or ``"trajectory"``; the intervals always come from
            every member's own rollouts.
        confidence: level of the reported intervals (coverage is measured at this level).
        selection_metric: the holdout score that picks each model's kept weights (see
            :class:`~torchrl_pcm.training.TrainingConfig`).
        holdout_split, holdout_fraction, batch_composition, lr_schedule, rollout_steps, rollout_stride, rollout_encoder, action_stride, encoder_warmup, input_noise, embedding_dropout: as in
            :class:`~torchrl_pcm.training.TrainingConfig`.
        num_rollouts, eval_max_steps, gamma: OPE settings (``evaluate(num_rollouts=,
            max_steps=eval_max_steps)``); ``eval_max_steps=None`` uses ``max_steps``. The true
            values are measured over the same number of steps (:attr:`eval_steps`). The old
            names ``rollouts=`` and ``horizon=`` are deprecated aliases.
        fqe_steps, fqe_batch_size, fqe_lr, fqe_target_update_interval, fqe_hidden: FQE budget,
            the same for every target.
        fqe_grid: ``((learning_rate, target_update_interval), ...)`` to choose FQE's settings
            from, per seed, by how well each recovers the behaviour policies' values in the data
            (:func:`~torchrl_pcm.baselines.fqe.select_fqe_settings`; needs behaviour policies, not a
            ``replay:`` run); one candidate is used as given; ``()``: ``fqe_lr`` and
            ``fqe_target_update_interval``.
        out_dir: output directory; ``reuse_dir``: a previous run whose dataset and true values
            are reused when their settings match (saves recollecting for ablations).
        progress: progress bars.

    Examples:
        >>> c = BenchmarkConfig(behaviour=("random",), targets=("zero", "random,seed=1", "random,seed=2"))
        >>> c.methods, c.seeds
        (('PCM', 'PAM', 'FQE'), (0, 1, 2))
    """

    env_id: str = "Hopper-v5"
    behaviour: tuple[str, ...] = ()
    targets: tuple[str, ...] = ()
    policy_dir: str | None = None
    episodes_per_policy: int = 10
    max_steps: int = 1000
    data_seed: int = 0
    true_value_episodes: int = 16
    seeds: tuple[int, ...] = (0, 1, 2)
    methods: tuple[str, ...] = METHODS
    max_updates: int = 600
    max_time_s: float | None = None
    batch_episodes: int = TrainingConfig.batch_episodes
    chunk_len: int = TrainingConfig.chunk_len
    lr: float = 1e-3
    action_weight: float = 0.01
    eval_every: int | None = None
    patience: int | None = None
    training_logs: bool = False
    model: dict = dataclasses.field(default_factory=lambda: dict(CPU_MODEL))
    ensemble_size: int = 1
    bootstrap: bool = False
    member_sampling: str = OPE_MEMBER_SAMPLING
    confidence: float = 0.9
    selection_metric: str = "dynamics_mse"
    holdout_split: str = TrainingConfig.holdout_split
    holdout_fraction: float = TrainingConfig.holdout_fraction
    batch_composition: str = TrainingConfig.batch_composition
    lr_schedule: str = TrainingConfig.lr_schedule
    rollout_steps: int = TrainingConfig.rollout_steps
    rollout_stride: int = TrainingConfig.rollout_stride
    rollout_encoder: str = TrainingConfig.rollout_encoder
    action_stride: int = TrainingConfig.action_stride
    encoder_warmup: int | float = TrainingConfig.encoder_warmup
    input_noise: float = TrainingConfig.input_noise
    embedding_dropout: float = TrainingConfig.embedding_dropout
    num_rollouts: int = 10
    eval_max_steps: int | None = None
    gamma: float = DEFAULT_GAMMA
    fqe_steps: int = 2500
    fqe_batch_size: int = 256
    fqe_lr: float = 3e-4
    fqe_target_update_interval: int = 5
    fqe_hidden: tuple[int, ...] = (256, 256)
    fqe_grid: tuple[tuple[float, int], ...] = ()
    out_dir: str = "runs/ope-benchmark"
    reuse_dir: str | None = None
    progress: bool = False

    def __post_init__(self):
        unknown = set(self.methods) - set(METHODS)
        if unknown:
            raise ValueError(f"unknown method(s) {sorted(unknown)}; expected a subset of {METHODS}")
        if not self.behaviour or not self.targets:
            raise ValueError("behaviour and targets must each list at least one policy spec")
        if len(self.targets) < 3:
            raise ValueError(f"need at least 3 target policies for rank metrics, got {len(self.targets)}")
        if not self.seeds:
            raise ValueError("seeds must list at least one seed")
        if self.member_sampling not in MEMBER_SAMPLING:
            raise ValueError(f"member_sampling must be one of {MEMBER_SAMPLING}, got {self.member_sampling!r}")
        self.behaviour, self.targets = tuple(self.behaviour), tuple(self.targets)
        if any(is_replay_spec(s) for s in self.behaviour):
            if len(self.behaviour) != 1:
                raise ValueError(f"a training-run spec (replay:...) must be the only behaviour spec, got "
                                 f"{list(self.behaviour)}")
            parse_replay_spec(self.behaviour[0])  # a bad spec fails here, before any work
        self.seeds, self.methods = tuple(self.seeds), tuple(self.methods)
        self.fqe_hidden = tuple(self.fqe_hidden)
        self.fqe_grid = tuple((float(lr), int(interval)) for lr, interval in self.fqe_grid)
        for lr, interval in self.fqe_grid:  # a bad candidate fails here, before any work
            FQESettings(learning_rate=lr, target_update_interval=interval)
        if len(self.fqe_grid) > 1 and "FQE" in self.methods and is_replay_spec(self.behaviour[0]):
            raise ValueError("fqe_grid scores FQE's settings on the behaviour policies' values, and a "
                             f"training-run dataset ({self.behaviour[0]}) has no behaviour policies to score")
        self.training_config("PCM", seed=0)  # bad training settings fail here, before any work

    def training_config(self, kind: str, seed: int) -> TrainingConfig:
        """The :class:`~torchrl_pcm.training.TrainingConfig` of one model (``kind`` ``"PCM"`` or
        ``"PAM"``, which has no action term and no encoder warm-up) trained with ``seed``."""
        return TrainingConfig(
            bootstrap=self.bootstrap, selection_metric=self.selection_metric, holdout_split=self.holdout_split,
            holdout_fraction=self.holdout_fraction,
            batch_composition=self.batch_composition, lr_schedule=self.lr_schedule,
            rollout_steps=self.rollout_steps, rollout_stride=self.rollout_stride, rollout_encoder=self.rollout_encoder,
            action_stride=self.action_stride, input_noise=self.input_noise,
            encoder_warmup=self.encoder_warmup if kind == "PCM" else 0,  # PAM has no encoder to warm up
            embedding_dropout=self.embedding_dropout,
            max_updates=self.max_updates, max_time_s=self.max_time_s, seed=seed,
            batch_episodes=self.batch_episodes, chunk_len=self.chunk_len, lr=self.lr,
            action_weight=self.action_weight if kind == "PCM" else 0.0,
            eval_every=self.eval_every or max(1, min(200, self.max_updates // 4)),
            patience=self.patience or 10**6, progress=self.progress,
            **({} if self.training_logs else {"logger": None, "checkpoint_every": 0}),
        )

    @property
    def eval_steps(self) -> int:
        """Steps per imagined rollout and per ground-truth episode (``eval_max_steps or max_steps``)."""
        return self.eval_max_steps or self.max_steps


# the old field names, accepted with a DeprecationWarning
BenchmarkConfig.__init__ = renamed_kwargs(**_RENAMED)(BenchmarkConfig.__init__)
