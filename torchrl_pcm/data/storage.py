"""Saving and loading a :class:`TrajectoryDataset`: raw tensor files plus ``dataset.json``.

A saved dataset is a directory::

    dataset.json            format, DatasetInfo, counts, and one entry per field:
                            its file, shape, dtype, size in bytes and SHA-256
    data/observation.memmap the raw little-endian bytes of each tensor (C order)
    data/next/reward.memmap ...

Loading reads tensors only: no pickle, no ``torch.load``, no class named by a file. It opens
every file read-only and copies it into memory, so neither loading nor later edits of the loaded
dataset ever write to the directory. Before reading, every file is checked against
``dataset.json`` (the expected set of fields, shapes, dtypes, sizes and hashes), and the counts
in ``dataset.json`` against the loaded data; a mismatch is an error naming the file.

Datasets of the first format (``torchrl_pcm.trajectory-dataset/1``, a tensordict memmap) load
through the same checks, their fields described by tensordict's ``meta.json`` files, which are
parsed as JSON: a non-tensor (e.g. pickled) field is refused, naming it.

Writing lives in :mod:`torchrl_pcm.data.writer` (:func:`~torchrl_pcm.data.writer.save_dataset`,
and :class:`~torchrl_pcm.data.writer.DatasetWriter` for data larger than memory, in pieces: the
same files). ``load_dataset(directory, mmap=True)`` reads them as a
:class:`~torchrl_pcm.data.memmap.MemmapTrajectoryDataset` that maps the files instead of copying
them.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import torch

from torchrl_pcm import keys
from torchrl_pcm.data.info import DatasetInfo

__all__ = ["FORMAT", "load_dataset"]

FORMAT = "torchrl_pcm.trajectory-dataset/2"
FORMAT_V1 = "torchrl_pcm.trajectory-dataset/1"
META_FILE = "dataset.json"
DATA_DIR = "data"

_DTYPES = {"float32": torch.float32, "bool": torch.bool, "int64": torch.int64}
#: every field a saved dataset holds: key -> (dtype, trailing shape; "obs"/"act" name a dim)
_FIELDS = {
    keys.OBSERVATION: ("float32", ("obs",)),
    keys.ACTION: ("float32", ("act",)),
    keys.NEXT_OBSERVATION: ("float32", ("obs",)),
    keys.REWARD: ("float32", (1,)),
    keys.TERMINATED: ("bool", (1,)),
    keys.TRUNCATED: ("bool", (1,)),
    keys.DONE: ("bool", (1,)),
    keys.VALID_NEXT: ("bool", ()),
    "episode": ("int64", ()),
    "policy_id": ("int64", ()),
}


def _tuple_key(key) -> tuple:
    return key if isinstance(key, tuple) else (key,)


def _file_of(key) -> str:
    return "/".join((DATA_DIR, *_tuple_key(key))) + ".memmap"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_json(path: Path) -> dict:
    try:
        payload = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from err
    if not isinstance(payload, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(payload).__name__}")
    return payload


def _v1_fields(data_dir: Path) -> dict:
    """Field table of a format-1 dataset, from tensordict's ``meta.json`` files (JSON only)."""
    fields = {}

    def walk(folder: Path, prefix: tuple):
        meta_path = folder / "meta.json"
        if not meta_path.is_file():
            raise ValueError(f"{meta_path} is missing: the dataset is truncated or corrupted")
        meta = _read_json(meta_path)
        for name, entry in meta.items():
            if not isinstance(entry, dict):
                continue  # the container's own shape, device, type
            key = "/".join((*prefix, name))
            if "dtype" in entry and "shape" in entry:
                fields[key] = {"file": str((folder / f"{name}.memmap").relative_to(data_dir.parent)),
                               "shape": entry["shape"], "dtype": str(entry["dtype"]).removeprefix("torch.")}
            elif entry.get("type") == "TensorDict":
                walk(folder / name, (*prefix, name))
            else:
                pickled = (folder / name / "other.pickle").exists()
                raise ValueError(
                    f"{folder / name}: field {key!r} is {'a pickled' if pickled else 'a non-tensor'} "
                    f"field ({entry.get('type', 'unknown type')}); a dataset holds tensors only and "
                    "loading never unpickles anything"
                )

    walk(data_dir, ())
    return fields


def _expected_shape(key, n: int, meta: dict) -> list[int]:
    dims = {"obs": meta.get("obs_dim"), "act": meta.get("act_dim")}
    return [n, *(dims.get(d, d) for d in _FIELDS[key][1])]


