"""Training across processes: the process group a :class:`WorldModelTrainer` trains in.

Launch one process per core or GPU with ``torchrun``; each joins the group torchrun describes in
its environment (``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``, ...)::

    torchrun --nproc_per_node 2 -m torchrl_pcm.cli train --data DIR --out model.pt --distributed

The trainer then wraps its loss in :class:`torch.nn.parallel.DistributedDataParallel`: every rank
holds the whole model, trains on its own share of each batch's episodes (gloo on CPU, NCCL on
GPU all-reduce the gradients), and the ranks stay identical. ``TrainingConfig.batch_episodes`` is
the batch of all ranks together, and each term of the loss is normalised by the step counts of
that whole batch (:attr:`~torchrl_pcm.objectives.PCMLoss.count_reducer`), so the summed gradient
is the gradient a single process computes on the same episodes. How ranks choose episodes is
``TrainingConfig.distributed_sampling``:

- ``"independent"`` (default): each rank draws its share from its own random stream;
- ``"shard"``: every rank draws the whole batch from the common stream and keeps its share
  (rank ``r`` of ``W``: episodes ``r, r + W, ...``), so a run equals the single-process run with
  the same seed up to float rounding (tested to ``1e-5`` on the weights), and its checkpoints
  resume with any number of processes.

Rank 0 alone writes checkpoints, logs and the progress bar; every rank reads a checkpoint to
resume. Holdout evaluation is split across ranks and its sums all-reduced, so every rank takes
the same early-stopping decisions.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import torch
import torch.distributed as dist

__all__ = ["DistributedContext", "distributed_context", "init_distributed", "rank_seed"]


@dataclasses.dataclass
class DistributedContext:
    """This process's place in an initialised ``torch.distributed`` group.

    Args:
        rank: this process's rank, ``0 .. world_size - 1``.
        world_size: the number of processes.
        device: where this rank's model and batches live (``cuda:LOCAL_RANK`` with NCCL).
        backend: ``"gloo"`` or ``"nccl"``.

    Examples:
        >>> DistributedContext(rank=1, world_size=2, device=torch.device("cpu"), backend="gloo").is_main
        False
    """

    rank: int
    world_size: int
    device: torch.device
    backend: str

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that writes checkpoints and logs."""
        return self.rank == 0

    def all_reduce(self, tensor: torch.Tensor, op: str = "sum") -> torch.Tensor:
        """``tensor`` reduced over every rank (``"sum"`` or ``"max"``), a new tensor on its device."""
        reduce_op = {"sum": dist.ReduceOp.SUM, "max": dist.ReduceOp.MAX}[op]
        out = tensor.detach().to(self.device if self.backend == "nccl" else "cpu", copy=True)
        dist.all_reduce(out, op=reduce_op)
        return out.to(tensor.device)

    def all_gather_object(self, obj) -> list:
        """Every rank's ``obj``, in rank order (pickled between this run's own processes)."""
        out = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def barrier(self) -> None:
        dist.barrier()

    def shard(self, indices: torch.Tensor) -> torch.Tensor:
        """This rank's share of a batch's episodes (the last dimension): ``rank, rank + W, ...``."""
        return indices[..., self.rank::self.world_size]

    def share(self, batch: int) -> int:
        """How many of ``batch`` episodes this rank trains on."""
        return len(range(self.rank, batch, self.world_size))


def init_distributed(backend: str | None = None) -> DistributedContext:
    """Join the process group ``torchrun`` set up (``env://``), or describe the one already joined.

    Args:
        backend: ``"gloo"`` or ``"nccl"``; default NCCL when CUDA is available, else gloo.

    Raises:
        ValueError: not started by ``torchrun`` (no ``RANK``/``WORLD_SIZE`` in the
            environment) and no process group initialised.

    Examples:
        >>> # torchrun --nproc_per_node 2 my_script.py, and in my_script.py:
        >>> # ctx = init_distributed(); trainer = WorldModelTrainer(model, data, config, distributed=ctx)
    """
    if not dist.is_available():  # pragma: no cover - torch builds without distributed
        raise RuntimeError("this torch build has no torch.distributed")
    if not dist.is_initialized():
        if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
            raise ValueError(
                "--distributed needs the environment torchrun sets (RANK, WORLD_SIZE, MASTER_ADDR, "
                "MASTER_PORT); start the command with `torchrun --nproc_per_node N -m torchrl_pcm.cli "
                "train ... --distributed`"
            )
        if backend is None:
            backend = "nccl" if torch.cuda.is_available() else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
        dist.init_process_group(backend=backend)
    backend = dist.get_backend()
    device = torch.device("cuda", torch.cuda.current_device()) if backend == "nccl" else torch.device("cpu")
    return DistributedContext(rank=dist.get_rank(), world_size=dist.get_world_size(), device=device,
                              backend=backend)


def distributed_context(distributed) -> DistributedContext | None:
    """What a ``distributed=`` argument means: ``None`` / ``False``: one process; ``True``: join
    torchrun's process group (:func:`init_distributed`); a :class:`DistributedContext`: itself.

    Examples:
        >>> distributed_context(None) is None, distributed_context(False) is None
        (True, True)
    """
    if distributed is None or distributed is False:
        return None
    if distributed is True:
        return init_distributed()
    return distributed


def rank_seed(seed: int, rank: int) -> int:
    """The seed of rank ``rank``'s own streams: ``seed`` itself on rank 0, else a mix of both.

    Examples:
        >>> rank_seed(3, 0), rank_seed(3, 1) != rank_seed(4, 0)
        (3, True)
    """
    if rank == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed), int(rank)]).generate_state(1, dtype=np.uint64)[0] >> 1)
