"""Trainer checkpoints: everything a run writes so that it resumes exactly where it stopped
(weights, optimizer, random streams, the batches' positions and encoder state, every rank's share),
and how :meth:`~CheckpointMixin.resume` reads it back."""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_pcm.fileio import atomic_torch_save, read_checkpoint
from torchrl_pcm.training.config import TrainingConfig
from torchrl_pcm.training.distributed import distributed_context, rank_seed
from torchrl_pcm.world_model import PolicyConditionedWorldModel

__all__ = ["CheckpointMixin", "data_fingerprint"]

TRAINER_FORMAT = "torchrl-pcm/trainer"


class CheckpointMixin:
    """The checkpoints of :class:`~torchrl_pcm.training.WorldModelTrainer`: :meth:`state_dict`,
    :meth:`save_checkpoint` and :meth:`resume`.

    It reads the trainer's state (``model``, ``optimizer``, ``config``, ``batches``,
    ``generator``, ``dist``, the update count and the early-stopping record) and writes nothing
    the trainer does not also hold, so a resumed run takes the updates the uninterrupted run would.
    """

    def state_dict(self) -> dict:
        """Everything :meth:`resume` needs, as one picklable dict (a collective across processes)."""
        b = self.batches
        state = b.state
        return {
            "format": TRAINER_FORMAT,
            "model": self.model.checkpoint_dict(),
            "optimizer": self.optimizer.state_dict(),
            "trainer_config": {**dataclasses.asdict(self.config),
                               "logger": self.config.logger if isinstance(self.config.logger, str) else None},
            "updates": self.updates,
            "best_score": self.best_score,
            "member_scores": self.member_scores,
            "best_state": self.best_state,
            "bad_evals": self.bad_evals,
            "warmup_end": self.warmup_end,
            # a run stopped right at the warm-up's end has not switched yet: the next update does
            "condition_on_policy": self.loss.condition_on_policy,
            "history": self.history,
            "torch_rng": torch.get_rng_state(),
            "sampler_rng": self.generator.get_state(),
            "batch_indices": b.indices if b.batch is not None else None,
            "t0": b.positions,
            "encoder_state": None if state is None else state.cpu().to_dict(),
            "data_fingerprint": self.data_fingerprint,
        } | ({} if self.dist is None else self._distributed_state(state))

    def _distributed_state(self, state) -> dict:
        """Every rank's random streams and batch (collective): rank 0's checkpoint holds them all.

        With shard sampling, the top-level entries are the whole batch's (its indices, and the
        ranks' encoder states put back in order), as a single process would write them.
        """
        d, b = self.dist, self.batches
        ranks = d.all_gather_object({
            "torch_rng": torch.get_rng_state(), "sampler_rng": self.generator.get_state(),
            "batch_indices": b.indices if b.batch is not None else None, "t0": b.positions,
            "encoder_state": None if state is None else state.cpu().to_dict(),
        })
        extra = {"distributed": {"world_size": d.world_size, "sampling": self.config.distributed_sampling,
                                 "ranks": ranks}}
        if b.sharded and state is not None:
            extra["encoder_state"] = _unshard([r["encoder_state"] for r in ranks], b.indices.ndim - 1)
        return extra

    def save_checkpoint(self, path: str | os.PathLike | None = None) -> Path | None:
        """Write everything needed to resume, atomically; default ``out_dir/last.pt``."""
        if path is None:
            if self.out_dir is None:
                return None
            path = self.out_dir / "last.pt"
        self.model.check_finite(f"update {self.updates}")
        state = self.state_dict()
        if self.dist is None:
            return atomic_torch_save(state, path)
        written = atomic_torch_save(state, path) if self.dist.is_main else Path(path)
        self.dist.barrier()  # the file is complete before any rank goes on (or reads it)
        return written

    @classmethod
    def resume(cls, path: str | os.PathLike, dataset, out_dir=None, distributed=None,
               **config_overrides):
        """Rebuild a trainer from :meth:`save_checkpoint` and continue where it stopped.

        ``config_overrides`` may raise ``max_updates`` or change logging; the data must be the
        same dataset the run started with (in memory or memory-mapped: the fingerprint is the
        same). Across processes every rank reads the checkpoint (``distributed`` as in the
        constructor): a run with shard sampling resumes with any number of processes (one
        included), a run with independent sampling with as many as wrote it.
        """
        payload = read_checkpoint(path)
        if payload.get("format") != TRAINER_FORMAT:
            raise ValueError(f"{path} is not a torchrl-pcm trainer checkpoint (format {payload.get('format')!r})")
        model = PolicyConditionedWorldModel.from_checkpoint_dict(payload["model"], source=str(path))
        distributed = distributed_context(distributed)
        if distributed is not None:
            model.to(distributed.device)
        # checkpoints from before action_stride decoded every step, and had no encoder warm-up;
        # they resume as they trained
        saved = {"action_stride": 1, "encoder_warmup": 0, **payload["trainer_config"]}
        # a warm-up given as a fraction ends where it did, whatever max_updates the resume raises
        saved["encoder_warmup"] = TrainingConfig(**saved).warmup_updates
        config = TrainingConfig(**{**saved, **config_overrides})
        trainer = cls(model, dataset, config, out_dir=out_dir if out_dir is not None else Path(path).parent,
                      distributed=distributed)
        if trainer.data_fingerprint != payload["data_fingerprint"]:
            raise ValueError(
                f"{path} was trained on a different dataset (content fingerprint "
                f"{str(payload['data_fingerprint'])[:16]}..., this data "
                f"{trainer.data_fingerprint[:16]}...); resume with the same data"
            )
        trainer.optimizer.load_state_dict(payload["optimizer"])
        trainer.updates = payload["updates"]
        trainer.best_score = payload["best_score"]
        trainer.best_state = payload["best_state"]
        if payload["model"].get("format_version") == 1:  # a single model's run, before ensembles
            trainer.best_state = trainer.best_state and model.upgrade_state_dict(trainer.best_state)
            _upgrade_optimizer_state(trainer.optimizer)
        trainer.member_scores = payload.get("member_scores", torch.tensor([payload["best_score"]],
                                                                          dtype=torch.float64))
        trainer.bad_evals = payload["bad_evals"]
        trainer.warmup_end = payload.get("warmup_end", trainer.config.warmup_updates)
        trainer.loss.condition_on_policy = trainer._holdout_loss.condition_on_policy = payload.get(
            "condition_on_policy", True)
        trainer.history = list(payload["history"])
        torch.set_rng_state(payload["torch_rng"])
        trainer.generator.set_state(payload["sampler_rng"])
        idx, t0, enc = payload["batch_indices"], payload["t0"], payload["encoder_state"]
        if trainer.dist is not None or "distributed" in payload:
            idx, t0, enc = trainer._restore_rank(payload, path)
        if idx is not None:
            trainer.batches.set(idx, t0, None if enc is None else TensorDict(enc, batch_size=list(idx.shape)))
        return trainer

    def _restore_rank(self, payload: dict, path) -> tuple:
        """This rank's random streams and batch from a checkpoint; returns ``(indices, t0, encoder state)``."""
        saved = payload.get("distributed") or {"world_size": 1, "sampling": "shard", "ranks": None}
        world, rank = (1, 0) if self.dist is None else (self.dist.world_size, self.dist.rank)
        sampling = self.config.distributed_sampling
        if (saved["world_size"] > 1 and saved["sampling"] == "independent") or (world > 1 and sampling == "independent"):
            if (saved["world_size"], saved["sampling"]) != (world, sampling):
                raise ValueError(
                    f"{path} was written by {saved['world_size']} process(es) with "
                    f"distributed_sampling={saved['sampling']!r}; with independent sampling a run "
                    f"resumes only as it ran (here: {world} process(es), {sampling!r}): use "
                    f"torchrun --nproc_per_node {saved['world_size']}, or shard sampling")
            mine = saved["ranks"][rank]
            torch.set_rng_state(mine["torch_rng"])
            self.generator.set_state(mine["sampler_rng"])
            return mine["batch_indices"], mine.get("t0", payload["t0"]), mine["encoder_state"]
        # the whole batch's state (shard sampling, or one process): any number of ranks continues it
        if saved["ranks"] is not None and rank < len(saved["ranks"]):
            torch.set_rng_state(saved["ranks"][rank]["torch_rng"])
        elif rank > 0:
            torch.manual_seed(rank_seed(self.config.seed + self.updates, rank))
        return payload["batch_indices"], payload["t0"], payload["encoder_state"]


