"""Files the package writes and reads: atomic writes with the user's umask, safe checkpoint reads."""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from pathlib import Path

import torch

__all__ = ["atomic_torch_save", "atomic_write", "read_checkpoint", "umask_mode"]


def umask_mode(mode: int = 0o666) -> int:
    """``mode`` masked by the process umask: what ``open``/``mkdir`` would create.

    Examples:
        >>> old = os.umask(0o027); mode = umask_mode(0o666); _ = os.umask(old)
        >>> oct(mode)
        '0o640'
    """
    current = os.umask(0)
    os.umask(current)
    return mode & ~current


def atomic_write(path: str | os.PathLike, write: Callable[[object], None]) -> Path:
    """Call ``write(binary file)`` on a temporary file beside ``path``, then rename it over ``path``.

    A failed write (a full disk, Ctrl-C) never leaves a truncated ``path``; the file gets the
    user's umask (``tempfile.mkstemp`` would make it ``0600``).

    Examples:
        >>> import tempfile
        >>> p = atomic_write(Path(tempfile.mkdtemp()) / "x.bin", lambda f: f.write(b"ok"))
        >>> p.read_bytes()
        b'ok'
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a directory, not a file")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:  # e.g. a full disk: name the file the user asked for
        tmp.unlink(missing_ok=True)
        raise OSError(err.errno, f"could not write {path}: {err.strerror or err}", str(path)) from err
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_torch_save(obj, path: str | os.PathLike) -> Path:
    """``torch.save`` through :func:`atomic_write`.

    Examples:
        >>> import tempfile
        >>> path = atomic_torch_save({"w": torch.ones(2)}, Path(tempfile.mkdtemp()) / "c.pt")
        >>> read_checkpoint(path)["w"].tolist()
        [1.0, 1.0]
    """
    return atomic_write(path, lambda f: torch.save(obj, f))


def read_checkpoint(path: str | os.PathLike) -> dict:
    """``torch.load(weights_only=True)`` with errors that name the file and the problem.

    Examples:
        >>> import tempfile
        >>> bad = Path(tempfile.mkdtemp()) / "bad.pt"; _ = bad.write_bytes(b"not a checkpoint")
        >>> try:
        ...     read_checkpoint(bad)
        ... except ValueError as err:
        ...     print(str(err).startswith(f"{bad} is corrupt"))
        True
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a damaged file
        # torch's advice to retry with weights_only=False is wrong here: keep its first line
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{path} is corrupt or not a torchrl-pcm checkpoint: {first}") from err
    if not isinstance(payload, dict):
        raise ValueError(f"{path} is not a torchrl-pcm checkpoint (holds a {type(payload).__name__})")
    return payload
