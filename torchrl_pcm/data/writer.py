"""Writing a :class:`TrajectoryDataset` in the format :mod:`torchrl_pcm.data.storage` reads.

:func:`save_dataset` writes a whole dataset; :class:`DatasetWriter` writes one piece by piece, so
data larger than memory can be stored. Both write into a temporary sibling directory and move it
into place only once ``dataset.json`` is written, so an interrupted write never leaves a
half-written dataset where a complete one was.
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

from torchrl_pcm.data.info import DatasetInfo
from torchrl_pcm.data.storage import _FIELDS, FORMAT, META_FILE, _file_of, _tuple_key
from torchrl_pcm.fileio import umask_mode

__all__ = ["DatasetWriter", "save_dataset"]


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
        >>> import torch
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
