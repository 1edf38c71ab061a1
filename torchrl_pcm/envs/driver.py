"""The lean rollout driver: a plain loop that calls a PCMEnv's one step, without ``EnvBase.step``.

:func:`lean_rollout` is what :meth:`PCMEnv.lean_rollout <torchrl_pcm.envs.PCMEnv.lean_rollout>`
runs (and so :func:`torchrl_pcm.evaluate`): each step it asks the policy (or a planned action
sequence) for actions, calls ``env.step_module`` on a TensorDict and carries its output, keeping
finished rows absorbing. The step's rules live in :class:`~torchrl_pcm.envs.ImaginedStep` only.

With ``compact`` (the default for 1-D batches with mean predictions) finished rows leave the
batch: each step only the still-alive rows are stepped and passed to the policies, and the
``[*B, T]`` trajectory is assembled at the end with the finished rows' absorbing entries filled
in, so it has the same layout and values as without compaction (up to float rounding: CPU
kernels may round a row differently at another batch size or position).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_pcm.envs.policy_caller import PolicyCaller
from torchrl_pcm.keys import ACTION, EMBEDDING, HIDDEN, IS_INIT, NONFINITE, OBSERVATION

__all__ = ["lean_rollout"]

# the encoder state is dropped from rollout records unless asked for (memory: B*T*layers*H)
_ENCODER_KEYS = (HIDDEN, EMBEDDING)
# entries of a finished row's "next" that are constant (0 / False) rather than frozen
_ZERO_KEYS = ("reward", NONFINITE, IS_INIT)


@torch.no_grad()
def lean_rollout(env, policy=None, max_steps: int | None = None, tensordict: TensorDictBase | None = None,
                 *, actions: torch.Tensor | None = None, batch_size=None,
                 break_when_all_done: bool = True, keep_hidden: bool = False,
                 callback: Callable[[int], None] | None = None, compact: bool | None = None) -> TensorDict:
    """See :meth:`PCMEnv.lean_rollout <torchrl_pcm.envs.PCMEnv.lean_rollout>` (same arguments).

    Examples:
        >>> from torchrl_pcm.envs import PCMEnv
        >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
        >>> env = PCMEnv(PolicyConditionedWorldModel(WorldModelConfig(obs_dim=2, act_dim=1)),
        ...              torch.zeros(3, 2), max_steps=4)
        >>> lean_rollout(env, actions=torch.zeros(5, 4, 1), batch_size=5).shape
        torch.Size([5, 4])
    """
    if (policy is None) == (actions is None):
        raise ValueError("lean_rollout: pass exactly one of policy and actions")
    if max_steps is None:
        if actions is None:
            raise ValueError("lean_rollout: max_steps is required with a policy")
        max_steps = actions.shape[-2]
    if tensordict is None:
        tensordict = env.reset(batch_size=_as_size(batch_size if batch_size is not None else ()))
    shape = tensordict.batch_size
    if actions is not None and (actions.shape[:-2] != shape or actions.shape[-2] < max_steps):
        raise ValueError(
            f"lean_rollout: actions must be [{', '.join(map(str, shape))}, >= {max_steps}, "
            f"act_dim], got {list(actions.shape)}"
        )
    act = PolicyCaller(policy, shape, tensordict) if actions is None else None
    step = env.step_module
    state_keys = list(env.state_spec.keys(True, True)) + [IS_INIT, NONFINITE, "done",
                                                          "terminated", "truncated"]
    start = tensordict.select(*state_keys, strict=False).to(env.device)
    # entries the start lacks (e.g. only observation and encoder state given) start fresh
    td = step.reset_state(start.get(OBSERVATION)).update(start)
    drop = _ENCODER_KEYS if not keep_hidden and env.model.policy_conditioned else ()
    if compact is None:
        compact = not step.sample  # sampled predictions: each row keeps its noise
    if compact and len(shape) == 1:
        return _compact_rollout(step, td, act, actions, max_steps, break_when_all_done, drop,
                                callback, env.model.act_dim)
    alive = ~td.get("done").squeeze(-1)
    records = []
    last = None
    for t in range(max_steps):
        a = actions[..., t, :] if act is None else act(td)
        if act is not None and not bool(alive.all()):  # a finished row's action stays frozen
            a = torch.where(alive.unsqueeze(-1), a, torch.zeros_like(a) if last is None else last)
        last = a
        td.set(ACTION, a)
        nxt = step(td.clone(recurse=False))
        del nxt[ACTION]
        if not bool(alive.all()):  # finished rows are absorbing
            frozen = nxt.clone(recurse=False).update(
                td.select(*state_keys, strict=False).exclude(IS_INIT))
            frozen.set("reward", torch.zeros_like(nxt.get("reward")))
            frozen.set(NONFINITE, torch.zeros_like(nxt.get(NONFINITE)))
            nxt = nxt.where(alive, frozen)
        alive = alive & ~nxt.get("done").squeeze(-1)
        record = td
        td = nxt.clone(recurse=False)
        del td["reward"]
        record.set("next", nxt)
        for key in drop:  # in place: these tensordicts are ours
            del record[key]
            del nxt[key]
        records.append(record)
        if callback is not None:
            callback(t)
        if break_when_all_done and not bool(alive.any()):
            break
    return torch.stack(records, len(shape))


def _compact_rollout(step, td: TensorDict, act: PolicyCaller | None, actions, max_steps: int,
                     break_when_all_done: bool, drop, callback, act_dim: int) -> TensorDict:
    """The driver loop on a 1-D batch whose finished rows leave it; see :func:`lean_rollout`."""
    n = td.batch_size[0]
    start = td
    frozen = td.clone()  # each row's last root state (finished rows: their absorbing state)
    rows = (~td.get("done").squeeze(-1)).nonzero().squeeze(-1)
    last_action = None  # each row's last action (finished rows keep it)
    cur = td if rows.numel() == n else td[rows]
    nexts, acts, steps_rows = [], [], []
    steps = 0
    for t in range(max_steps):
        if rows.numel() == 0:  # every row is done (here only at t = 0 if breaking): fill only
            steps = t + 1
            if callback is not None:
                callback(t)
            if break_when_all_done:
                break
            continue
        a = actions[rows, t, :] if act is None else act.compact(cur, rows, frozen)
        cur.set(ACTION, a)
        nxt = step(cur.clone(recurse=False))
        del nxt[ACTION]
        nexts.append(nxt)
        acts.append(a)
        steps_rows.append(rows)
        steps = t + 1
        if last_action is None:
            last_action = torch.zeros((n, *a.shape[1:]), dtype=a.dtype, device=a.device)
        cur = nxt.clone(recurse=False)
        del cur["reward"]
        finished = nxt.get("done").squeeze(-1)
        if bool(finished.any()):
            gone = rows[finished]
            frozen[gone] = cur[finished]
            last_action[gone] = a[finished]
            keep = ~finished
            rows = rows[keep]
            cur = cur[keep]
            if act is not None:
                act.drop(keep)
        if callback is not None:
            callback(t)
        if break_when_all_done and rows.numel() == 0:
            break
    if not nexts:  # every row was done at the start: nothing was stepped
        empty = start[:0].clone()
        nexts = [empty.set("reward", torch.zeros((0, 1), device=empty.device))]
        acts = [torch.zeros((0, act_dim), device=empty.device)]
        steps_rows = [rows]
    return _assemble(start, frozen, nexts, acts, steps_rows, steps, actions, last_action, drop)


def _assemble(start, frozen, nexts, acts, steps_rows, steps, actions, last_action, drop) -> TensorDict:
    """The ``[N, T]`` trajectory from the compacted steps, finished rows filled in as absorbing."""
    n, dev = start.batch_size[0], start.device
    out = TensorDict({}, batch_size=[n, steps], device=dev)
    flat = torch.cat([r * steps + t for t, r in enumerate(steps_rows)])
    stepped = torch.cat(nexts, 0)
    for key in stepped.keys(True, True):
        if key in drop:
            continue
        value = stepped.get(key)
        tail = value.shape[1:]
        if key in _ZERO_KEYS:
            full = torch.zeros((n * steps, *tail), dtype=value.dtype, device=dev)
        else:  # finished rows: their last state repeated; alive rows are all overwritten below
            full = frozen.get(key).unsqueeze(1).expand(n, steps, *tail).reshape(n * steps, *tail)
        full = full.index_copy(0, flat, value).reshape(n, steps, *tail)
        out.set(("next", *key) if isinstance(key, tuple) else ("next", key), full)
        if key != "reward":  # the root at step t is the next state of step t - 1
            out.set(key, torch.cat([start.get(key).unsqueeze(1), full[:, :-1]], 1))
    if actions is not None:
        out.set(ACTION, actions[:, :steps])
    else:
        a = torch.cat(acts, 0)
        if last_action is None:
            last_action = torch.zeros((n, *a.shape[1:]), dtype=a.dtype, device=dev)
        full = last_action.unsqueeze(1).expand(n, steps, *a.shape[1:]).reshape(n * steps, *a.shape[1:])
        out.set(ACTION, full.index_copy(0, flat, a).reshape(n, steps, *a.shape[1:]))
    return out


def _as_size(batch_size) -> torch.Size:
    if isinstance(batch_size, int):
        return torch.Size([batch_size])
    return torch.Size(batch_size)
