"""Training a world model: truncated BPTT over whole episodes, holdout early stopping, checkpoints."""

from __future__ import annotations

import dataclasses
import math
import os
import time
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.record.loggers import get_logger
from tqdm.auto import tqdm

from torchrl_pcm.envs.factory import env_action_bounds
from torchrl_pcm.keys import MASK
from torchrl_pcm.objectives import PCMLoss, total_loss
from torchrl_pcm.world_model import (
    PolicyConditionedWorldModel,
    WorldModelConfig,
    atomic_torch_save,
    read_checkpoint,
)

TRAINER_FORMAT = "torchrl-pcm/trainer"

__all__ = ["TrainingConfig", "WorldModelTrainer", "build_model", "train"]


@dataclasses.dataclass
class TrainingConfig:
    """Optimisation settings. The defaults suit a 2-core CPU: about 10 minutes for 200k transitions.

    The paper trains with lr 1e-4 for tens of thousands of epochs; on a CPU that is out of reach,
    so the default uses lr 1e-3 with early stopping: 4500 updates of 32 episodes x 50 steps (7.2M
    transitions, about 36 passes over 200k) at the measured ~12k transitions/s of the paper's
    architecture on one thread (``benchmarks/training_speed.py``). :meth:`gpu` gives a
    larger-budget setting.

    Args:
        batch_episodes: episodes per batch (paper: 32).
        chunk_len: truncated-BPTT chunk length; the encoder state is carried across chunks, so z_t
            always depends on the whole history from the episode start (paper's code: 50).
        lr, weight_decay, grad_clip: Adam settings and gradient-norm clipping.
        max_updates: optimizer steps (one per chunk).
        max_time_s: optional wall-clock budget; training stops after it.
        eval_every: updates between holdout evaluations.
        patience: holdout evaluations without improvement before stopping.
        holdout_fraction: fraction of episodes held out (split by episode, seeded).
        action_weight, dynamics_loss: passed to :class:`~torchrl_pcm.PCMLoss`.
        checkpoint_every: updates between checkpoints (0: only at the end and at best scores).
        seed: seeds the split, the batch sampling, dropout and the initial weights.
        logger: ``"csv"``, ``"wandb"`` (offline unless WANDB_MODE says otherwise),
            ``"tensorboard"`` or ``None``.
        progress: show a progress bar.
    """

    batch_episodes: int = 32
    chunk_len: int = 50
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 10.0
    max_updates: int = 4500
    max_time_s: float | None = None
    eval_every: int = 200
    patience: int = 8
    holdout_fraction: float = 0.1
    action_weight: float = 0.01
    dynamics_loss: str = "nll"
    checkpoint_every: int = 1000
    seed: int = 0
    logger: str | None = "csv"
    progress: bool = True

    @classmethod
    def gpu(cls, **overrides) -> TrainingConfig:
        """A larger budget for a GPU: the paper's lr and far more updates."""
        return cls(**{"lr": 3e-4, "max_updates": 100_000, "eval_every": 1000, "patience": 20, **overrides})

    def __post_init__(self):
        if self.logger not in (None, "csv", "wandb", "tensorboard", "mlflow"):
            raise ValueError(f"TrainingConfig.logger must be csv, wandb, tensorboard, mlflow or None, "
                             f"got {self.logger!r}")
        for name in ("batch_episodes", "chunk_len", "max_updates", "eval_every", "patience"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainingConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}")


