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
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import uuid
from pathlib import Path

import numpy as np
import torch

from torchrl_pcm import keys
from torchrl_pcm.data.info import DatasetInfo
from torchrl_pcm.fileio import umask_mode

__all__ = ["FORMAT", "load_dataset", "save_dataset"]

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


def save_dataset(dataset, directory: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write ``dataset`` to ``directory`` atomically (see :meth:`TrajectoryDataset.save`).

    Examples:
        >>> # save_dataset(ds, "runs/hopper-data")
    """
    target = Path(directory)
    if target.exists() and not target.is_dir():
        raise FileExistsError(f"{target} exists and is not a directory")
    if target.is_dir() and any(target.iterdir()) and not overwrite:
        raise FileExistsError(f"{target} is not empty; pass overwrite=True to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    os.chmod(tmp, umask_mode(0o777))  # mkdtemp makes it 0700; a dataset gets the user's umask
    try:
        fields = {}
        for key in _FIELDS:
            t = dataset.data.get(key).detach().cpu().contiguous()
            path = tmp / _file_of(key)
            path.parent.mkdir(parents=True, exist_ok=True)
            array = t.numpy()
            if sys.byteorder != "little":  # pragma: no cover - the files are little-endian
                array = array.astype(array.dtype.newbyteorder("<"))
            array.tofile(path)
            fields["/".join(_tuple_key(key))] = {
                "file": _file_of(key), "shape": list(t.shape), "dtype": str(t.dtype).removeprefix("torch."),
                "nbytes": path.stat().st_size, "sha256": _sha256(path),
            }
        meta = {
            "format": FORMAT,
            "info": dataset.info.to_dict(),
            "num_transitions": len(dataset),
            "num_episodes": dataset.num_episodes,
            "obs_dim": dataset.obs_dim,
            "act_dim": dataset.act_dim,
            "fields": fields,
        }
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True))
        if target.exists():
            trash = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(target, trash)
            os.replace(tmp, target)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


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


def _read_field(root: Path, name: str, entry: dict, key, meta: dict) -> torch.Tensor:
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
    np_dtype = np.dtype(want_dtype).newbyteorder("<")
    with open(path, "rb") as f:  # read-only, copied into memory
        array = np.fromfile(f, dtype=np_dtype, count=int(np.prod(shape)))
    return torch.from_numpy(array.astype(np_dtype.newbyteorder("="), copy=True).reshape(shape))


def load_dataset(directory: str | os.PathLike, cls=None):
    """Load a dataset written by :func:`save_dataset` (see :meth:`TrajectoryDataset.load`).

    Examples:
        >>> # ds = load_dataset("runs/hopper-data")
    """
    from tensordict import TensorDict

    if cls is None:
        from torchrl_pcm.data.dataset import TrajectoryDataset as cls
    root = Path(directory)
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
    n = meta["num_transitions"]
    data = TensorDict({}, batch_size=[n])
    for name, key in by_name.items():
        entry = fields[name]
        if not isinstance(entry, dict):
            raise ValueError(f"{meta_file}: entry of field {name!r} must be a JSON object, got {entry!r}")
        data.set(key, _read_field(root, name, entry, key, meta))
    dataset = cls(data, info=DatasetInfo.from_dict(meta["info"]))
    if dataset.num_episodes != meta["num_episodes"] or len(dataset) != n:
        raise ValueError(
            f"{meta_file} says {meta['num_episodes']} episodes in {n} transitions; the data in "
            f"{root / DATA_DIR} holds {dataset.num_episodes} episodes in {len(dataset)}: the dataset is corrupted"
        )
    return dataset
