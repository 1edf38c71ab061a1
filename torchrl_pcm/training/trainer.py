"""The fit loop: truncated BPTT over the chunks of :mod:`~torchrl_pcm.training.batches`, and logging;
it scores the holdout with :mod:`~torchrl_pcm.training.holdout` (early stopping, the best weights)
and writes checkpoints with :mod:`~torchrl_pcm.training.checkpointing`."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import threading
import time
import warnings
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch.nn.parallel import DistributedDataParallel
from torchrl.record.loggers import Logger, get_logger
from tqdm.auto import tqdm

from torchrl_pcm.data.memmap import MemmapTrajectoryDataset
from torchrl_pcm.keys import MASK
from torchrl_pcm.objectives import PCMLoss, total_loss
from torchrl_pcm.training.batches import TrainingBatches
from torchrl_pcm.training.checkpointing import CheckpointMixin, data_fingerprint
from torchrl_pcm.training.config import TrainingConfig
from torchrl_pcm.training.distributed import distributed_context, rank_seed
from torchrl_pcm.training.holdout import HoldoutMixin, fold_start_embedding
from torchrl_pcm.world_model import PolicyConditionedWorldModel

__all__ = ["WorldModelTrainer", "as_dataset", "data_fingerprint"]


class WorldModelTrainer(HoldoutMixin, CheckpointMixin):
    """Fits a :class:`PolicyConditionedWorldModel` to a trajectory dataset.

    Each batch has ``batch_episodes`` rows, each an episode stream read in chunks of ``chunk_len``
    that moves to a fresh random episode when its own ends (:mod:`~torchrl_pcm.training.streams`;
    ``batch_composition="episodes"``: whole episodes read together from their first step); the
    detached encoder state is carried from chunk to chunk (truncated BPTT).
    The holdout dynamics MSE (normalised units) drives early stopping, and the best weights are
    restored at the end.

    An ensemble (``model.ensemble_size = K``) trains in one batched forward/backward: every
    member draws its own batches (from its own bootstrap resample with ``config.bootstrap``),
    has its own holdout error (:attr:`member_scores`) and keeps its own best weights; training
    stops when no member improved for ``patience`` evaluations, and ``config.num_elites`` keeps
    the best members.

    The batches come from :class:`~torchrl_pcm.training.batches.TrainingBatches`; a memory-mapped
    dataset (``TrajectoryDataset.load(path, mmap=True)``) is never held whole there, nor in the
    holdout evaluations, which gather only their own episodes from the files: both give the
    same weights.

    Across processes (``distributed``, launched by ``torchrun``; see
    :mod:`~torchrl_pcm.training.distributed`) the loss is wrapped in
    :class:`~torch.nn.parallel.DistributedDataParallel`: each rank trains on its share of every
    batch of ``batch_episodes`` episodes, the gradients are all-reduced, rank 0 writes the
    checkpoints and logs, and ensembles train the same way (every rank holds every member and
    a share of each member's episodes).

    Args:
        model: the world model to train (its normalisation statistics should come from the data).
        dataset: a :class:`~torchrl_pcm.data.TrajectoryDataset` (or a
            :class:`~torchrl_pcm.data.memmap.MemmapTrajectoryDataset`).
        config: a :class:`TrainingConfig`.
        out_dir: where checkpoints (``last.pt``, ``best.pt``) and logs go; ``None`` keeps nothing.
        distributed: ``None`` (default): one process; a
            :class:`~torchrl_pcm.training.distributed.DistributedContext`, or ``True`` to join
            the process group torchrun describes (:func:`~torchrl_pcm.training.distributed.init_distributed`).

    Examples:
        >>> from torchrl_pcm.data import TrajectoryDataset, collect
        >>> from torchrl_pcm.policies import RandomPolicy
        >>> from torchrl_pcm.training import TrainingConfig, build_model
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
        distributed=None,
    ):
        self.config = config = config or TrainingConfig()
        dataset = as_dataset(dataset)
        self.model = model
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.dist = distributed_context(distributed)
        self.loss = self._make_loss()
        # the holdout score is one-step: the open-loop term (rollout_steps > 1) would only cost time
        self._holdout_loss = self._make_loss(rollout_steps=1)
        self.optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        train_set, holdout_set = config.split(dataset)
        #: the held-out episodes (a dataset: their info and policy ids), which the scores are computed on
        self.holdout_set = holdout_set
        self.device = next(model.parameters()).device
        # a memory-mapped holdout may be larger than memory: every evaluation gathers its batches from the files
        self.holdout_data = (None if isinstance(holdout_set, MemmapTrajectoryDataset)
                             else holdout_set.episodes(range(holdout_set.num_episodes)).to(self.device))
        self._holdout_lengths = holdout_set.episode_lengths
        self.data_fingerprint = data_fingerprint(dataset)
        K = model.ensemble_size
        if config.num_elites is not None and config.num_elites > K:
            raise ValueError(f"TrainingConfig.num_elites={config.num_elites} exceeds the model's "
                             f"ensemble_size={K}")
        self.generator = torch.Generator().manual_seed(config.seed)
        self.batches = TrainingBatches(model, train_set, config, self.generator, self.dist)
        self.updates = 0
        self.best_score = math.inf
        self.member_scores = torch.full((K,), math.inf, dtype=torch.float64)
        self.elites: list[int] | None = None  # the members kept by num_elites, when it pruned
        self.best_state: dict | None = None
        self.bad_evals = 0
        #: the update the encoder warm-up ends at: config.warmup_updates, or earlier when its
        #: holdout checks stop improving for `patience` checks
        self.warmup_end = config.warmup_updates
        self.history: list[dict] = []
        self.logger = None
        # time accounting, for the training benchmark: optimizer work vs holdout evaluation
        self.time_in_model = 0.0
        self.time_in_eval = 0.0
        self.transitions_seen = 0
        self._cpu_start = time.process_time()  # reset by fit()
        self._ddp = None
        if self.dist is not None:
            self._init_distributed()

    def _init_distributed(self) -> None:
        d, c = self.dist, self.config
        if c.batch_episodes < d.world_size:
            raise ValueError(f"TrainingConfig.batch_episodes={c.batch_episodes} is smaller than the "
                             f"{d.world_size} processes: every rank needs at least one episode per batch")
        if self.model.policy_conditioned and c.warmup_updates > 0:
            # the warm-up leaves the encoder and decoder without gradients, which DDP does not allow
            raise ValueError(f"TrainingConfig.encoder_warmup={c.encoder_warmup!r} is not supported across "
                             "processes yet: train with encoder_warmup=0 (--encoder-warmup 0)")
        if c.distributed_sampling == "independent" and d.rank > 0:
            # after the member pools, which every rank shares: from here on, each rank's own stream
            self.generator.manual_seed(rank_seed(c.seed, d.rank))
        # each term is this rank's share of the whole batch's mean (counts all-reduced): the sum of
        # the ranks' gradients is the single-process gradient on the same episodes
        self._ddp = DistributedDataParallel(self._make_loss(count_reducer=d.all_reduce), forward_sync_buffers=False)

    def _make_loss(self, count_reducer=None, rollout_steps: int | None = None) -> PCMLoss:
        c = self.config
        return PCMLoss(self.model, action_weight=c.action_weight, dynamics_loss=c.dynamics_loss,
                       rollout_steps=c.rollout_steps if rollout_steps is None else rollout_steps,
                       rollout_weight=c.rollout_weight, rollout_stride=c.rollout_stride,
                       rollout_encoder=c.rollout_encoder,
                       action_stride=c.action_stride, input_noise=c.input_noise,
                       embedding_dropout=c.embedding_dropout, count_reducer=count_reducer)

    def _is_main(self) -> bool:
        return self.dist is None or self.dist.is_main

    def _agree(self, flags: list[bool]) -> list[bool]:
        """Stop flags every rank acts on together: any rank's (Ctrl-C, time budget)."""
        if self.dist is None:
            return flags
        return [bool(x) for x in self.dist.all_reduce(torch.tensor(flags, dtype=torch.int32), "max")]

    # ------------------------------------------------------------------ loop
    def fit(self) -> PolicyConditionedWorldModel:
        """Train until ``max_updates``, the time budget or early stopping; restore the best weights."""
        c = self.config
        if self.updates == 0:
            torch.manual_seed(c.seed if self.dist is None else rank_seed(c.seed, self.dist.rank))
        self._open_logger()
        start, self._cpu_start = time.perf_counter(), time.process_time()
        bar = tqdm(total=c.max_updates, initial=self.updates, disable=not (c.progress and self._is_main()),
                   desc="train " + ("PCM" if self.model.policy_conditioned else "PAM"), unit="upd")
        stopped_early = False
        with _deferred_interrupt() as interrupted:
            try:
                while self.updates < c.max_updates:
                    losses = self._update()
                    bar.update(1)
                    if self.updates % c.log_every == 0:
                        if self.dist is not None:
                            losses = self._whole_batch_losses(losses)
                        self._log({f"train/{k}": v.item() for k, v in losses.items()
                                   if isinstance(v, torch.Tensor) and v.ndim == 0})
                        best = ("warm-up" if self.in_warmup
                                else "-" if math.isinf(self.best_score) else f"{self.best_score:.4f}")
                        bar.set_postfix(loss=f"{total_loss(losses).item():.3f}", best_holdout=best)
                    if self.updates % c.eval_every == 0 and self._evaluate():
                        stopped_early = True
                        break
                    if c.checkpoint_every and self.updates % c.checkpoint_every == 0:
                        self.save_checkpoint()
                    stop, out_of_time = self._agree(
                        [interrupted(), c.max_time_s is not None and time.perf_counter() - start > c.max_time_s])
                    if stop:  # Ctrl-C: finish the update, keep a resumable checkpoint
                        path = self.save_checkpoint()
                        raise KeyboardInterrupt(
                            f"training interrupted after update {self.updates}"
                            + (f"; resume with the checkpoint {path}" if path else ""))
                    if out_of_time:
                        break
            finally:
                bar.close()
        if not stopped_early and self.updates % c.eval_every != 0:
            self._evaluate()
        self.save_checkpoint()
        if self.in_warmup:  # ended inside the warm-up (the checkpoint resumes it as it was): its best weights, folded
            self._take_warmup_best()
        if self.best_state is not None:
            self.model.load_state_dict(self.best_state)
        self._keep_elites()
        self.model.eval()
        self.train_time_s = time.perf_counter() - start
        return self.model

    def _update(self) -> TensorDictBase:
        self.model.train()
        self._condition_on_policy(self.updates >= self.warmup_end)
        chunk = self.batches.next_chunk()
        t = time.perf_counter()
        losses = self.loss(chunk) if self._ddp is None else self._ddp(chunk)
        loss = whole = total_loss(losses)
        if self._ddp is not None:
            # the terms are this rank's shares of the whole batch's, except the log-variance bound
            # (weights only), which every rank holds whole; DDP averages the ranks' gradients
            penalty = losses.get("loss_logvar_bound")
            whole = self.dist.all_reduce(loss.detach() - penalty.detach()) + penalty.detach()
            loss = self.dist.world_size * (loss - penalty) + penalty
        if not bool(torch.isfinite(whole)):
            raise FloatingPointError(
                f"training diverged at update {self.updates + 1}: the loss is {whole.item()} "
                f"(lr {self.config.lr}); nothing non-finite was saved; lower the learning rate or "
                "check the data for extreme values"
            )
        self.optimizer.zero_grad(set_to_none=True)
        for group in self.optimizer.param_groups:
            group["lr"] = self.config.learning_rate(self.updates)
        loss.backward()
        if self.config.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.time_in_model += time.perf_counter() - t
        self.transitions_seen += int(chunk.get(MASK).sum())
        self.batches.advance(losses.get("pcm", None))
        self.updates += 1
        return losses

    @property
    def in_warmup(self) -> bool:
        """Whether the last update trained a PCM's dynamics alone (the encoder warm-up)."""
        return self.model.policy_conditioned and not self.loss.condition_on_policy

    def _condition_on_policy(self, on: bool) -> None:
        """Switch the encoder warm-up off (or on, resuming inside it). Its holdout checks score the
        dynamics on the start embedding, and its best weights are kept as any others. Leaving it,
        the whole model starts from those best weights with the dynamics' weights on z folded into
        their bias (:meth:`_take_warmup_best`), so it predicts as they did whatever the
        untrained encoder says, and the patience count restarts; every row's encoder state is
        computed from its episode's start, as a fresh stream's is."""
        if not self.model.policy_conditioned or on == self.loss.condition_on_policy:
            return
        self.loss.condition_on_policy = self._holdout_loss.condition_on_policy = on
        if on:
            self._take_warmup_best()
            self.bad_evals = 0
            self.batches.burn_in()

    def _take_warmup_best(self) -> None:
        """Load the best weights so far (the warm-up's) and fold the dynamics' weights on z into
        their bias at the start embedding; they are then the best weights, folded."""
        if self.best_state is not None:
            self.model.load_state_dict(self.best_state)
        fold_start_embedding(self.model)
        if self.best_state is not None:
            self._keep_best(torch.ones(self.model.ensemble_size, dtype=torch.bool))
            if self.out_dir is not None and self._is_main():
                self.model.save(self.out_dir / "best.pt", state_dict=self.best_state)

    def _whole_batch_losses(self, losses: TensorDictBase) -> TensorDict:
        """The whole batch's scalar losses, summed from every rank's shares (for logging)."""
        names = [k for k, v in losses.items() if isinstance(v, torch.Tensor) and v.ndim == 0]
        summed = self.dist.all_reduce(torch.stack([losses.get(k).detach().float() for k in names]))
        out = TensorDict(dict(zip(names, summed)), [])
        if "loss_logvar_bound" in names:  # every rank holds it whole
            out.set("loss_logvar_bound", out.get("loss_logvar_bound") / self.dist.world_size)
        return out

    # ------------------------------------------------------------------ logging
    def _open_logger(self):
        if self.logger is not None or self.config.logger is None or not self._is_main():
            return
        if isinstance(self.config.logger, Logger):
            self.logger = self.config.logger
            return
        if self.out_dir is None:
            warnings.warn(
                f"TrainingConfig.logger={self.config.logger!r} but the trainer has no out_dir, so "
                "nothing is logged; pass out_dir= (logs go to out_dir/logs) or a "
                "torchrl.record.loggers.Logger instance", stacklevel=3)
            return
        kwargs = {}
        if self.config.logger == "wandb":
            os.environ.setdefault("WANDB_MODE", "offline")
            kwargs["wandb_kwargs"] = {"offline": os.environ["WANDB_MODE"] == "offline",
                                      "project": "torchrl-pcm"}
        try:
            self.logger = get_logger(self.config.logger, str(self.out_dir / "logs"), "train", **kwargs)
            if self.config.progress:
                tqdm.write(f"logging ({self.config.logger}) to {self.out_dir / 'logs'}")
        except ImportError as err:
            extra = {"wandb": "pip install torchrl-pcm[wandb]", "tensorboard": "pip install tensorboard"}
            hint = extra.get(self.config.logger, "install it")
            raise ImportError(f"logger {self.config.logger!r} is not available ({err}); {hint}") from err

    def _log(self, scalars: dict):
        if self.logger is None:
            return
        for name, value in scalars.items():
            self.logger.log_scalar(name, value, step=self.updates)


