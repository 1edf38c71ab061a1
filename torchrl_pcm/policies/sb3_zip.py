"""Read an SB3 ``.zip`` checkpoint without cloudpickle: its ``data`` JSON and ``policy.pth``.

SB3 stores each attribute JSON can hold as plain JSON; any other (spaces, schedules, the policy
class) is cloudpickled into a ``":serialized:"`` string next to its first-level attributes as
plain values or their ``str()``. :func:`read_sb3_zip` keeps the plain values only, never decodes
``":serialized:"``, and loads the state_dict with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import re
import zipfile
from pathlib import Path

import numpy as np
import torch

__all__ = ["SB3Checkpoint", "box_from_json", "plain_fields", "read_sb3_zip"]


@dataclasses.dataclass
class SB3Checkpoint:
    """The plain contents of an SB3 ``.zip``.

    Attributes:
        path: the file.
        data: the ``data`` JSON, with cloudpickled entries reduced to their plain fields.
        state_dict: ``policy.pth`` (tensors on CPU).
        obs_shape: the observation space's shape (the policy's input, wrappers included).
        act_low, act_high: the Box action bounds (float32 arrays).
        policy_module, policy_class: where the policy class lives and its name (best effort).
        policy_kwargs: the plain ``policy_kwargs`` (classes appear as their ``str()``).
    """

    path: Path
    data: dict
    state_dict: dict
    obs_shape: tuple[int, ...]
    act_low: np.ndarray
    act_high: np.ndarray
    policy_module: str
    policy_class: str
    policy_kwargs: dict


def plain_fields(entry):
    """A ``data`` JSON entry without its cloudpickled payload (``":type:"``, ``":serialized:"``).

    Examples:
        >>> plain_fields({":type:": "<class 'dict'>", ":serialized:": "gAS...", "net_arch": [64]})
        {'net_arch': [64]}
        >>> plain_fields(0.99)
        0.99
    """
    if isinstance(entry, dict) and ":serialized:" in entry:
        return {k: v for k, v in entry.items() if not (k.startswith(":") and k.endswith(":"))}
    return entry


def _array_from_str(text, shape: tuple[int, ...], what: str, path: Path) -> np.ndarray:
    """Parse ``str(numpy array)`` (as SB3 stores a Box's bounds) back into an array."""
    n = int(np.prod(shape))
    if isinstance(text, (int, float)):
        return np.full(shape, float(text), dtype=np.float32)
    if not isinstance(text, str) or "..." in text:
        raise ValueError(f"{path}: cannot read the {what} from the checkpoint's data ({text!r})")
    tokens = text.replace("[", " ").replace("]", " ").replace(",", " ").split()
    try:
        values = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError as err:
        raise ValueError(f"{path}: cannot read the {what} {text!r}: {err}") from None
    if values.size == 1 and n > 1:
        values = np.full(n, values[0])
    if values.size != n:
        raise ValueError(f"{path}: the {what} has {values.size} values, expected {n} for shape {shape}")
    return values.reshape(shape).astype(np.float32)


def box_from_json(entry, what: str, path: Path):
    """``(shape, low, high)`` of a Box space from its plain fields in ``data``.

    Examples:
        >>> entry = {":type:": "<class 'gymnasium.spaces.box.Box'>", "_shape": [2],
        ...          "low": "[-2. -1.]", "high": "[2. 1.]"}
        >>> box_from_json(entry, "action space", Path("m.zip"))
        ((2,), array([-2., -1.], dtype=float32), array([2., 1.], dtype=float32))
    """
    if not isinstance(entry, dict):
        raise ValueError(f"{path}: the checkpoint's data has no {what}")
    kind = str(entry.get(":type:", ""))
    if "spaces.box.Box" not in kind:
        raise ValueError(f"{path}: only Box spaces are supported, the {what} is {kind or 'unknown'}")
    shape = entry.get("shape", entry.get("_shape"))
    if not isinstance(shape, list) or not all(isinstance(s, int) and s > 0 for s in shape):
        raise ValueError(f"{path}: cannot read the {what}'s shape ({shape!r})")
    shape = tuple(shape)
    low = _array_from_str(entry.get("low"), shape, f"{what}'s low bound", path)
    high = _array_from_str(entry.get("high"), shape, f"{what}'s high bound", path)
    return shape, low, high


def _policy_class(entry) -> tuple[str, str]:
    fields = plain_fields(entry) if isinstance(entry, dict) else {}
    module = str(fields.get("__module__", ""))
    name = ""
    for value in fields.values():  # e.g. "<function ActorCriticPolicy.__init__ at 0x...>"
        m = re.match(r"<function (\w+)\.\w+ at ", str(value))
        if m:
            name = m.group(1)
            break
    return module, name


def read_sb3_zip(path: str | os.PathLike) -> SB3Checkpoint:
    """Read an SB3 ``.zip`` as plain values (see the module docstring): nothing is unpickled
    except ``policy.pth``, through ``torch.load(weights_only=True)``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not an SB3 checkpoint, or spaces other than Box.

    Examples:
        >>> ckpt = read_sb3_zip("../shared/sb3-zoo/sac/Hopper-v3_1/Hopper-v3.zip")  # doctest: +SKIP
        >>> ckpt.obs_shape, ckpt.policy_module  # doctest: +SKIP
        ((11,), 'stable_baselines3.sac.policies')
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"SB3 checkpoint not found: {path}")
    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
            weights = z.read("policy.pth")
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not an SB3 checkpoint (a zip with 'data' and 'policy.pth'): {err}") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not an SB3 checkpoint ('data' is not a JSON object)")
    try:
        state_dict = torch.load(io.BytesIO(weights), map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - name the file in any load error
        raise ValueError(f"{path}: cannot load policy.pth as plain tensors: {err}") from err
    if not isinstance(state_dict, dict) or not all(isinstance(v, torch.Tensor) for v in state_dict.values()):
        raise ValueError(f"{path}: policy.pth is not a state_dict of tensors")
    obs_shape, _, _ = box_from_json(data.get("observation_space"), "observation space", path)
    act_shape, low, high = box_from_json(data.get("action_space"), "action space", path)
    if len(act_shape) != 1:
        raise ValueError(f"{path}: expected a 1-D action space, got shape {act_shape}")
    module, cls = _policy_class(data.get("policy_class"))
    kwargs = plain_fields(data.get("policy_kwargs") or {})
    return SB3Checkpoint(path, {k: plain_fields(v) for k, v in data.items()}, dict(state_dict),
                         obs_shape, low, high, module, cls, dict(kwargs) if isinstance(kwargs, dict) else {})
