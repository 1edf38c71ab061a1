"""Policies saved with ``torch.save``: a whole module, or a ``state_dict`` plus the code that
builds the module (a *factory*), the way TorchRL checkpoints are saved in practice.

A ``state_dict`` is read with ``torch.load(weights_only=True)``: plain tensors, no code runs
from the file (the factory is your own code, imported by name). A whole pickled module can only
be read with ``weights_only=False``, which runs code from the file: load such files only when
you trust them.
"""

from __future__ import annotations

import importlib
import inspect
import os
import pickle
import zipfile
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from torchrl_pcm.keys import ACTION, OBSERVATION

__all__ = ["load_torch_policy", "resolve_factory"]


def resolve_factory(factory: str | Callable) -> Callable:
    """A callable from ``"package.module:function"`` (or ``"package.module.function"``); a
    callable is returned as is. Importing the module runs it: name only code you trust.

    Examples:
        >>> resolve_factory("torch.nn:Identity")
        <class 'torch.nn.modules.linear.Identity'>
    """
    if callable(factory):
        return factory
    if not isinstance(factory, str) or not factory.strip():
        raise ValueError(f"factory must be a callable or 'module:function', got {factory!r}")
    text = factory.strip()
    module_name, sep, attr = text.partition(":")
    if not sep:
        module_name, _, attr = text.rpartition(".")
    if not module_name or not attr:
        raise ValueError(f"factory {factory!r}: expected 'package.module:function'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ImportError(f"factory {factory!r}: cannot import {module_name!r}: {err}") from err
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"factory {factory!r}: {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ValueError(f"factory {factory!r} is not callable ({type(obj).__name__})")
    return obj


def _call_factory(fn: Callable, env_id: str | None, where: str):
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        params = {}
    kinds = {p.kind for p in params.values()}
    required = [p for p in params.values() if p.default is p.empty
                and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    if "env_id" in params or inspect.Parameter.VAR_KEYWORD in kinds:
        return fn(env_id=env_id)
    if not required:
        return fn()
    if len(required) == 1 and required[0].kind != inspect.Parameter.KEYWORD_ONLY:
        return fn(env_id)
    raise ValueError(f"{where}: the factory must take no arguments or env_id, got {inspect.signature(fn)}")


def _is_state_dict(obj) -> bool:
    return isinstance(obj, dict) and bool(obj) and all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items())


def _as_policy(obj, where: str) -> TensorDictModuleBase:
    if isinstance(obj, TensorDictModuleBase):
        return obj
    if isinstance(obj, nn.Module):
        return TensorDictModule(obj, in_keys=[OBSERVATION], out_keys=[ACTION])
    raise ValueError(f"{where}: expected a TensorDictModuleBase or nn.Module, got {type(obj).__name__}")


def _looks_like_torch_save(path: Path) -> bool:
    """A ``torch.save`` file is a zip archive (the default format) or a pickle stream (the legacy
    ``_use_new_zipfile_serialization=False`` format: the PROTO opcode, protocol 2 to 5).

    Checked before unpickling anything, so that a file of random bytes is refused with one
    clear message instead of whatever exception (or code) its bytes happen to trigger."""
    if zipfile.is_zipfile(path):
        return True
    with open(path, "rb") as f:
        head = f.read(2)
    return len(head) == 2 and head[0] == 0x80 and 2 <= head[1] <= 5


def _reason(err: BaseException) -> str:
    """The first line of what went wrong; for torch's weights-only errors, the unpickler's own
    message (torch wraps it in advice to retry with ``weights_only=False``, wrong for a damaged file)."""
    text = str(err)
    if text.startswith("Weights only load failed"):
        text = text.split("Check the documentation of torch.load")[0]
        marker = "WeightsUnpickler error:"
        text = text.rsplit(marker, 1)[-1] if marker in text else text.rstrip().rsplit("\n\n", 1)[-1]
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[0] if lines else ""


def _corrupt(path: Path, err: BaseException) -> ValueError:
    return ValueError(f"{path} is corrupt or not a torch.save file ({type(err).__name__}: {_reason(err)})")


def load_torch_policy(path: str | os.PathLike, factory: str | Callable | None = None,
                      env_id: str | None = None) -> TensorDictModuleBase:
    """Load a ``torch.save`` policy file.

    Args:
        path: a ``.pt``/``.pth`` file holding a ``state_dict`` (or ``{"state_dict": ...}``), or a
            whole ``torch.save(module)``.
        factory: builds the module a ``state_dict`` is loaded into: a callable or
            ``"package.module:function"``, called with no arguments, or with ``env_id`` when it
            takes one. Required for ``state_dict`` files.
        env_id: passed to a factory that takes it.

    Returns:
        A ``TensorDictModuleBase`` (an ``nn.Module`` mapping observation -> action is wrapped in
        a ``TensorDictModule`` reading ``"observation"`` and writing ``"action"``), with ``name``
        (the file's stem) and ``path`` attributes.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a ``state_dict`` without a factory (the message says how to pass one), or
            one that does not fit the factory's module.

    A whole pickled module is read with ``weights_only=False`` and runs code from the file:
    trusted files only. ``state_dict`` files are read with ``weights_only=True``.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "linear.pt"
        >>> torch.save(nn.Linear(11, 3).state_dict(), path)
        >>> policy = load_torch_policy(path, factory=lambda: nn.Linear(11, 3))
        >>> policy.in_keys, policy.out_keys
        (['observation'], ['action'])
    """
    path = Path(os.path.expanduser(str(path)))
    if not path.is_file():
        raise FileNotFoundError(f"policy file not found: {path}")
    if not _looks_like_torch_save(path):
        raise ValueError(f"{path} is corrupt or not a torch.save file (neither a zip archive nor a pickle)")
    refused = None
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        obj, refused = None, err  # not plain tensors: a pickled module (or a damaged file, found below)
    except Exception as err:  # noqa: BLE001 - a damaged file raises IndexError, EOFError, RuntimeError, ...
        raise _corrupt(path, err) from err
    if isinstance(obj, dict) and _is_state_dict(obj.get("state_dict")):
        obj = obj["state_dict"]
    if _is_state_dict(obj):
        if factory is None:
            raise ValueError(
                f"{path} holds a state_dict (parameters only, {len(obj)} tensors): pass the code that "
                f"builds the module, load_policy(path, factory='package.module:make_actor') or the "
                f"policy spec {path},factory=package.module:make_actor (CLI: --policy-factory)"
            )
        where = f"{path} (factory {factory if isinstance(factory, str) else getattr(factory, '__name__', factory)})"
        module = _call_factory(resolve_factory(factory), env_id, where)
        if not isinstance(module, nn.Module):
            raise ValueError(f"{where}: the factory returned {type(module).__name__}, not an nn.Module")
        try:
            module.load_state_dict(obj)
        except RuntimeError as err:
            raise ValueError(f"{where}: the state_dict does not fit the factory's module: {err}") from err
        policy = _as_policy(module, where)
    elif obj is not None:
        raise ValueError(f"{path}: expected a state_dict or a torch.save'd module, got {type(obj).__name__}")
    else:
        if factory is not None:
            # torch names the classes a pickled module needs; anything else is a damaged file
            if not any(k in str(refused) for k in ("not an allowed global", "is blocked")):
                raise _corrupt(path, refused)
            raise ValueError(f"{path} holds a whole pickled module, not a state_dict: drop the factory")
        # a whole module: unpickling runs code from the file (trusted files only)
        try:
            obj = torch.load(path, map_location="cpu", weights_only=False)
        except (ImportError, AttributeError):
            raise  # the code that defined the pickled module is missing: the message names it
        except Exception as err:  # noqa: BLE001 - a damaged file raises many types
            raise _corrupt(path, err) from err
        policy = _as_policy(obj, str(path))
    if not hasattr(policy, "name"):
        policy.name = path.stem
    policy.path = str(path)
    return policy
