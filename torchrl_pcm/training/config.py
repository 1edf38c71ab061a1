"""Optimisation settings of a world-model training run."""

from __future__ import annotations

import dataclasses
import math

from torchrl.record.loggers import Logger

from torchrl_pcm.data.splits import HOLDOUT_SPLITS
from torchrl_pcm.objectives import ROLLOUT_ENCODERS

__all__ = ["TrainingConfig"]

_LOGGERS = (None, "csv", "wandb", "tensorboard", "mlflow")
#: what early stopping and the kept best weights minimise on the holdout episodes
SELECTION_METRICS = ("dynamics_mse", "replay_return_error", "replay_mse")
#: how the ranks of a run across processes choose their episodes
_SAMPLINGS = ("independent", "shard")
#: how a batch is made of episodes (see TrainingConfig.batch_composition)
BATCH_COMPOSITIONS = ("episodes", "streams")
LR_SCHEDULES = ("constant", "cosine")


@dataclasses.dataclass
class TrainingConfig:
    """Optimisation settings. The defaults suit a 2-core CPU: about 10 minutes for 200k transitions.

    The paper trains with lr 1e-4 for tens of thousands of epochs; on a CPU that is out of reach,
    so the default uses lr 1e-3 with early stopping: 4500 updates of 128 episode streams x 12
    steps (6.9M transitions, about 35 passes over 200k). :meth:`gpu` gives a larger-budget setting.

    Args:
        batch_episodes: episodes (streams) per batch; across processes, the batch of all ranks
            together.
        chunk_len: truncated-BPTT chunk length; the encoder state is carried across chunks, so z_t
            always depends on the whole history from the episode start. The paper's code reads 32
            episodes x 50 steps; 128 x 12 reads as many transitions (1,536 against 1,600) in a
            quarter of the encoder's sequential steps, so an update costs about 0.8x, and it
            reaches a lower holdout error within the same CPU time on Hopper and HalfCheetah
            (docs/benchmarks.md, "Training efficiency: batch shape").
        lr, weight_decay, grad_clip: Adam settings and gradient-norm clipping.
        max_updates: optimizer steps (one per chunk).
        max_time_s: optional wall-clock budget; training stops after it.
        eval_every: updates between holdout evaluations.
        patience: holdout evaluations without improvement before stopping.
        holdout_fraction: fraction of episodes held out (seeded).
        holdout_split: what is held out (``TrajectoryDataset.split(by=)``): ``"episodes"``
            (default) random episodes, ``"policies"`` every episode of random behaviour policies
            (the holdout then scores policies the model did not train on, as OPE does), or
            ``"latest"`` the dataset's last episodes (a training run's latest policies; the same
            for every seed).
        action_weight, dynamics_loss, rollout_steps, rollout_weight, rollout_stride, action_stride:
            passed to :class:`~torchrl_pcm.PCMLoss`; ``rollout_steps=k > 1`` adds a loss on the
            model's own open-loop predictions up to ``k`` steps ahead (the default 1: the paper's
            one-step loss), from every ``rollout_stride``-th step of each chunk;
            ``action_stride=s`` scores the action reconstruction at every ``s``-th step only
            (default 4: the holdout error per update is unchanged at 0.8x the CPU time, see
            docs/benchmarks.md; 1: every step, as the paper).
        rollout_encoder: PCM with ``rollout_steps > 1``: the embedding the open-loop chains read,
            ``"data"`` (default: teacher-forced), ``"predicted"`` (the encoder reads the chain's
            own predicted states, as in an imagined rollout) or ``"predicted_fixed"`` (those
            embeddings, as constants: only the dynamics learn from them); ``PCMLoss(rollout_encoder=)``.
        input_noise: ``sigma``: the dynamics train on observations perturbed by Gaussian noise
            of ``sigma`` data stds, scored against the real next observation, so the model
            learns to pull drifting imagined states back to the data (``PCMLoss(input_noise=)``);
            ``0`` (default): none. The holdout scores are noise-free.
        embedding_dropout: ``p`` (PCM): each step's dynamics read the encoder's start embedding in
            place of their own with probability ``p`` while training, so they cannot lean on the
            details of the embedding of the episode at hand (``PCMLoss(embedding_dropout=)``);
            ``0`` (default): none. The holdout scores read every step's own embedding.
        checkpoint_every: updates between checkpoints (0: only at the end and at best scores).
        seed: seeds the split, the batch sampling, dropout and the initial weights.
        logger: ``"csv"``, ``"wandb"`` (offline unless WANDB_MODE says otherwise),
            ``"tensorboard"``, ``"mlflow"``, any :class:`torchrl.record.loggers.Logger` instance,
            or ``None``. A named logger writes under ``out_dir/logs``; without ``out_dir`` only
            an instance logs (a warning says so).
        log_every: updates between logged training losses (holdout scores are logged at every
            evaluation).
        progress: show a progress bar.
        bootstrap: ensembles (``ensemble_size > 1``): each member trains on its own bootstrap
            resample of the training episodes. Either way every member draws its own batches.
        num_elites: ensembles: keep only the best ``num_elites`` members by holdout error at
            the end (``None``: keep all).
        selection_metric: the holdout score early stopping, the best weights and the elites
            minimise: ``"dynamics_mse"`` (one-step, teacher-forced), or the open-loop replay of
            the holdout episodes' own actions (:func:`~torchrl_pcm.training.validation.replay_errors`):
            ``"replay_return_error"`` or ``"replay_mse"``.
        distributed_sampling: training across processes (:mod:`~torchrl_pcm.training.distributed`):
            ``"independent"``: each rank draws its share of every batch from its own random
            stream; ``"shard"``: every rank draws the whole batch from the common stream and
            keeps its share, which makes the run equal to a single-process run up to float
            rounding. One process: no effect.
        batch_composition: ``"episodes"``: a batch is ``batch_episodes`` random episodes, read
            together from their first step to the longest one's last chunk (short episodes sit
            as padding until then; consecutive updates see the same episodes). ``"streams"``:
            ``batch_episodes`` independent streams, each reading its own episode chunk by chunk
            and moving to a fresh random episode when it ends, so every update mixes episodes
            and positions and carries little padding. Streams start at a random chunk of their
            first episode, with the encoder state computed from that episode's start, so z_t
            always depends on the whole history either way.
        lr_schedule: ``"constant"``, or ``"cosine"``: from ``lr`` at the first update down to
            ``lr / 10`` at ``max_updates`` along a half cosine (:meth:`learning_rate`).
        encoder_warmup: PCM: the first updates train the dynamics alone, each step reading the
            encoder's start embedding (``PCMLoss(condition_on_policy=False)``), at about a PAM
            update's cost; then the dynamics' weights on z are folded into their bias (the
            model predicts as warmed), every stream's encoder state is computed from its
            episode's start and the whole model trains. A float in ``[0, 1)``: that fraction of
            ``max_updates`` (0.6 reached a lower holdout error at the same CPU time on the Hopper
            and HalfCheetah zoo data at the benchmark's CPU sizes, but not on the quickstart's
            smaller data at the paper's sizes, see docs/benchmarks.md); an int: that many
            updates; ``0`` (default): none. The warm-up's holdout checks score the dynamics
            on the start embedding and keep the best weights; ``patience`` checks without gain end
            the warm-up (not the run), and the whole model starts from its best weights, folded; a
            run that ends inside it returns them. :attr:`warmup_updates` is the count.

    Examples:
        >>> TrainingConfig(max_updates=100, lr=3e-4).max_updates
        100
        >>> TrainingConfig.gpu().max_updates
        100000
    """

    batch_episodes: int = 128
    chunk_len: int = 12
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 10.0
    max_updates: int = 4500
    max_time_s: float | None = None
    eval_every: int = 200
    patience: int = 8
    holdout_fraction: float = 0.1
    holdout_split: str = "episodes"
    action_weight: float = 0.01
    dynamics_loss: str = "nll"
    rollout_steps: int = 1
    rollout_weight: float = 1.0
    rollout_stride: int = 1
    rollout_encoder: str = "data"
    action_stride: int = 4
    input_noise: float = 0.0
    embedding_dropout: float = 0.0
    checkpoint_every: int = 1000
    seed: int = 0
    logger: str | Logger | None = "csv"
    log_every: int = 50
    progress: bool = True
    bootstrap: bool = False
    num_elites: int | None = None
    selection_metric: str = "dynamics_mse"
    distributed_sampling: str = "independent"
    batch_composition: str = "streams"
    lr_schedule: str = "constant"
    encoder_warmup: int | float = 0

    @classmethod
    def gpu(cls, **overrides) -> TrainingConfig:
        """A larger budget for a GPU: the paper's lr and far more updates."""
        return cls(**{"lr": 3e-4, "max_updates": 100_000, "eval_every": 1000, "patience": 20, **overrides})

    @property
    def warmup_updates(self) -> int:
        """The encoder warm-up's length in updates.

        Examples:
            >>> TrainingConfig(max_updates=1000, encoder_warmup=0.6).warmup_updates
            600
            >>> TrainingConfig(max_updates=1000, encoder_warmup=250).warmup_updates
            250
        """
        w = self.encoder_warmup
        return w if isinstance(w, int) else int(w * self.max_updates)

    def split(self, dataset):
        """``(train, holdout)`` of ``dataset`` as a trainer with this config splits it (its
        ``holdout_fraction``, ``holdout_split`` and ``seed``): what rebuilds a finished run's holdout.

        Examples:
            >>> # train, holdout = TrainingConfig(seed=1).split(dataset)
        """
        return dataset.split(self.holdout_fraction, seed=self.seed, by=self.holdout_split)

    def learning_rate(self, updates: int) -> float:
        """The learning rate of the update after ``updates`` updates.

        Examples:
            >>> c = TrainingConfig(lr=1e-3, max_updates=100, lr_schedule="cosine")
            >>> [round(c.learning_rate(u), 6) for u in (0, 50, 100)]
            [0.001, 0.00055, 0.0001]
        """
        if self.lr_schedule == "constant":
            return self.lr
        progress = min(updates / self.max_updates, 1.0)
        return self.lr * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * progress)))

    def __post_init__(self):
        if not isinstance(self.logger, Logger) and self.logger not in _LOGGERS:
            raise ValueError(f"TrainingConfig.logger must be one of {_LOGGERS} or a "
                             f"torchrl.record.loggers.Logger, got {self.logger!r}")
        for name in ("batch_episodes", "chunk_len", "max_updates", "eval_every", "patience", "log_every",
                     "rollout_steps", "rollout_stride", "action_stride"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainingConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.selection_metric not in SELECTION_METRICS:
            raise ValueError(f"TrainingConfig.selection_metric must be one of {SELECTION_METRICS}, "
                             f"got {self.selection_metric!r}")
        if self.num_elites is not None and (isinstance(self.num_elites, bool) or self.num_elites < 1):
            raise ValueError(f"TrainingConfig.num_elites must be None or >= 1, got {self.num_elites!r}")
        if self.distributed_sampling not in _SAMPLINGS:
            raise ValueError(f"TrainingConfig.distributed_sampling must be one of {_SAMPLINGS}, "
                             f"got {self.distributed_sampling!r}")
        if self.batch_composition not in BATCH_COMPOSITIONS:
            raise ValueError(f"TrainingConfig.batch_composition must be one of {BATCH_COMPOSITIONS}, "
                             f"got {self.batch_composition!r}")
        if self.rollout_encoder not in ROLLOUT_ENCODERS:
            raise ValueError(f"TrainingConfig.rollout_encoder must be one of {ROLLOUT_ENCODERS}, "
                             f"got {self.rollout_encoder!r}")
        if self.holdout_split not in HOLDOUT_SPLITS:
            raise ValueError(f"TrainingConfig.holdout_split must be one of {HOLDOUT_SPLITS}, "
                             f"got {self.holdout_split!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"TrainingConfig.lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        w = self.encoder_warmup
        if isinstance(w, bool) or not isinstance(w, (int, float)) or w < 0 or (isinstance(w, float) and w >= 1):
            raise ValueError("TrainingConfig.encoder_warmup must be a fraction of max_updates in [0, 1) or a "
                             f"count of updates (an int >= 0), got {w!r}")
        if isinstance(self.input_noise, bool) or not self.input_noise >= 0:
            raise ValueError(f"TrainingConfig.input_noise must be a std >= 0 (0: none), got {self.input_noise!r}")
        if isinstance(self.embedding_dropout, bool) or not 0 <= self.embedding_dropout < 1:
            raise ValueError("TrainingConfig.embedding_dropout must be a probability in [0, 1) (0: none), "
                             f"got {self.embedding_dropout!r}")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}")
