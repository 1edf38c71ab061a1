"""How the rows of a batch meet the members of an ensemble world model.

A model with ``ensemble_size = K`` keeps every weight as ``[K, ...]`` and its layers compute
``[K, M, ...] -> [K, M, ...]`` (member ``k`` on slice ``k``). :class:`MemberLayout` maps a batch
``[*B]`` onto that layout and back, in one of three ways:

- ``K = 1``: every row is member 0;
- no ``member`` indices: the batch's first dimension is the member (``[K, *B']``), as in
  training, where each member gets its own slice of episodes;
- ``member`` indices ``[*B]``: row ``i`` uses member ``member[i]`` (imagined rollouts, where a
  row follows one member for its whole length and finished rows leave the batch). Rows are
  gathered into ``[K, max rows per member]`` (zero-padded) and scattered back.

:func:`select_members` and :func:`stack_members` take members out of a model and put models'
members together (the model's ``select_members`` / ``from_members``).
"""

from __future__ import annotations

import dataclasses

import torch
from torch.nn import functional as F

__all__ = ["MemberLayout", "select_members", "stack_members"]


class MemberLayout:
    """The map between a batch ``[*B]`` and the members' batched layout ``[K, M]``.

    Examples:
        >>> layout = MemberLayout(2, (3,), member=torch.tensor([1, 0, 1]))
        >>> x = torch.tensor([[10.0], [20.0], [30.0]])
        >>> layout.pack(x, 1)[:, :, 0].tolist()  # member 0's rows, then member 1's
        [[20.0, 0.0], [10.0, 30.0]]
        >>> layout.unpack(layout.pack(x, 1), 1).tolist()
        [[10.0], [20.0], [30.0]]
    """

    def __init__(self, ensemble_size: int, batch_shape, member: torch.Tensor | None = None):
        self.ensemble_size = K = int(ensemble_size)
        self.batch_shape = torch.Size(batch_shape)
        self.member = self.rank = None
        if K == 1:
            self.mode = "single"
        elif member is None:
            if len(self.batch_shape) == 0 or self.batch_shape[0] != K:
                raise ValueError(
                    f"an ensemble of {K} members needs either inputs whose first batch dimension is "
                    f"the member ({K}), or member indices (the ('pcm', 'member') entry of a "
                    f"PCMEnv rollout); got batch {list(self.batch_shape)} and no member indices"
                )
            self.mode = "leading"
        else:
            member = member.reshape(-1).long()
            if member.numel() != self.batch_shape.numel():
                raise ValueError(f"member indices have {member.numel()} entries for a batch of "
                                 f"{list(self.batch_shape)}")
            if member.numel() and not (0 <= int(member.min()) and int(member.max()) < K):
                raise ValueError(f"member indices must lie in [0, {K}), got "
                                 f"[{int(member.min())}, {int(member.max())}]")
            onehot = F.one_hot(member, K)
            counts = onehot.sum(0)
            # rank of a row among the earlier rows of its member: its slot in [K, M]
            self.rank = (onehot.cumsum(0) - onehot).gather(1, member.unsqueeze(1)).squeeze(1)
            self.member = member
            self.rows_per_member = int(counts.max()) if member.numel() else 0
            self.mode = "grouped"

    def pack(self, x: torch.Tensor, event_dims: int) -> torch.Tensor:
        """``[*B, *event]`` -> ``[K, M, *event]`` (``event_dims`` trailing dims are kept)."""
        event = x.shape[x.ndim - event_dims:]
        if self.mode == "single":
            return x.reshape(1, -1, *event)
        if self.mode == "leading":
            return x.reshape(self.ensemble_size, -1, *event)
        out = x.new_zeros(self.ensemble_size, self.rows_per_member, *event)
        out[self.member, self.rank] = x.reshape(-1, *event)
        return out

    def unpack(self, y: torch.Tensor, event_dims: int) -> torch.Tensor:
        """``[K, M, *event]`` -> ``[*B, *event]``: the inverse of :meth:`pack`."""
        event = y.shape[y.ndim - event_dims:]
        if self.mode == "grouped":
            y = y[self.member, self.rank]
        return y.reshape(*self.batch_shape, *event)

    def rows(self, per_member: torch.Tensor) -> torch.Tensor:
        """A per-member value ``[K, *event]`` given to every row: ``[*B, *event]``."""
        event = per_member.shape[1:]
        if self.mode == "single":
            return per_member[0].expand(*self.batch_shape, *event)
        if self.mode == "leading":
            view = per_member.reshape(self.ensemble_size, *([1] * (len(self.batch_shape) - 1)), *event)
            return view.expand(*self.batch_shape, *event)
        return per_member[self.member].reshape(*self.batch_shape, *event)


def select_members(model, indices):
    """A new model of ``model``'s class made of the given members, in that order."""
    idx = torch.as_tensor(list(indices), dtype=torch.long)
    if idx.numel() == 0 or int(idx.min()) < 0 or int(idx.max()) >= model.ensemble_size:
        raise ValueError(f"member indices must be a non-empty subset of range({model.ensemble_size}), "
                         f"got {idx.tolist()}")
    members = set(model.member_parameter_names())
    out = type(model)(dataclasses.replace(model.config, ensemble_size=idx.numel()))
    out.load_state_dict({k: v.index_select(0, idx.to(v.device)) if k in members else v
                         for k, v in model.state_dict().items()})
    return _like(out, model, model.env_id)


def stack_members(cls, models):
    """One ``cls`` ensemble of every member of ``models``, in order; ``ValueError`` names what
    keeps them apart (another architecture, other normalisation statistics, another task)."""
    models = list(models)
    if not models or not all(isinstance(m, cls) for m in models):
        raise ValueError(f"from_members needs a non-empty list of {cls.__name__}, got "
                         f"{[type(m).__name__ for m in models]}")
    first = models[0]
    task = next((m.env_id for m in models if m.env_id), None)
    shared = dataclasses.replace(first.config, ensemble_size=1)
    members = set(first.member_parameter_names())
    states = [m.state_dict() for m in models]
    for i, (m, state) in enumerate(zip(models, states)):
        if dataclasses.replace(m.config, ensemble_size=1) != shared:
            differ = [f.name for f in dataclasses.fields(shared) if getattr(m.config, f.name) != getattr(shared, f.name)]
            raise ValueError(f"model {i} has another architecture than model 0 (config fields {differ}); "
                             "an ensemble's members share one")
        for name, value in state.items():
            # float tolerance: the same data's statistics, computed in another order (a memmap), may round apart
            if name not in members and not torch.allclose(value.cpu(), states[0][name].cpu(), rtol=1e-5, atol=1e-7):
                raise ValueError(f"model {i}'s {name!r} differs from model 0's: they normalise with other "
                                 "statistics, so they were trained on other data; an ensemble has one normalisation")
        if m.env_id and m.env_id != task:
            raise ValueError(f"model {i} models {m.env_id!r}, an earlier model {task!r}")
    out = cls(dataclasses.replace(first.config, ensemble_size=sum(m.ensemble_size for m in models)))
    out.load_state_dict({name: torch.cat([s[name].cpu() for s in states]) if name in members else value
                         for name, value in states[0].items()})
    return _like(out, first, task)


def _like(out, model, env_id):
    """``out`` with ``model``'s episode starts, device and train/eval mode, modelling ``env_id``."""
    out.env_id, out.initial_observations = env_id, model.initial_observations
    return out.to(model.action_low.device).train(model.training)
