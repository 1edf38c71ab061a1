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

Data larger than memory is written in pieces by :class:`DatasetWriter` (the same files) and read
with ``load_dataset(directory, mmap=True)``: a
:class:`~torchrl_pcm.data.memmap.MemmapTrajectoryDataset` that maps the files instead of copying
them.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import uuid
import warnings
from pathlib import Path

import numpy as np
import torch

from torchrl_pcm import keys
from torchrl_pcm.data.info import DatasetInfo
from torchrl_pcm.fileio import umask_mode

__all__ = ["FORMAT", "DatasetWriter", "load_dataset", "save_dataset"]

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
    writer = DatasetWriter(directory, info=dataset.info, overwrite=overwrite)
    try:
        for block in dataset._row_blocks():  # one block in memory; a memmap dataset streams
            writer._write(block)
    except BaseException:
        writer.abort()
        raise
    return writer.close()


class DatasetWriter:
    """Writes a saved dataset piece by piece, so data larger than memory can be stored.

    Each :meth:`append` takes whole episodes, a flat TensorDict of transitions as
    :class:`~torchrl_pcm.data.TrajectoryDataset` accepts them, validates them by the same rules
    and appends their rows to the files; :meth:`close` writes ``dataset.json`` and moves the
    directory into place, atomically, as :meth:`TrajectoryDataset.save` does (the files are the
    same). Until then everything lives in a temporary sibling directory, which :meth:`abort` (or
    an error inside a ``with`` block) removes. Open the result with
    ``TrajectoryDataset.load(directory, mmap=True)``.

    Episodes keep their ``episode`` ids, which must increase from one append to the next (an
    episode lies whole in one append); parts without an ``episode`` key are numbered on from the
    last episode written.

    Args:
        directory: target directory; must be absent or empty unless ``overwrite=True``.
        info: the dataset's metadata (default: read from the first part, or empty).
        overwrite: replace an existing non-empty directory when closing.
        truncate_unfinished: as in :class:`~torchrl_pcm.data.TrajectoryDataset`, per part.

    Raises:
        ValueError: a part that fails validation, whose shapes differ from the first part's, or
            whose episode ids do not follow the previous part's.

    Examples:
        >>> import tempfile
        >>> from tensordict import TensorDict
        >>> from torchrl_pcm.data import DatasetInfo, TrajectoryDataset
        >>> def part(n):  # one episode of n steps
        ...     done = torch.zeros(n, 1, dtype=torch.bool); done[-1] = True
        ...     return TensorDict({"observation": torch.randn(n, 3), "action": torch.randn(n, 1),
        ...         "next": {"observation": torch.randn(n, 3), "reward": torch.randn(n, 1),
        ...                  "done": done}}, [n])
        >>> root = tempfile.mkdtemp()
        >>> with DatasetWriter(f"{root}/big", info=DatasetInfo(env_id="Hopper-v5")) as writer:
        ...     for n in (4, 6, 5):
        ...         writer.append(part(n))
        >>> ds = TrajectoryDataset.load(f"{root}/big", mmap=True)
        >>> ds.num_episodes, ds.episode_lengths.tolist()
        (3, [4, 6, 5])
    """

    def __init__(self, directory: str | os.PathLike, info: DatasetInfo | None = None,
                 overwrite: bool = False, truncate_unfinished: bool = False):
        target = Path(directory)
        if target.exists() and not target.is_dir():
            raise FileExistsError(f"{target} exists and is not a directory")
        if target.is_dir() and any(target.iterdir()) and not overwrite:
            raise FileExistsError(f"{target} is not empty; pass overwrite=True to replace it")
        self.target, self.info, self.truncate_unfinished = target, info, truncate_unfinished
        target.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
        os.chmod(self._tmp, umask_mode(0o777))  # mkdtemp makes it 0700; a dataset gets the user's umask
        self._files: dict = {}
        self._hashes: dict = {}
        self._shapes: dict = {}
        self.num_transitions = 0
        self.num_episodes = 0
        self._last_episode: int | None = None
        self._closed = False

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()

    def append(self, transitions) -> None:
        """Validate whole episodes and append them (see the class docstring for the rules)."""
        from torchrl_pcm.data.dataset import _NO_ENV_ID, _caller_stacklevel
        from torchrl_pcm.data.validation import validate_transitions

        if self.info is None:
            self.info = DatasetInfo.from_tensordict(transitions) or DatasetInfo()
            if self.info.env_id is None:
                warnings.warn(_NO_ENV_ID, UserWarning, stacklevel=_caller_stacklevel())
        part = validate_transitions(transitions, self.truncate_unfinished)
        episode = part.get("episode")
        if "episode" not in transitions.keys() and self._last_episode is not None:
            episode += self._last_episode + 1
        if self._last_episode is not None and int(episode[0]) <= self._last_episode:
            raise ValueError(
                f"DatasetWriter.append: this part starts at episode {int(episode[0])} but the "
                f"previous part ended at episode {self._last_episode}; episode ids must increase "
                "from one part to the next, each episode whole in one part"
            )
        self._write(part)

    def _write(self, part) -> None:
        """Append validated rows (whole episodes, in order)."""
        if self._closed:
            raise ValueError(f"DatasetWriter for {self.target} is closed")
        for key in _FIELDS:
            t = part.get(key).detach().cpu().contiguous()
            name = "/".join(_tuple_key(key))
            if name not in self._files:
                path = self._tmp / _file_of(key)
                path.parent.mkdir(parents=True, exist_ok=True)
                self._files[name] = open(path, "wb")  # noqa: SIM115 - closed in close/abort
                self._hashes[name] = hashlib.sha256()
                self._shapes[name] = list(t.shape[1:])
            elif list(t.shape[1:]) != self._shapes[name]:
                raise ValueError(
                    f"DatasetWriter.append: key {key!r} has rows of shape {list(t.shape[1:])}, "
                    f"the first part's had {self._shapes[name]}"
                )
            array = t.numpy()
            if sys.byteorder != "little":  # pragma: no cover - the files are little-endian
                array = array.astype(array.dtype.newbyteorder("<"))
            raw = array.tobytes()
            self._files[name].write(raw)
            self._hashes[name].update(raw)
        episode = part.get("episode")
        self.num_transitions += len(episode)
        self.num_episodes += int((episode[1:] != episode[:-1]).sum()) + 1
        self._last_episode = int(episode[-1])

    def close(self) -> Path:
        """Write ``dataset.json`` and move the dataset into place; returns its directory."""
        if self._closed:
            return self.target
        try:
            if not self.num_transitions:
                raise ValueError(f"DatasetWriter for {self.target}: nothing was appended")
            for f in self._files.values():
                f.close()
            fields = {}
            for key in _FIELDS:
                name = "/".join(_tuple_key(key))
                path = self._tmp / _file_of(key)
                fields[name] = {
                    "file": _file_of(key), "shape": [self.num_transitions, *self._shapes[name]],
                    "dtype": _FIELDS[key][0], "nbytes": path.stat().st_size,
                    "sha256": self._hashes[name].hexdigest(),
                }
            meta = {
                "format": FORMAT,
                "info": self.info.to_dict(),
                "num_transitions": self.num_transitions,
                "num_episodes": self.num_episodes,
                "obs_dim": self._shapes["observation"][0],
                "act_dim": self._shapes["action"][0],
                "fields": fields,
            }
            (self._tmp / META_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True))
            target = self.target
            if target.exists():
                trash = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
                os.replace(target, trash)
                os.replace(self._tmp, target)
                shutil.rmtree(trash, ignore_errors=True)
            else:
                os.replace(self._tmp, target)
        except BaseException:
            self.abort()
            raise
        self._closed = True
        return self.target

    def abort(self) -> None:
        """Discard everything written so far (the target directory is left as it was)."""
        for f in self._files.values():
            f.close()
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._closed = True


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
