"""Validation of flat transition TensorDicts: the checks behind :class:`TrajectoryDataset`.

Every error names the offending key (and row or episode) and says what was expected.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_pcm import keys

__all__ = ["MissingKeyError", "validate_transitions"]

FLOAT_KEYS = (keys.OBSERVATION, keys.ACTION, keys.NEXT_OBSERVATION, keys.REWARD)
FLAG_KEYS = (keys.TERMINATED, keys.TRUNCATED, keys.DONE)


class MissingKeyError(KeyError):
    """A required key is absent (a ``KeyError`` whose message prints without escaping).

    Examples:
        >>> from torchrl_pcm.data import TrajectoryDataset
        >>> try:
        ...     TrajectoryDataset(TensorDict({"observation": torch.zeros(3, 2)}, [3]))
        ... except MissingKeyError as err:
        ...     print(str(err)[:44])
        dataset is missing required key(s) 'action',
    """

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def kname(key) -> str:
    """A key as error messages print it: ``'observation'``, ``('next', 'done')``."""
    return repr(key) if isinstance(key, tuple) else f"'{key}'"


def _as_column(x: torch.Tensor, n: int, key, what: str) -> torch.Tensor:
    if x.shape == (n,):
        return x.unsqueeze(-1)
    if x.shape != (n, 1):
        raise ValueError(f"key {kname(key)}: expected {what} of shape [{n}] or [{n}, 1], got {list(x.shape)}")
    return x


def as_flag(x: torch.Tensor, n: int, key) -> torch.Tensor:
    """A bool flag column ``[n, 1]``; bool or integer 0/1 input, never a float.

    A float flag is refused rather than read with ``.bool()``, which would make every non-zero
    value (0.5, NaN, ...) a ``True``.

    Examples:
        >>> as_flag(torch.tensor([0, 1]), 2, ("next", "done")).flatten().tolist()
        [False, True]
        >>> as_flag(torch.tensor([0.0, 1.0]), 2, ("next", "done"))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: key ('next', 'done') holds float values (torch.float32); expected a bool flag ...
    """
    if x.dtype.is_floating_point or x.dtype.is_complex:
        raise ValueError(
            f"key {kname(key)} holds float values ({x.dtype}); expected a bool flag (or integer "
            f"0/1). Convert it explicitly after checking its values, e.g. td[{key!r}] = "
            f"td[{key!r}] > 0.5"
        )
    x = _as_column(x, n, key, "flags")
    if x.dtype != torch.bool:
        bad = (x != 0) & (x != 1)
        if bad.any():
            i = int(bad.reshape(n).nonzero()[0, 0])
            raise ValueError(
                f"key {kname(key)} holds values other than 0 and 1 (first at index {i}: "
                f"{x[i].item()}); expected a bool flag"
            )
    return x.bool()


def _check_keys(present: set) -> None:
    required = [keys.OBSERVATION, keys.ACTION, keys.NEXT_OBSERVATION, keys.REWARD]
    missing = [kname(k) for k in required if k not in present]
    if keys.TERMINATED not in present and keys.DONE not in present:
        missing.append("('next', 'terminated') or ('next', 'done')")
    if missing:
        names = ", ".join(missing)
        shown = ", ".join(sorted(kname(k) for k in present))
        raise MissingKeyError(f"dataset is missing required key(s) {names}; present keys: {shown}")


def _check_finite(out: TensorDict, data: TensorDictBase, n: int) -> None:
    for key in FLOAT_KEYS:
        x = out.get(key)
        bad = ~torch.isfinite(x)
        if bad.any():
            rows = bad.reshape(n, -1).any(-1)
            first = int(rows.nonzero()[0, 0])
            raise ValueError(
                f"key {kname(key)} has {int(bad.sum())} non-finite value(s) (NaN or inf) in "
                f"{int(rows.sum())} transition(s); first at index {first}"
                + (" (after casting to float32)" if torch.isfinite(data.get(key)[first]).all() else "")
            )


def validate_transitions(data: TensorDictBase, truncate_unfinished: bool = False) -> TensorDict:
    """Check a flat TensorDict ``[N]`` of transitions and return its canonical, grouped form.

    The result holds float32 ``observation``, ``action``, ``("next", "observation")``,
    ``("next", "reward")`` ``[N, 1]``, bool ``("next", "terminated"|"truncated"|"done")``
    ``[N, 1]``, bool ``("pcm", "valid_next")`` ``[N]`` and int64 ``episode`` and ``policy_id``,
    with each episode's rows contiguous and in their original order. See
    :class:`~torchrl_pcm.data.TrajectoryDataset` for the rules.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.zeros(2, 3), "action": torch.zeros(2, 1),
        ...     "next": {"observation": torch.ones(2, 3), "reward": torch.zeros(2),
        ...              "done": torch.tensor([False, True])}}, [2])
        >>> validate_transitions(td)["next", "terminated"].flatten().tolist()
        [False, True]
    """
    if data.batch_dims != 1:
        raise ValueError(
            f"expected a flat TensorDict of transitions with batch size [N], got batch size "
            f"{list(data.batch_size)}; flatten it first (e.g. td.reshape(-1))"
        )
    n = data.batch_size[0]
    if n == 0:
        raise ValueError("dataset is empty: 0 transitions")
    present = set(data.keys(include_nested=True, leaves_only=True))
    _check_keys(present)

    obs = data.get(keys.OBSERVATION)
    nobs = data.get(keys.NEXT_OBSERVATION)
    if obs.ndim != 2:
        raise ValueError(f"key 'observation': expected shape [N, obs_dim], got {list(obs.shape)}")
    if nobs.shape != obs.shape:
        raise ValueError(
            f"key ('next', 'observation') has shape {list(nobs.shape)} but 'observation' has "
            f"shape {list(obs.shape)}; they must match"
        )
    act = data.get(keys.ACTION)
    if act.ndim == 1:
        act = act.unsqueeze(-1)
    if act.ndim != 2 or act.shape[0] != n:
        raise ValueError(f"key 'action': expected shape [{n}, act_dim], got {list(act.shape)}")
    rew = _as_column(data.get(keys.REWARD), n, keys.REWARD, "rewards")

    term, trunc, done = (as_flag(data.get(k), n, k) if k in present else None for k in FLAG_KEYS)
    if trunc is None:
        trunc = done & ~term if (done is not None and term is not None) else torch.zeros(n, 1, dtype=torch.bool)
    if term is None:
        term = done & ~trunc
    trunc = trunc & ~term
    done = term | trunc

    out = TensorDict(
        {
            "observation": obs.float(),
            "action": act.float(),
            "next": {"observation": nobs.float(), "reward": rew.float()},
        },
        batch_size=[n],
    )
    _check_finite(out, data, n)

    if keys.VALID_NEXT in present:
        valid_next = as_flag(data.get(keys.VALID_NEXT).reshape(n), n, keys.VALID_NEXT).reshape(n)
    else:
        valid_next = torch.ones(n, dtype=torch.bool)
    policy_id = data.get("policy_id").reshape(n).long() if "policy_id" in present else torch.zeros(n, dtype=torch.long)

    end = done.reshape(n)
    if "episode" in present:
        episode = data.get("episode").reshape(n).long()
        order = torch.sort(episode, stable=True).indices
        if not torch.equal(order, torch.arange(n)):
            episode, end, term, trunc = episode[order], end[order], term[order], trunc[order]
            out, valid_next, policy_id = out[order], valid_next[order], policy_id[order]
        last = torch.ones(n, dtype=torch.bool)
        last[:-1] = episode[1:] != episode[:-1]
        inner = end & ~last
        if inner.any():
            i = int(inner.nonzero()[0, 0])
            raise ValueError(
                f"episode {int(episode[i])} has done=True at a step that is not its last "
                f"(row {i} after grouping by 'episode'); expected done only at an episode's end"
            )
    else:
        last = end.clone()
        last[-1] = True
        episode = torch.zeros(n, dtype=torch.long)
        episode[1:] = torch.cumsum(last[:-1].long(), 0)

    unfinished = last & ~end
    if unfinished.any():
        ids = episode[unfinished].tolist()
        if not truncate_unfinished:
            shown = ", ".join(map(str, ids[:10])) + (" ..." if len(ids) > 10 else "")
            raise ValueError(
                f"{len(ids)} episode(s) without an end (last step neither done nor truncated): "
                f"episode id(s) {shown}; pass truncate_unfinished=True to treat them as truncated"
            )
        trunc = trunc | unfinished.unsqueeze(-1)

    ep_change = torch.ones(n, dtype=torch.bool)
    ep_change[1:] = last[:-1]
    ep_index = torch.cumsum(ep_change.long(), 0) - 1
    pid_first = policy_id[ep_change][ep_index]
    if (pid_first != policy_id).any():
        i = int((pid_first != policy_id).nonzero()[0, 0])
        raise ValueError(f"episode {int(episode[i])} mixes several policy_id values (row {i})")

    out.set(keys.TERMINATED, term)
    out.set(keys.TRUNCATED, trunc)
    out.set(keys.DONE, term | trunc)
    out.set(keys.VALID_NEXT, valid_next)
    out.set("episode", episode)
    out.set("policy_id", policy_id)
    return out