def _upgrade_optimizer_state(optimizer: torch.optim.Optimizer) -> None:
    """Give Adam's moments of a format-1 run the member dimension its parameters now have."""
    for group in optimizer.param_groups:
        for param in group["params"]:
            for key, value in optimizer.state.get(param, {}).items():
                if torch.is_tensor(value) and value.shape != param.shape and value.numel() == param.numel():
                    optimizer.state[param][key] = value.reshape(param.shape)


def data_fingerprint(dataset) -> str:
    """SHA-256 of a dataset's transitions (every tensor, in key order): resume checks it.

    A memory-mapped dataset is hashed block by block from its files, to the same digest as the
    same data in memory.

    Examples:
        >>> from torchrl_pcm.data import TrajectoryDataset, collect
        >>> from torchrl_pcm.policies import ZeroPolicy
        >>> td = collect("Hopper-v5", {"zero": ZeroPolicy(3)}, num_episodes=2, max_steps=5, progress=False)
        >>> a = data_fingerprint(TrajectoryDataset(td)); td["next", "reward"][0] += 1
        >>> a == data_fingerprint(TrajectoryDataset(td)), len(a)
        (False, 64)
    """
    h = hashlib.sha256()
    for key in sorted(dataset._field_keys(), key=str):
        h.update(str(key).encode())
        for block in dataset._field_blocks(key):
            h.update(block.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _unshard(parts: list, dim: int):
    """One tensor (or nested dict of them) from every rank's share along ``dim`` (rank ``r``
    holds positions ``r, r + W, ...``), in the whole batch's order."""
    if isinstance(parts[0], dict):
        return {k: _unshard([p[k] for p in parts], dim) for k in parts[0]}
    total = sum(p.shape[dim] for p in parts)
    shape = list(parts[0].shape)
    shape[dim] = total
    out = parts[0].new_empty(shape)
    for rank, part in enumerate(parts):
        out.index_copy_(dim, torch.arange(rank, total, len(parts)), part)
    return out
