"""Saving and loading datasets: round trip, and loading that never writes, never unpickles and
rejects a truncated, corrupted or inconsistent directory with an error naming the file."""

from __future__ import annotations

import hashlib
import json
import pickle

import pytest
import torch

from tests.data.helpers import transitions
from torchrl_pcm.data import DatasetInfo, TrajectoryDataset
from torchrl_pcm.data.storage import FORMAT

INFO = DatasetInfo(env_id="Synthetic-v0", policy_names=["a", "b"])


@pytest.fixture
def ds():
    td = transitions([4, 7, 2, 5, 3], terminated_last=[True, False, True, False, True], policy_ids=[0, 0, 1, 1, 1])
    return TrajectoryDataset(td, info=INFO)


@pytest.fixture
def saved(ds, tmp_path):
    return ds.save(tmp_path / "data")


def digest(directory) -> dict:
    """Path -> (size, SHA-256) of every file under ``directory``."""
    return {str(p.relative_to(directory)): (p.stat().st_size, hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(directory.rglob("*")) if p.is_file()}


def test_save_load_roundtrip(ds, tmp_path):
    target = tmp_path / "data"
    ds.save(target)
    meta = json.loads((target / "dataset.json").read_text())
    assert meta["format"] == FORMAT and meta["num_transitions"] == len(ds)
    loaded = TrajectoryDataset.load(target)
    assert loaded.info == ds.info and loaded.info.policy_names == ["a", "b"]
    for key in ds.data.keys(include_nested=True, leaves_only=True):
        assert torch.equal(loaded.data[key], ds.data[key]), key
        assert loaded.data[key].dtype == ds.data[key].dtype, key
    assert loaded.episode_bounds.tolist() == ds.episode_bounds.tolist()
    with pytest.raises(FileExistsError, match="not empty"):
        ds.save(target)
    sub = ds.subset([0])
    sub.save(target, overwrite=True)
    assert TrajectoryDataset.load(target).num_episodes == 1
    # no temporary directories left beside the target
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]


def test_load_rejects_non_dataset(tmp_path):
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(FileNotFoundError, match=str(tmp_path)):
        TrajectoryDataset.load(tmp_path)


def test_loading_never_writes_even_to_a_truncated_file(saved):
    """A memmap opened for writing grows a short file back with zeros; loading must not."""
    before = digest(saved)
    loaded = TrajectoryDataset.load(saved)
    loaded.data["observation"].add_(1.0)  # the loaded tensors live in memory, not in the files
    assert digest(saved) == before
    obs = saved / "data" / "observation.memmap"
    obs.write_bytes(obs.read_bytes()[:-40])
    truncated = digest(saved)
    with pytest.raises(ValueError, match=r"observation\.memmap.*bytes, expected .*truncated"):
        TrajectoryDataset.load(saved)
    assert digest(saved) == truncated


def test_missing_file_is_named(saved):
    (saved / "data" / "next" / "reward.memmap").unlink()
    with pytest.raises(ValueError, match=r"reward\.memmap.*missing"):
        TrajectoryDataset.load(saved)


def test_corrupted_file_is_named(saved):
    path = saved / "data" / "action.memmap"
    raw = bytearray(path.read_bytes())
    raw[5] ^= 0xFF  # same size, different contents
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"action\.memmap.*SHA-256.*corrupted"):
        TrajectoryDataset.load(saved)


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(num_transitions=m["num_transitions"] + 1), r"observation\.memmap.*shape.*21.*22 transitions"),
    (lambda m: m.update(obs_dim=4), r"observation\.memmap.*expected \[21, 4\]"),
    (lambda m: m.update(num_episodes=4), r"says 4 episodes.*holds 5 episodes"),
    (lambda m: m["fields"]["episode"].update(dtype="float32"), r"episode\.memmap.*dtype 'float32'.*expected 'int64'"),
    (lambda m: m["fields"]["next/reward"].update(shape=[21]), r"reward\.memmap.*shape \[21\]"),
    (lambda m: m["fields"].pop("policy_id"), r"missing \['policy_id'\]"),
    (lambda m: m["fields"].update(extra=dict(m["fields"]["episode"])), r"unexpected \['extra'\]"),
    (lambda m: m["fields"]["action"].update(file="../../outside.memmap"), r"outside\.memmap.*missing"),
])
def test_dataset_json_is_cross_checked(saved, edit, message):
    meta_path = saved / "dataset.json"
    meta = json.loads(meta_path.read_text())
    edit(meta)
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=message):
        TrajectoryDataset.load(saved)


def test_invalid_json_is_named(saved):
    (saved / "dataset.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"dataset\.json is not valid JSON"):
        TrajectoryDataset.load(saved)


def _write_format_1(ds, directory, extra=None):
    """The first on-disk format: a tensordict memmap plus dataset.json without a field table."""
    data = ds.data.clone()
    for name, value in (extra or {}).items():
        data.set_non_tensor(name, value)
    data.memmap(str(directory / "data"))
    meta = {"format": "torchrl_pcm.trajectory-dataset/1", "info": ds.info.to_dict(),
            "num_transitions": len(ds), "num_episodes": ds.num_episodes,
            "obs_dim": ds.obs_dim, "act_dim": ds.act_dim}
    (directory / "dataset.json").write_text(json.dumps(meta))
    return directory


def test_format_1_still_loads(ds, tmp_path):
    path = _write_format_1(ds, tmp_path / "old")
    before = digest(path)
    loaded = TrajectoryDataset.load(path)
    for key in ds.data.keys(include_nested=True, leaves_only=True):
        assert torch.equal(loaded.data[key], ds.data[key]), key
    assert digest(path) == before


class Tripwire:
    """Records being unpickled (which would mean loading ran code from the file)."""

    unpickled = False

    def __setstate__(self, state):
        type(self).unpickled = True


def test_pickled_field_is_rejected_without_unpickling(ds, tmp_path):
    path = _write_format_1(ds, tmp_path / "old", extra={"payload": Tripwire()})
    assert (path / "data" / "payload" / "other.pickle").is_file()
    Tripwire.unpickled = False
    with pytest.raises(ValueError, match=r"'payload' is a pickled field.*never unpickles"):
        TrajectoryDataset.load(path)
    assert not Tripwire.unpickled


def test_load_uses_no_pickle_at_all(saved, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("loading a dataset must not unpickle")

    for module, name in ((pickle, "load"), (pickle, "loads"), (pickle, "Unpickler"), (torch, "load")):
        monkeypatch.setattr(module, name, refuse)
    assert TrajectoryDataset.load(saved).num_episodes == 5
