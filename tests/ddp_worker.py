"""The work of one rank in tests/test_scaling.py's two-process runs (started by ``torchrun``).

Run only as a script (doctest collection imports every tests/ module):
``torchrun --standalone --nproc_per_node 2 tests/ddp_worker.py DATA_DIR OUT_DIR``. Every run
shares one process group; rank 0 writes each run's final weights to ``OUT_DIR/NAME.pt`` and
rank 1 its own to ``OUT_DIR/NAME.rank1.pt`` (the ranks must agree).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

#: the test's settings: a tiny model without dropout (dropout masks differ between a batch
#: split over ranks and the whole batch in one process, nothing else does)
MODEL = dict(hidden_size=32, encoder_hidden_size=16, embedding_size=8, decoder_hidden_size=32, dropout=0.0)
CONFIG = dict(batch_episodes=6, chunk_len=16, eval_every=6, logger=None, progress=False, seed=5,
              batch_composition="episodes")
UPDATES, HALF = 16, 8


def config(**kw):
    from torchrl_pcm.training import TrainingConfig

    return TrainingConfig(**{**CONFIG, "max_updates": UPDATES, **kw})


def model_for(data, ensemble_size=1):
    from torchrl_pcm.training import build_model

    torch.manual_seed(0)
    return build_model(data, ensemble_size=ensemble_size, **MODEL)


def main(data_dir: str, out: str) -> None:
    from torchrl_pcm.cli import main as cli
    from torchrl_pcm.data import TrajectoryDataset
    from torchrl_pcm.training import WorldModelTrainer
    from torchrl_pcm.training.distributed import init_distributed

    torch.set_num_threads(1)
    ctx = init_distributed()
    out = Path(out)
    data = TrajectoryDataset.load(data_dir, mmap=True)

    def save(name, model):
        suffix = "" if ctx.is_main else f".rank{ctx.rank}"
        torch.save(model.state_dict(), out / f"{name}{suffix}.pt")

    # shard sampling: the single-process run's batches split over the ranks
    for name, K, kw in (("shard", 1, {}), ("shard_ensemble", 2, {"bootstrap": True}),
                        ("shard_streams", 1, {"batch_composition": "streams"}),
                        ("shard_rollout", 1, {"rollout_steps": 3})):
        trainer = WorldModelTrainer(model_for(data, K), data, config(distributed_sampling="shard", **kw),
                                    distributed=ctx)
        save(name, trainer.fit())
    # half a run with shard sampling; the test resumes its checkpoint in one process
    WorldModelTrainer(model_for(data), data, config(distributed_sampling="shard", max_updates=HALF),
                      out_dir=out / "shard_half", distributed=ctx).fit()
    # independent sampling: uninterrupted, and interrupted at HALF then resumed by both ranks
    save("independent", WorldModelTrainer(model_for(data), data, config(), distributed=ctx).fit())
    WorldModelTrainer(model_for(data), data, config(max_updates=HALF), out_dir=out / "independent_half",
                      distributed=ctx).fit()
    resumed = WorldModelTrainer.resume(out / "independent_half" / "last.pt", data, distributed=ctx,
                                       max_updates=UPDATES)
    save("independent_resumed", resumed.fit())
    # the same with streams: each rank's streams (positions included) resume where they were
    streams = {"batch_composition": "streams"}
    save("independent_streams", WorldModelTrainer(model_for(data), data, config(**streams), distributed=ctx).fit())
    WorldModelTrainer(model_for(data), data, config(max_updates=HALF, **streams),
                      out_dir=out / "independent_streams_half", distributed=ctx).fit()
    resumed = WorldModelTrainer.resume(out / "independent_streams_half" / "last.pt", data, distributed=ctx,
                                       max_updates=UPDATES)
    save("independent_streams_resumed", resumed.fit())
    # the command line, as torchrun runs it, memory-mapped, then resumed from its checkpoint
    train = ["train", "--data", data_dir, "--out", str(out / "cli.pt"), "--distributed", "--mmap",
             "--batch-episodes", "4", "--chunk-len", "16", "--eval-every", "4", "--checkpoint-every", "4",
             "--logger", "none", "--quiet"]
    assert cli([*train, "--max-updates", str(HALF)]) == 0
    assert cli([*train, "--max-updates", str(UPDATES), "--resume", str(out / "cli" / "last.pt")]) == 0
    torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main(*sys.argv[1:3])
