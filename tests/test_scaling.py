"""Datasets larger than RAM and training across processes (issue 14).

A memory-mapped dataset is the in-memory dataset read another way: the same rows, episodes,
statistics and fingerprint, and training on it gives the same weights. Two processes under
``torchrun`` (gloo, CPU) with shard sampling train to the single-process weights within
``DDP_ATOL``; their checkpoints resume, in one process or in two. Resident memory staying flat is
measured by ``benchmarks/memmap_training.py``, not tested.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests import ddp_worker
from tests.data.helpers import transitions
from torchrl_pcm.data import DatasetInfo, TrajectoryDataset
from torchrl_pcm.data.memmap import MemmapTrajectoryDataset
from torchrl_pcm.data.writer import DatasetWriter
from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model, data_fingerprint
from torchrl_pcm.world_model import PolicyConditionedWorldModel

REPO = Path(__file__).resolve().parents[1]
#: weights of a 2-process shard run against one process, after 16 updates: float rounding of the
#: all-reduced sums (measured: below 1e-6)
DDP_ATOL = 1e-5
SMALL = dict(hidden_size=32, encoder_hidden_size=16, embedding_size=8, decoder_hidden_size=32)


def _transitions():
    lengths = torch.randint(8, 40, (24,), generator=torch.Generator().manual_seed(0)).tolist()
    return transitions(lengths, obs_dim=11, act_dim=3, seed=1, policy_ids=[i % 3 for i in range(24)],
                       terminated_last=[i % 2 == 0 for i in range(24)])


@pytest.fixture(scope="module")
def dataset():
    return TrajectoryDataset(_transitions(), info=DatasetInfo(env_id="Hopper-v5", policy_names=["a", "b", "c"]))


@pytest.fixture(scope="module")
def saved(dataset, tmp_path_factory):
    return dataset.save(tmp_path_factory.mktemp("scaling") / "data")


def digest(directory) -> dict:
    return {str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(Path(directory).rglob("*")) if p.is_file()}


def assert_same(a: dict, b: dict, atol: float = 0.0):
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=atol, msg=lambda m, key=key: f"{key}: {m}")


# ---------------------------------------------------------------------------- memory-mapped data
def test_memmap_dataset_equals_the_in_memory_one(dataset, saved):
    before = digest(saved)
    mm = TrajectoryDataset.load(saved, mmap=True)
    assert isinstance(mm, MemmapTrajectoryDataset) and mm.info == dataset.info
    for key in dataset.data.keys(True, True):
        assert torch.equal(mm.data[key], dataset.data[key]) and mm.data[key].dtype == dataset.data[key].dtype, key
    for name in ("episode_bounds", "episode_ids", "episode_policy_ids", "initial_observations"):
        assert torch.equal(getattr(mm, name), getattr(dataset, name)), name
    assert (mm.episodes([5, 0, 5]) == dataset.episodes([5, 0, 5])).all()
    assert mm.stats.to_dict() == dataset.stats.to_dict()
    assert data_fingerprint(mm) == data_fingerprint(dataset)
    for by in ("episodes", "policies"):
        (train, hold), (mtrain, mhold) = dataset.split(0.25, seed=3, by=by), mm.split(0.25, seed=3, by=by)
        assert isinstance(mtrain, MemmapTrajectoryDataset)
        for a, b in ((train, mtrain), (hold, mhold)):
            assert torch.equal(a.episode_bounds, b.episode_bounds) and (a.padded == b.padded).all()
            assert (a.data == b.data).all() and a.stats.to_dict() == b.stats.to_dict()
    mm.data["observation"].add_(1.0)  # a copy-on-write map: the files never change
    assert digest(saved) == before


def test_block_by_block_passes_agree_with_the_whole(dataset, saved, tmp_path, monkeypatch):
    monkeypatch.setattr("torchrl_pcm.data.memmap.BLOCK_ROWS", 50)  # many blocks, episodes cut at ends
    mm = TrajectoryDataset.load(saved, mmap=True)
    assert len(list(mm._row_blocks())) > 5 and torch.equal(mm.episode_bounds, dataset.episode_bounds)
    for name, value in dataset.stats.to_dict().items():
        torch.testing.assert_close(torch.as_tensor(getattr(mm.stats, name)), torch.as_tensor(value), rtol=1e-6, atol=1e-7)
    assert data_fingerprint(mm) == data_fingerprint(dataset)
    assert digest(mm.save(tmp_path / "copy")) == digest(saved)  # streamed save: the same files
    # within from_members' tolerance: a seed trained on the memory-mapped copy joins one trained in RAM
    joined = PolicyConditionedWorldModel.from_members([build_model(dataset, **SMALL), build_model(mm, **SMALL)])
    assert joined.ensemble_size == 2


def test_writer_appends_what_save_writes(dataset, saved, tmp_path):
    td = _transitions()
    rows = dataset.episode_bounds
    cuts = [0, int(rows[7].sum()), int(rows[15].sum()), len(td)]
    with DatasetWriter(tmp_path / "parts", info=dataset.info) as writer:
        for start, stop in zip(cuts, cuts[1:]):
            writer.append(td[start:stop])
    assert digest(tmp_path / "parts") == digest(saved)
    with pytest.raises(ValueError, match="starts at episode 0 but the previous part ended at episode 7"), \
            DatasetWriter(tmp_path / "bad", info=dataset.info) as writer:
        writer.append(td[:cuts[1]])
        writer.append(td[:cuts[1]])  # an error inside the block: nothing is left behind
    assert not (tmp_path / "bad").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["parts"]


def test_memmap_load_names_a_corrupted_file(saved, tmp_path):
    import shutil

    copy = Path(shutil.copytree(saved, tmp_path / "d"))
    reward = copy / "data" / "next" / "reward.memmap"
    raw = bytearray(reward.read_bytes())
    raw[0] ^= 0xFF
    reward.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"reward\.memmap: contents do not match the SHA-256"):
        TrajectoryDataset.load(copy, mmap=True)


def _train(data, ensemble_size=1, out_dir=None, **kw):
    torch.manual_seed(0)
    model = build_model(data, ensemble_size=ensemble_size, **SMALL)
    # with an encoder warm-up, as a count: the runs cut short for a resume end it where the whole run does
    config = TrainingConfig(**{"max_updates": 20, "eval_every": 5, "batch_episodes": 5, "chunk_len": 12,
                               "logger": None, "progress": False, "encoder_warmup": 6, **kw})
    trainer = WorldModelTrainer(model, data, config, out_dir=out_dir)
    return trainer, trainer.fit()


@pytest.mark.parametrize("ensemble_size, kw", [(1, {}), (2, {"bootstrap": True, "selection_metric": "replay_mse"}),
                                                (2, {"batch_composition": "streams", "bootstrap": True})],
                         ids=["single", "ensemble", "ensemble-streams"])
def test_training_from_memmap_gives_the_same_weights(dataset, saved, ensemble_size, kw):
    mm = TrajectoryDataset.load(saved, mmap=True)
    ref_trainer, ref = _train(dataset, ensemble_size, **kw)
    trainer, model = _train(mm, ensemble_size, **kw)
    assert trainer.batches.data is None  # nothing padded whole: every batch gathered its episodes
    def scores(history):  # every entry but the CPU time it took
        return [{k: v for k, v in h.items() if k != "cpu_s"} for h in history]

    assert scores(trainer.history) == scores(ref_trainer.history)
    assert_same(model.state_dict(), ref.state_dict())


def test_an_in_memory_run_resumes_on_memmap_data(dataset, saved, tmp_path):
    _, whole = _train(dataset)
    _train(dataset, max_updates=8, checkpoint_every=4, out_dir=tmp_path)
    resumed = WorldModelTrainer.resume(tmp_path / "last.pt", TrajectoryDataset.load(saved, mmap=True), max_updates=20)
    assert_same(resumed.fit().state_dict(), whole.state_dict())


# ---------------------------------------------------------------------------- two processes
@pytest.fixture(scope="module")
def ddp_run(saved, tmp_path_factory):
    """Every two-process run of tests/ddp_worker.py, in one ``torchrun`` (about 15 s on 2 cores)."""
    out = tmp_path_factory.mktemp("ddp")
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         str(REPO / "tests" / "ddp_worker.py"), str(saved), str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=300,
        env={**__import__("os").environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    return out


def _weights(out, name):
    main = torch.load(out / f"{name}.pt", weights_only=True)
    assert_same(torch.load(out / f"{name}.rank1.pt", weights_only=True), main)  # the ranks agree exactly
    return main


def _one_process(data, ensemble_size=1, **kw):
    trainer = WorldModelTrainer(ddp_worker.model_for(data, ensemble_size), data, ddp_worker.config(**kw))
    return trainer.fit().state_dict()


@pytest.mark.parametrize("name, ensemble_size, kw", [("shard", 1, {}), ("shard_ensemble", 2, {"bootstrap": True}),
                                                      ("shard_streams", 1, {"batch_composition": "streams"}),
                                                      # the open-loop term's counts all-reduced per horizon
                                                      ("shard_rollout", 1, {"rollout_steps": 3})])
def test_two_processes_match_one_process(ddp_run, dataset, name, ensemble_size, kw):
    assert_same(_weights(ddp_run, name), _one_process(dataset, ensemble_size, **kw), atol=DDP_ATOL)


def test_a_two_process_checkpoint_resumes_in_one_process(ddp_run, dataset):
    payload = torch.load(ddp_run / "shard_half" / "last.pt", weights_only=True)
    assert payload["updates"] == ddp_worker.HALF and payload["distributed"]["world_size"] == 2
    assert (ddp_run / "shard_half" / "best.pt").is_file()
    resumed = WorldModelTrainer.resume(ddp_run / "shard_half" / "last.pt", dataset, out_dir=ddp_run / "resumed",
                                       max_updates=ddp_worker.UPDATES)
    assert_same(resumed.fit().state_dict(), _one_process(dataset), atol=DDP_ATOL)


def test_independent_sampling_resumes_exactly_with_two_processes(ddp_run, dataset):
    whole = _weights(ddp_run, "independent")
    assert_same(_weights(ddp_run, "independent_resumed"), whole)
    # its own episodes: not the shard run's (which are the single process's)
    assert not torch.equal(whole["dynamics.input_layer.weight"], _weights(ddp_run, "shard")["dynamics.input_layer.weight"])
    with pytest.raises(ValueError, match="torchrun --nproc_per_node 2"):
        WorldModelTrainer.resume(ddp_run / "independent_half" / "last.pt", dataset, out_dir=ddp_run / "x")


def test_independent_streams_resume_exactly_with_two_processes(ddp_run):
    whole = _weights(ddp_run, "independent_streams")
    assert_same(_weights(ddp_run, "independent_streams_resumed"), whole)
    assert not torch.equal(whole["dynamics.input_layer.weight"],
                           _weights(ddp_run, "independent")["dynamics.input_layer.weight"])


def test_torchrun_command_line_trains_memmapped_and_resumes(ddp_run):
    from torchrl_pcm.world_model import PolicyConditionedWorldModel

    payload = torch.load(ddp_run / "cli" / "last.pt", weights_only=True)
    assert payload["updates"] == ddp_worker.UPDATES and payload["distributed"]["world_size"] == 2
    assert PolicyConditionedWorldModel.load(ddp_run / "cli.pt").config.obs_dim == 11