def as_dataset(data):
    """A :class:`~torchrl_pcm.data.TrajectoryDataset` from a dataset, TensorDict or replay buffer.

    Examples:
        >>> from torchrl_pcm.data import collect
        >>> from torchrl_pcm.policies import ZeroPolicy
        >>> td = collect("Hopper-v5", {"zero": ZeroPolicy(3)}, num_episodes=2, max_steps=5, progress=False)
        >>> as_dataset(td).num_episodes
        2
    """
    from torchrl.data import ReplayBuffer

    from torchrl_pcm.data import TrajectoryDataset

    if isinstance(data, TrajectoryDataset):
        return data
    if isinstance(data, TensorDictBase):
        return TrajectoryDataset(data)
    if isinstance(data, ReplayBuffer):
        return TrajectoryDataset.from_replay_buffer(data)
    raise TypeError(
        "training data must be a TrajectoryDataset, a TensorDict of transitions or a TorchRL "
        f"ReplayBuffer, got {type(data).__name__}"
    )


@contextlib.contextmanager
def _deferred_interrupt():
    """Hold Ctrl-C until the current update is complete, so the checkpoint is consistent."""
    caught = []
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return
    previous = signal.signal(signal.SIGINT, lambda *_: caught.append(True))
    try:
        yield lambda: bool(caught)
    finally:
        signal.signal(signal.SIGINT, previous)