def _field_path(root: Path, name: str, entry: dict, key, meta: dict) -> Path:
    """The checked file of one field: dtype, shape, size and hash as ``dataset.json`` says."""
    path = root / str(entry.get("file", ""))
    want_dtype = _FIELDS[key][0]
    shape = entry.get("shape")
    if entry.get("dtype") != want_dtype:
        raise ValueError(f"{path}: field {name!r} has dtype {entry.get('dtype')!r} in the metadata, expected {want_dtype!r}")
    want_shape = _expected_shape(key, int(meta["num_transitions"]), meta)
    if shape != want_shape:
        raise ValueError(
            f"{path}: field {name!r} has shape {shape} in the metadata but {META_FILE} describes "
            f"{meta['num_transitions']} transitions (obs_dim {meta.get('obs_dim')}, act_dim "
            f"{meta.get('act_dim')}): expected {want_shape}"
        )
    if not path.resolve().is_relative_to(root.resolve()) or not path.is_file():
        raise ValueError(f"{path}: the file of field {name!r} is missing: the dataset is truncated or corrupted")
    dtype = _DTYPES[want_dtype]
    expected = int(np.prod(shape)) * torch.empty((), dtype=dtype).element_size()
    size = path.stat().st_size
    if size != expected or ("nbytes" in entry and entry["nbytes"] != expected):
        raise ValueError(
            f"{path}: {size} bytes, expected {expected} ({shape} {want_dtype}): the dataset is "
            "truncated or corrupted"
        )
    if "sha256" in entry and _sha256(path) != entry["sha256"]:
        raise ValueError(f"{path}: contents do not match the SHA-256 in {META_FILE}: the dataset is corrupted")
    return path


def _read_field(root: Path, name: str, entry: dict, key, meta: dict) -> torch.Tensor:
    path = _field_path(root, name, entry, key, meta)
    want_dtype, shape = _FIELDS[key][0], entry["shape"]
    np_dtype = np.dtype(want_dtype).newbyteorder("<")
    with open(path, "rb") as f:  # read-only, copied into memory
        array = np.fromfile(f, dtype=np_dtype, count=int(np.prod(shape)))
    return torch.from_numpy(array.astype(np_dtype.newbyteorder("="), copy=True).reshape(shape))


def load_dataset(directory: str | os.PathLike, cls=None, mmap: bool = False):
    """Load a dataset written by :func:`save_dataset` (see :meth:`TrajectoryDataset.load`).

    Examples:
        >>> # ds = load_dataset("runs/hopper-data")
    """
    from tensordict import TensorDict

    if mmap:
        from torchrl_pcm.data.memmap import MemmapTrajectoryDataset

        return MemmapTrajectoryDataset(directory)
    if cls is None:
        from torchrl_pcm.data.dataset import TrajectoryDataset as cls
    root = Path(directory)
    meta, fields, by_name = _read_meta(root)
    n = meta["num_transitions"]
    data = TensorDict({}, batch_size=[n])
    for name, key in by_name.items():
        data.set(key, _read_field(root, name, fields[name], key, meta))
    dataset = cls(data, info=DatasetInfo.from_dict(meta["info"]))
    _check_counts(root, meta, dataset)
    return dataset


def _read_meta(root: Path) -> tuple[dict, dict, dict]:
    """``dataset.json`` checked: ``(meta, fields by name, key of each field name)``."""
    meta_file = root / META_FILE
    if not meta_file.is_file() or not (root / DATA_DIR).is_dir():
        raise FileNotFoundError(
            f"{root} is not a TrajectoryDataset directory (expected {META_FILE} and {DATA_DIR}/ in it)"
        )
    meta = _read_json(meta_file)
    fmt = meta.get("format")
    if fmt not in (FORMAT, FORMAT_V1):
        raise ValueError(f"{meta_file}: unknown format {fmt!r}, expected {FORMAT!r}")
    for name in ("num_transitions", "num_episodes", "obs_dim", "act_dim"):
        if not isinstance(meta.get(name), int) or meta[name] < 1:
            raise ValueError(f"{meta_file}: {name!r} must be a positive integer, got {meta.get(name)!r}")
    if not isinstance(meta.get("info"), dict):
        raise ValueError(f"{meta_file}: 'info' must be a JSON object, got {meta.get('info')!r}")
    fields = meta.get("fields") if fmt == FORMAT else _v1_fields(root / DATA_DIR)
    if not isinstance(fields, dict):
        raise ValueError(f"{meta_file}: 'fields' must be a JSON object, got {fields!r}")
    by_name = {"/".join(_tuple_key(k)): k for k in _FIELDS}
    unexpected = sorted(set(fields) - set(by_name))
    missing = sorted(set(by_name) - set(fields))
    if unexpected or missing:
        raise ValueError(
            f"{meta_file}: the saved fields do not match a TrajectoryDataset's"
            + (f"; missing {missing}" if missing else "") + (f"; unexpected {unexpected}" if unexpected else "")
        )
    for name in by_name:
        if not isinstance(fields[name], dict):
            raise ValueError(f"{meta_file}: entry of field {name!r} must be a JSON object, got {fields[name]!r}")
    return meta, fields, by_name


def _check_counts(root: Path, meta: dict, dataset) -> None:
    n = meta["num_transitions"]
    if dataset.num_episodes != meta["num_episodes"] or len(dataset) != n:
        raise ValueError(
            f"{root / META_FILE} says {meta['num_episodes']} episodes in {n} transitions; the data in "
            f"{root / DATA_DIR} holds {dataset.num_episodes} episodes in {len(dataset)}: the dataset is corrupted"
        )
