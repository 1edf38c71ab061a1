"""The lean rollout driver: a plain loop that calls a PCMEnv's one step, without ``EnvBase.step``.

:func:`lean_rollout` is what :meth:`PCMEnv.lean_rollout <torchrl_pcm.envs.PCMEnv.lean_rollout>`
runs (and so :func:`torchrl_pcm.evaluate`): each step it asks the policy (or a planned action
sequence) for actions, calls ``env.step_module`` on a TensorDict and carries its output, keeping
finished rows absorbing. The step's rules live in :class:`~torchrl_pcm.envs.ImaginedStep` only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule

from torchrl_pcm.keys import ACTION, EMBEDDING, HIDDEN, IS_INIT, NONFINITE, OBSERVATION, STEP_COUNT

__all__ = ["lean_rollout"]

# the encoder state is dropped from rollout records unless asked for (memory: B*T*layers*H)
_ENCODER_KEYS = (HIDDEN, EMBEDDING)


@torch.no_grad()
def lean_rollout(env, policy=None, max_steps: int | None = None, tensordict: TensorDictBase | None = None,
                 *, actions: torch.Tensor | None = None, batch_size=None,
                 break_when_all_done: bool = True, keep_hidden: bool = False,
                 compact: bool | None = None,
                 callback: Callable[[int], None] | None = None) -> TensorDict:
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
    act = _PolicyCaller(policy, shape, tensordict) if actions is None else None
    step = env.step_module
    state_keys = list(env.state_spec.keys(True, True)) + [IS_INIT, NONFINITE, "done",
                                                          "terminated", "truncated"]
    start = tensordict.select(*state_keys, strict=False).to(env.device)
    # entries the start lacks (e.g. only observation and encoder state given) start fresh
    td = step.reset_state(start.get(OBSERVATION)).update(start)
    alive = ~td.get("done").squeeze(-1)
    if compact is None:  # sampled predictions: every row keeps its own noise draws
        compact = not step.sample
    compact = compact and len(shape) == 1
    records = []
    for t in range(max_steps):
        td.set(ACTION, actions[..., t, :] if act is None else act(td))
        if bool(alive.all()):
            nxt = step(td.clone(recurse=False))
            del nxt[ACTION]
        else:  # finished rows are absorbing; with ``compact`` only the alive rows are stepped
            # a copy: ``td`` shares its tensors with the previous step's record
            nxt = td.select(*state_keys, strict=False).exclude(IS_INIT).clone()
            nxt.set("reward", torch.zeros(*shape, 1, device=td.device))
            nxt.set(IS_INIT, torch.zeros_like(nxt.get("done")))
            nxt.set(NONFINITE, torch.zeros_like(nxt.get("done")))
            if compact:
                rows = alive.nonzero().squeeze(-1)
                if rows.numel():
                    stepped = step(td[rows])
                    del stepped[ACTION]
                    nxt[rows] = stepped
            else:
                stepped = step(td.clone(recurse=False))
                del stepped[ACTION]
                nxt = stepped.where(alive, nxt)
        alive = alive & ~nxt.get("done").squeeze(-1)
        record = td
        td = nxt.clone(recurse=False)
        del td["reward"]
        record.set("next", nxt)
        if not keep_hidden and env.model.policy_conditioned:
            for key in _ENCODER_KEYS:  # in place: these tensordicts are ours
                del record[key]
                del nxt[key]
        records.append(record)
        if callback is not None:
            callback(t)
        if break_when_all_done and not bool(alive.any()):
            break
    return torch.stack(records, len(shape))


class _PolicyCaller:
    """Calls one policy, or ``P`` policies on equal row slices, on the rollout's root state."""

    def __init__(self, policy, shape: torch.Size, start: TensorDictBase):
        policies = list(policy) if isinstance(policy, Sequence) else [policy]
        if len(policies) > 1 and (len(shape) != 1 or shape[0] % len(policies) != 0):
            raise ValueError(
                f"with {len(policies)} policies the start tensordict must be 1-D with a "
                f"multiple of {len(policies)} rows, got batch {list(shape)}"
            )
        n = shape[0] // len(policies) if len(policies) > 1 else None
        self.slices = [slice(p * n, (p + 1) * n) for p in range(len(policies))] if n else [None]
        self.policies = policies
        self.fast = [_plain_observation_module(p) for p in policies]
        # a policy's own keys in the start (e.g. a recurrent primer's state) reach its first call
        env_keys = {OBSERVATION, ACTION, "next", "done", "terminated", "truncated", IS_INIT,
                    STEP_COUNT, "pcm", "_reset", "_step"}
        extra = start.exclude(*env_keys)
        self.carry = [extra if s is None else extra[s] for s in self.slices]

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        out = []
        for p, (policy, s) in enumerate(zip(self.policies, self.slices)):
            if self.fast[p] is not None:
                out.append(self.fast[p](td.get(OBSERVATION) if s is None else td.get(OBSERVATION)[s]))
                continue
            sub = (td if s is None else td[s]).clone(recurse=False).exclude(NONFINITE)
            sub.update(self.carry[p])
            sub = policy(sub)
            out.append(sub.get(ACTION))
            nxt = sub.get("next", None)
            if nxt is not None:  # recurrent policies write their next state under "next"
                self.carry[p] = self.carry[p].clone(recurse=False).update(nxt)
        return out[0] if len(out) == 1 else torch.cat(out, 0)


def _plain_observation_module(policy):
    """``policy.module`` if ``policy`` is a plain ``TensorDictModule`` mapping observation -> action.

    Calling the inner module directly skips TensorDictModule's per-call overhead (tensordict
    0.14 routes every output through ``TensorDict.from_any``, ~0.1-0.4 ms per call) and computes
    exactly the same action. Anything else (subclasses, probabilistic or recurrent policies,
    other keys) is called through its TensorDict interface.
    """
    if type(policy) is not TensorDictModule:
        return None
    if policy.method is not None or getattr(policy, "_kwargs", None) is not None:
        return None
    if list(policy.in_keys) != ["observation"] or list(policy.out_keys) != ["action"]:
        return None
    if policy.method_kwargs:
        return None
    return policy.module


def _as_size(batch_size) -> torch.Size:
    if isinstance(batch_size, int):
        return torch.Size([batch_size])
    return torch.Size(batch_size)
