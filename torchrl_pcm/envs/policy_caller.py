"""Calls the policies of a lean rollout: one policy, or ``P`` policies on equal row slices.

Used by :func:`~torchrl_pcm.envs.driver.lean_rollout`. With finished rows compacted out of the
batch, each policy that computes row by row (:func:`rowwise`) and draws no random numbers
(:func:`draws_noise`) gets only its still-alive rows (if they are all done it is not called)
and its carried recurrent state follows the compaction. Any other policy is called on its whole
slice at every step, exactly as without compaction (finished rows see their frozen state), so
each row keeps the action, and the noise, it would get without compaction.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import ProbabilisticTensorDictModule, TensorDictModule

from torchrl_pcm.keys import ACTION, IS_INIT, NONFINITE, OBSERVATION, STEP_COUNT

__all__ = ["PolicyCaller", "draws_noise", "rowwise"]

_LIBRARIES = ("torch", "tensordict", "torchrl")


def draws_noise(policy) -> bool:
    """Whether ``policy`` may draw random numbers per row (then it is never compacted).

    True for a module containing a submodule with ``draws_noise = True`` (the package's
    ``GaussianNoise``, ``EpsilonRandom``, ``RandomPolicy``; set the attribute on your own
    noise-drawing modules) or a probabilistic TensorDict module (it samples unless the
    exploration type says otherwise), and for anything that is not an ``nn.Module``.

    Examples:
        >>> from torch import nn
        >>> from torchrl_pcm.policies import GaussianNoise
        >>> det = TensorDictModule(nn.Linear(3, 1), ["observation"], ["action"])
        >>> draws_noise(det), draws_noise(GaussianNoise(det, 0.1, -1.0, 1.0))
        (False, True)
    """
    if not isinstance(policy, torch.nn.Module):
        return True
    return any(getattr(m, "draws_noise", False) or isinstance(m, ProbabilisticTensorDictModule)
               for m in policy.modules())


def rowwise(policy) -> bool:
    """Whether ``policy`` computes each row's action from that row alone (then it may be compacted).

    True when every submodule either says so with a ``rowwise`` attribute (the package's
    policies do) or is a class of torch, tensordict or torchrl (their layers, ``TensorDictModule``,
    ``TensorDictSequential``, ``GRUModule``, ...). A module of another package or of user code
    without the attribute may look at the batch as a whole (e.g. index actions by row), so it is
    called on all its rows; set ``rowwise = True`` on it to let rollouts compact it.

    Examples:
        >>> from torch import nn
        >>> class Replay(nn.Module):
        ...     def forward(self, obs):
        ...         return obs[:, :1]
        >>> rowwise(TensorDictModule(nn.Linear(3, 1), ["observation"], ["action"]))
        True
        >>> rowwise(TensorDictModule(Replay(), ["observation"], ["action"]))
        False
    """
    if not isinstance(policy, torch.nn.Module):
        return False
    for m in policy.modules():
        flag = getattr(type(m), "rowwise", None)
        if flag is None:
            flag = type(m).__module__.split(".")[0] in _LIBRARIES
        if not flag:
            return False
    return True


class PolicyCaller:
    """Calls one policy, or ``P`` policies on equal row slices, on the rollout's root state.

    ``__call__(td)`` runs on the whole batch. ``compact(td, rows, frozen)`` runs on the alive
    rows only: ``td`` holds the rows ``rows`` (ascending) of the 1-D batch and ``frozen`` the
    whole batch's last state (finished rows: their frozen state), which the policies called on
    their whole slice see for their finished rows. ``drop(keep)`` then removes finished rows from the carried
    state of the compacted policies.
    """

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
        # called on the whole slice (never compacted): noise-drawing or not known row-wise
        self.whole = [draws_noise(p) or not rowwise(p) for p in policies]
        # what a whole-slice call needs of the frozen rows: a row-wise module's in_keys
        self.keys = [list(p.in_keys) if rowwise(p) and hasattr(p, "in_keys") else None
                     for p in policies]
        # a policy's own keys in the start (e.g. a recurrent primer's state) reach its first call
        env_keys = {OBSERVATION, ACTION, "next", "done", "terminated", "truncated", IS_INIT,
                    STEP_COUNT, "pcm", "_reset", "_step"}
        extra = start.exclude(*env_keys)
        self.carry = [extra if s is None else extra[s] for s in self.slices]
        self._spans = None

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        out = [self._call(p, td if s is None else td[s]) for p, s in enumerate(self.slices)]
        return out[0] if len(out) == 1 else torch.cat(out, 0)

    def compact(self, td: TensorDictBase, rows: torch.Tensor, frozen: TensorDictBase) -> torch.Tensor:
        total = frozen.batch_size[0]
        bounds = [(0, total) if s is None else (s.start, s.stop) for s in self.slices]
        edges = torch.searchsorted(rows, torch.tensor([b for lh in bounds for b in lh], device=rows.device))
        edges = edges.tolist()
        self._spans = [(edges[2 * p], edges[2 * p + 1]) for p in range(len(bounds))]
        out = []
        for p, ((lo, hi), (a, b)) in enumerate(zip(bounds, self._spans)):
            if a == b and not self.whole[p]:  # all its rows are done: not called
                continue
            if self.fast[p] is not None and (not self.whole[p] or b - a == hi - lo):
                out.append(self.fast[p](td.get(OBSERVATION)[a:b]))
            elif not self.whole[p] or b - a == hi - lo:  # td[a:b] is exactly what it needs
                out.append(self._call(p, td[a:b]))
            else:  # the whole slice: finished rows from ``frozen``, alive ones from ``td``
                local = rows[a:b] - lo
                src = frozen if self.keys[p] is None else frozen.select(*self.keys[p], strict=False)
                sub = src[lo:hi].clone()
                for key in sub.keys(True, True):
                    sub.get(key)[local] = td.get(key)[a:b]
                out.append(self._call(p, sub)[local])
        return out[0] if len(out) == 1 else torch.cat(out, 0)

    def drop(self, keep: torch.Tensor) -> None:
        """Remove the rows where ``keep`` is False (of the last ``compact`` call) from carried states."""
        for p, (a, b) in enumerate(self._spans):
            if not self.whole[p] and a < b:
                self.carry[p] = self.carry[p][keep[a:b]]

    def _call(self, p: int, sub: TensorDictBase) -> torch.Tensor:
        if self.fast[p] is not None:
            return self.fast[p](sub.get(OBSERVATION))
        sub = sub.clone(recurse=False).exclude(NONFINITE)
        sub.update(self.carry[p])
        sub = self.policies[p](sub)
        nxt = sub.get("next", None)
        if nxt is not None:  # recurrent policies write their next state under "next"
            self.carry[p] = self.carry[p].clone(recurse=False).update(nxt)
        return sub.get(ACTION)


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