class WorldModelTrainer:
    """Fits a :class:`PolicyConditionedWorldModel` to a trajectory dataset.

    Each batch holds ``batch_episodes`` whole episodes, consumed from their first step in chunks of
    ``chunk_len``; the detached encoder state is carried from chunk to chunk (truncated BPTT).
    The holdout dynamics MSE (normalised units) drives early stopping, and the best weights are
    restored at the end.

    Args:
        model: the world model to train (its normalisation statistics should come from the data).
        dataset: a :class:`~torchrl_pcm.data.TrajectoryDataset`.
        config: a :class:`TrainingConfig`.
        out_dir: where checkpoints (``last.pt``, ``best.pt``) and logs go; ``None`` keeps nothing.

    Examples:
        >>> from torchrl_pcm.data import TrajectoryDataset, collect
        >>> from torchrl_pcm.policies import RandomPolicy
        >>> data = TrajectoryDataset(collect("Hopper-v5", {"rand": RandomPolicy(3, -1.0, 1.0, seed=0)},
        ...                                  num_episodes=4, max_steps=20, progress=False))
        >>> model = build_model(data, hidden_size=16, encoder_hidden_size=8, embedding_size=4,
        ...                     decoder_hidden_size=16)
        >>> config = TrainingConfig(max_updates=4, eval_every=2, batch_episodes=2, logger=None,
        ...                         progress=False)
        >>> trainer = WorldModelTrainer(model, data, config)
        >>> trainer.fit() is model, trainer.updates, [h["updates"] for h in trainer.history]
        (True, 4, [2, 4])
    """

    def __init__(
        self,
        model: PolicyConditionedWorldModel,
        dataset,
        config: TrainingConfig | None = None,
        out_dir: str | os.PathLike | None = None,
    ):
        self.config = config = config or TrainingConfig()
        self.model = model
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.loss = PCMLoss(model, action_weight=config.action_weight, dynamics_loss=config.dynamics_loss)
        self.optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        train_set, holdout_set = dataset.split(config.holdout_fraction, seed=config.seed)
        device = next(model.parameters()).device
        # padded once, so sampling a batch is a single index operation
        self.train_data = train_set.episodes(range(train_set.num_episodes)).to(device)
        self.holdout_data = holdout_set.episodes(range(holdout_set.num_episodes)).to(device)
        self.train_lengths = self.train_data.get(MASK).sum(-1)
        self.data_fingerprint = [int(dataset.num_episodes), int(self.train_lengths.sum())]
        self.generator = torch.Generator().manual_seed(config.seed)
        self.updates = 0
        self.best_score = math.inf
        self.best_state: dict | None = None
        self.bad_evals = 0
        self.history: list[dict] = []
        self._batch: TensorDictBase | None = None
        self._batch_indices: torch.Tensor | None = None
        self._t0 = 0
        self._state: TensorDictBase | None = None  # encoder state carried across chunks
        self.logger = None
        # time accounting, for the training benchmark: optimizer work vs holdout evaluation
        self.time_in_model = 0.0
        self.time_in_eval = 0.0
        self.transitions_seen = 0

    # ------------------------------------------------------------------ loop
    def fit(self) -> PolicyConditionedWorldModel:
        """Train until ``max_updates``, the time budget or early stopping; restore the best weights."""
        c = self.config
        if self.updates == 0:
            torch.manual_seed(c.seed)
        self._open_logger()
        start = time.perf_counter()
        bar = tqdm(total=c.max_updates, initial=self.updates, disable=not c.progress,
                   desc="train " + ("PCM" if self.model.policy_conditioned else "PAM"), unit="upd")
        stopped_early = False
        try:
            while self.updates < c.max_updates:
                losses = self._update()
                bar.update(1)
                if self.updates % 50 == 0:
                    self._log({f"train/{k}": v.item() for k, v in losses.items()
                               if isinstance(v, torch.Tensor) and v.ndim == 0})
                    bar.set_postfix(loss=f"{total_loss(losses).item():.3f}",
                                    best_holdout="-" if math.isinf(self.best_score) else f"{self.best_score:.4f}")
                if self.updates % c.eval_every == 0 and self._evaluate():
                    stopped_early = True
                    break
                if c.checkpoint_every and self.updates % c.checkpoint_every == 0:
                    self.save_checkpoint()
                if c.max_time_s is not None and time.perf_counter() - start > c.max_time_s:
                    break
        finally:
            bar.close()
        if not stopped_early and self.updates % c.eval_every != 0:
            self._evaluate()
        self.save_checkpoint()
        if self.best_state is not None:
            self.model.load_state_dict(self.best_state)
        self.model.eval()
        self.train_time_s = time.perf_counter() - start
        return self.model

    def _next_chunk(self):
        c = self.config
        if self._batch is None:
            self._batch_indices = torch.randint(
                len(self.train_lengths), (c.batch_episodes,), generator=self.generator
            ).to(self.train_lengths.device)
            longest = int(self.train_lengths[self._batch_indices].max())
            self._batch = self.train_data[self._batch_indices][:, :longest]
            self._t0, self._state = 0, None
        chunk = self._batch[:, self._t0:self._t0 + c.chunk_len]
        if self._state is not None:  # the loss reads the carried state at step 0 (a free view)
            chunk = chunk.clone(recurse=False)
            chunk.set("pcm", chunk.get("pcm").clone(recurse=False).update(
                self._state.unsqueeze(1).expand(*chunk.shape)))
        return chunk

    def _update(self) -> TensorDictBase:
        self.model.train()
        chunk = self._next_chunk()
        t = time.perf_counter()
        losses = self.loss(chunk)
        loss = total_loss(losses)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.time_in_model += time.perf_counter() - t
        self.transitions_seen += int(chunk.get(MASK).sum())
        if self.model.policy_conditioned:
            self._state = losses.get("pcm")
        self._t0 += self.config.chunk_len
        if self._t0 >= self._batch.shape[1]:
            self._batch = None
        self.updates += 1
        return losses

    @torch.no_grad()
    def holdout_error(self, batch_size: int = 64) -> float:
        """Masked dynamics MSE on the holdout episodes (normalised units), dropout off."""
        was_training = self.model.training
        self.model.eval()
        err, count = 0.0, 0.0
        for i in range(0, self.holdout_data.shape[0], batch_size):
            batch = self.holdout_data[i:i + batch_size]
            out = self.loss(batch)
            n = float(batch.get(MASK).sum())
            err += float(out["dynamics_mse"]) * n
            count += n
        self.model.train(was_training)
        return err / max(count, 1.0)

    def _evaluate(self) -> bool:
        """Score the holdout; keep the best weights; return True when patience is exhausted."""
        t = time.perf_counter()
        score = self.holdout_error()
        self.time_in_eval += time.perf_counter() - t
        self.history.append({"updates": self.updates, "holdout_mse": score})
        self._log({"holdout/dynamics_mse": score})
        if score < self.best_score:
            self.best_score = score
            self.best_state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
            self.bad_evals = 0
            if self.out_dir is not None:
                self.model.save(self.out_dir / "best.pt")
        else:
            self.bad_evals += 1
        return self.bad_evals >= self.config.patience

    # ------------------------------------------------------------------ logging
    def _open_logger(self):
        if self.logger is not None or self.config.logger is None or self.out_dir is None:
            return
        kwargs = {}
        if self.config.logger == "wandb":
            os.environ.setdefault("WANDB_MODE", "offline")
            kwargs["wandb_kwargs"] = {"offline": os.environ["WANDB_MODE"] == "offline",
                                      "project": "torchrl-pcm"}
        try:
            self.logger = get_logger(self.config.logger, str(self.out_dir / "logs"), "train", **kwargs)
        except ImportError as err:
            extra = {"wandb": "pip install torchrl-pcm[wandb]", "tensorboard": "pip install tensorboard"}
            hint = extra.get(self.config.logger, "install it")
            raise ImportError(f"logger {self.config.logger!r} is not available ({err}); {hint}") from err

    def _log(self, scalars: dict):
        if self.logger is None:
            return
        for name, value in scalars.items():
            self.logger.log_scalar(name, value, step=self.updates)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        state = self._state
        return {
            "format": TRAINER_FORMAT,
            "model": self.model.checkpoint_dict(),
            "optimizer": self.optimizer.state_dict(),
            "trainer_config": dataclasses.asdict(self.config),
            "updates": self.updates,
            "best_score": self.best_score,
            "best_state": self.best_state,
            "bad_evals": self.bad_evals,
            "history": self.history,
            "torch_rng": torch.get_rng_state(),
            "sampler_rng": self.generator.get_state(),
            "batch_indices": self._batch_indices if self._batch is not None else None,
            "t0": self._t0,
            "encoder_state": None if state is None else state.cpu().to_dict(),
            "data_fingerprint": self.data_fingerprint,
        }

    def save_checkpoint(self, path: str | os.PathLike | None = None) -> Path | None:
        """Write everything needed to resume, atomically; default ``out_dir/last.pt``."""
        if path is None:
            if self.out_dir is None:
                return None
            path = self.out_dir / "last.pt"
        return atomic_torch_save(self.state_dict(), path)

    @classmethod
    def resume(cls, path: str | os.PathLike, dataset, out_dir=None, **config_overrides) -> WorldModelTrainer:
        """Rebuild a trainer from :meth:`save_checkpoint` and continue where it stopped.

        ``config_overrides`` may raise ``max_updates`` or change logging; the data must be the
        same dataset the run started with.
        """
        payload = read_checkpoint(path)
        if payload.get("format") != TRAINER_FORMAT:
            raise ValueError(f"{path} is not a torchrl-pcm trainer checkpoint (format {payload.get('format')!r})")
        model = PolicyConditionedWorldModel.from_checkpoint_dict(payload["model"], source=str(path))
        config = TrainingConfig(**{**payload["trainer_config"], **config_overrides})
        trainer = cls(model, dataset, config, out_dir=out_dir if out_dir is not None else Path(path).parent)
        if trainer.data_fingerprint != payload["data_fingerprint"]:
            raise ValueError(
                f"{path} was trained on a different dataset (episodes, train transitions "
                f"{payload['data_fingerprint']}, got {trainer.data_fingerprint})"
            )
        trainer.optimizer.load_state_dict(payload["optimizer"])
        trainer.updates = payload["updates"]
        trainer.best_score = payload["best_score"]
        trainer.best_state = payload["best_state"]
        trainer.bad_evals = payload["bad_evals"]
        trainer.history = list(payload["history"])
        torch.set_rng_state(payload["torch_rng"])
        trainer.generator.set_state(payload["sampler_rng"])
        if payload["batch_indices"] is not None:
            idx = payload["batch_indices"]
            longest = int(trainer.train_lengths[idx].max())
            trainer._batch_indices = idx
            trainer._batch = trainer.train_data[idx][:, :longest]
            trainer._t0 = payload["t0"]
            enc = payload["encoder_state"]
            trainer._state = None if enc is None else TensorDict(enc, batch_size=[len(idx)])
        return trainer


def train(
    dataset,
    policy_conditioned: bool = True,
    config: TrainingConfig | None = None,
    out_dir: str | os.PathLike | None = None,
    **model_overrides,
) -> PolicyConditionedWorldModel:
    """Build a world model sized to ``dataset``, train it and return it with its best weights.

    Args:
        dataset: a :class:`~torchrl_pcm.data.TrajectoryDataset`.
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
    torch.manual_seed(config.seed)
    model = build_model(dataset, policy_conditioned=policy_conditioned, **model_overrides)
    return WorldModelTrainer(model, dataset, config, out_dir=out_dir).fit()


def build_model(dataset, policy_conditioned: bool = True, **overrides) -> PolicyConditionedWorldModel:
    """A :class:`PolicyConditionedWorldModel` with shapes, action bounds and statistics from ``dataset``."""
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
