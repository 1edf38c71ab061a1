"""The policy-conditioned world model (PCM) and its policy-agnostic ablation (PAM).

Time indexing, used everywhere in the package: the encoder state at step ``t`` is
``(hidden_t, embedding_t)`` and summarises the trajectory ``tau_{0:t-1}``; it never sees ``a_t``.
At an episode start the encoder consumes a zero input from a zero hidden state. After step ``t``
the state advances with ``(normalised s_t, a_t)``. Sequence mode (training) and step mode
(rollouts) follow this one rule, so they agree numerically.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch.nn import functional as F
from torchrl.modules import TanhNormal

from torchrl_pcm.checkpoint import (  # noqa: F401 (importable here, as before)
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    check_finite_weights,
    checkpoint_payload,
    model_from_payload,
)
from torchrl_pcm.ensemble import MemberLayout, select_members, stack_members
from torchrl_pcm.fileio import atomic_torch_save, read_checkpoint
from torchrl_pcm.keys import EMBEDDING, HIDDEN, MEMBER, TERMINATION_PROB
from torchrl_pcm.model_config import WorldModelConfig
from torchrl_pcm.nn import PolicyEncoder, ResidualMLP, SoftClampedLogVar


class DynamicsPrediction(NamedTuple):
    """Gaussian over normalised ``[delta observation, reward]``, plus a termination logit."""

    loc: torch.Tensor
    logvar: torch.Tensor
    termination_logit: torch.Tensor | None


class PolicyConditionedWorldModel(TensorDictModuleBase):
    """Dynamics ``T(s_{t+1}, r_t | s_t, a_t, z_t)`` with a recurrent policy encoder ``z_t = q(tau_{0:t-1})``.

    Observations are normalised with dataset statistics held as buffers; the dynamics predicts a
    Gaussian over the normalised ``[delta observation, reward]``. With
    ``config.policy_conditioned=False`` it is PAM: no encoder, no decoder, and ``state`` is ``None``.

    The encoder state is a TensorDict (``"hidden"`` ``[*B, layers, H]``, ``"embedding"``
    ``[*B, E]``), stored in rollouts and training batches under ``"pcm"``. Calling the model on a
    TensorDict (:meth:`forward`) predicts one step; imagined rollouts go through
    :class:`torchrl_pcm.envs.PCMEnv`, whose one step adds clamping, termination and truncation.

    Examples:
        >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=3, act_dim=2))
        >>> state = model.initial_state((4,))
        >>> state = model.advance(state, torch.zeros(4, 3), torch.zeros(4, 2))
        >>> state["hidden"].shape, state["embedding"].shape
        (torch.Size([4, 3, 128]), torch.Size([4, 128]))
    """

    def __init__(self, config: WorldModelConfig, stats: Mapping | object | None = None):
        super().__init__()
        self.config = config
        c = config
        self.obs_dim, self.act_dim = c.obs_dim, c.act_dim
        self.policy_conditioned = c.policy_conditioned
        self.ensemble_size = K = c.ensemble_size
        cond = c.embedding_size if c.policy_conditioned else 0
        self.dynamics = ResidualMLP(
            c.obs_dim + c.act_dim, 2 * (c.obs_dim + 1) + int(c.learned_termination),
            c.hidden_size, c.num_layers, c.dropout, cond_dim=cond, ensemble_size=K,
        )
        self.logvar_clamp = SoftClampedLogVar(c.obs_dim + 1, c.init_max_logvar, c.init_min_logvar, K)
        if c.policy_conditioned:
            self.encoder = PolicyEncoder(
                c.obs_dim + c.act_dim, c.encoder_hidden_size, c.encoder_layers, c.embedding_size, K
            )
            self.decoder = ResidualMLP(
                c.obs_dim, 2 * c.act_dim, c.decoder_hidden_size, c.decoder_layers, c.dropout,
                cond_dim=c.embedding_size, ensemble_size=K,
            )
        else:
            self.encoder = None
            self.decoder = None
        self.register_buffer("action_low", _as_vector(c.action_low, c.act_dim, "action_low"))
        self.register_buffer("action_high", _as_vector(c.action_high, c.act_dim, "action_high"))
        if not bool((self.action_low < self.action_high).all()):
            raise ValueError("action_low must be below action_high in every dimension")
        for name, dim, fill in (
            ("obs_mean", c.obs_dim, 0.0), ("obs_std", c.obs_dim, 1.0),
            ("delta_mean", c.obs_dim, 0.0), ("delta_std", c.obs_dim, 1.0),
            ("reward_mean", 1, 0.0), ("reward_std", 1, 1.0),
            ("obs_low", c.obs_dim, -float("inf")), ("obs_high", c.obs_dim, float("inf")),
        ):
            self.register_buffer(name, torch.full((dim,), fill))
        if stats is not None:
            self.set_normalization(stats)
        # Facts about the training data that make a saved model self-sufficient for offline OPE:
        # which task it models (termination rule, policy specs) and where its episodes start.
        self.env_id: str | None = None
        self.initial_observations: torch.Tensor | None = None
        self.in_keys = ["observation", "action"] + ([HIDDEN, EMBEDDING] if self.policy_conditioned else [])
        self.out_keys = [("next", "observation"), ("next", "reward")] + (
            [("next", *HIDDEN), ("next", *EMBEDDING)] if self.policy_conditioned else []
        ) + ([("next", *TERMINATION_PROB)] if c.learned_termination else [])

    # ------------------------------------------------------------------ normalisation
    def set_normalization(self, stats: Mapping | object) -> None:
        """Copy dataset statistics into the buffers.

        ``stats`` is a mapping or an object with ``obs_mean``, ``obs_std``, ``delta_mean``,
        ``delta_std``, ``reward_mean``, ``reward_std`` and optionally ``obs_min``/``obs_max``.
        """
        def get(name):
            return stats.get(name) if isinstance(stats, Mapping) else getattr(stats, name, None)

        for name, buffer_name in (
            ("obs_mean", "obs_mean"), ("obs_std", "obs_std"), ("delta_mean", "delta_mean"),
            ("delta_std", "delta_std"), ("reward_mean", "reward_mean"),
            ("reward_std", "reward_std"), ("obs_min", "obs_low"), ("obs_max", "obs_high"),
        ):
            value = get(name)
            if value is None:
                if name in ("obs_min", "obs_max"):
                    continue
                raise KeyError(f"normalisation statistics lack {name!r}")
            buffer = getattr(self, buffer_name)
            value = torch.as_tensor(value, dtype=buffer.dtype, device=buffer.device).reshape(-1)
            if value.shape != buffer.shape:
                raise ValueError(
                    f"statistic {name!r} has shape {tuple(value.shape)}, expected {tuple(buffer.shape)}"
                )
            if name.endswith("std") and not bool((value > 0).all()):
                raise ValueError(f"statistic {name!r} must be positive, got {value.tolist()}")
            buffer.copy_(value)

    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def normalize_targets(self, obs: torch.Tensor, next_obs: torch.Tensor, reward: torch.Tensor):
        """Normalised ``[delta observation, reward]`` regression target."""
        delta = (next_obs - obs - self.delta_mean) / self.delta_std
        return torch.cat([delta, (reward - self.reward_mean) / self.reward_std], dim=-1)

    def denormalize_targets(self, obs: torch.Tensor, target: torch.Tensor):
        """``(next_obs, reward)`` that a normalised ``[delta, reward]`` target (or prediction) from
        ``obs`` stands for: the inverse of :meth:`normalize_targets`."""
        next_obs = obs + target[..., : self.obs_dim] * self.delta_std + self.delta_mean
        return next_obs, target[..., self.obs_dim:] * self.reward_std + self.reward_mean

    # ------------------------------------------------------------------ encoder
    def members(self, batch_shape, member=None) -> MemberLayout:
        """How a batch meets this model's members (see :class:`~torchrl_pcm.ensemble.MemberLayout`):
        ``member`` is ``None`` (the first batch dim is the member), indices ``[*B]``, or a layout."""
        if isinstance(member, MemberLayout):
            return member
        return MemberLayout(self.ensemble_size, batch_shape, member)

    def initial_state(self, batch_shape: Sequence[int] | torch.Size = (), member=None) -> TensorDict | None:
        """Encoder state at an episode start: a TensorDict with ``"hidden"`` ``[*B, layers, H]``
        and ``"embedding"`` ``[*B, E]`` (the entries stored under ``"pcm"``); ``None`` for PAM.

        For an ensemble each row gets its member's start state (``member`` as in :meth:`members`).
        """
        if not self.policy_conditioned:
            return None
        batch_shape = torch.Size(batch_shape)
        layout = self.members(batch_shape, member)
        c, K = self.config, self.ensemble_size
        ref = self.action_low
        inputs = torch.zeros(K, 1, 1, c.obs_dim + c.act_dim, device=ref.device, dtype=ref.dtype)
        hidden = torch.zeros(K, 1, c.encoder_layers, c.encoder_hidden_size, device=ref.device, dtype=ref.dtype)
        z, last = self.encoder(inputs, hidden)
        return TensorDict(
            {"hidden": layout.rows(last[:, 0]).clone(), "embedding": layout.rows(z[:, 0, 0]).clone()},
            batch_size=batch_shape, device=ref.device,
        )

    def encoder_inputs(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.normalize_obs(obs), action], dim=-1)

    def advance(self, state: TensorDictBase | None, obs: torch.Tensor, action: torch.Tensor,
                member=None):
        """The encoder state after one real or imagined ``(s_t, a_t)``, for any batch dims.

        Args:
            state: a TensorDict with ``"hidden"`` and ``"embedding"`` (``None`` for PAM).
            obs, action: ``[*B, obs_dim]`` and ``[*B, act_dim]``.
            member: for an ensemble, which member each row follows (see :meth:`members`).
        """
        if state is None:
            return None
        batch = obs.shape[:-1]
        layout = self.members(batch, member)
        inputs = layout.pack(self.encoder_inputs(obs, action), 1).unsqueeze(2)
        z, last = self.encoder(inputs, layout.pack(state.get("hidden"), 2))
        return TensorDict(
            {"hidden": layout.unpack(last, 2), "embedding": layout.unpack(z[:, :, 0], 1)},
            batch_size=batch, device=obs.device,
        )

    def sequence(self, obs: torch.Tensor, action: torch.Tensor, state: TensorDictBase | None = None,
                 reset: torch.Tensor | None = None, every_step: bool = False):
        """Embeddings for a chunk ``[B, T]`` and the state after it (truncated BPTT / training).

        Args:
            obs, action: ``[*B, T, obs_dim]`` and ``[*B, T, act_dim]``, with ``*B`` ``[B]``, or
                ``[K, B]`` for an ensemble (member ``k`` reads slice ``k``).
            state: encoder state at the chunk's first step, batch ``[*B]``; ``None`` means the
                chunk starts its episodes.
            reset: bool ``[*B]``: the rows whose chunk starts an episode (they start from
                :meth:`initial_state`, whatever ``state`` holds).
            every_step: give every step's encoder state in place of the embeddings: a TensorDict
                ``[*B, T]`` whose ``"hidden"`` at ``t`` has read the steps before ``t`` and gives
                ``"embedding"`` ``t``, e.g. to branch imagined chains off the real history.

        Returns:
            ``(embeddings [*B, T, E], state after the chunk)``; ``(None, None)`` for PAM.
        """
        if not self.policy_conditioned:
            return None, None
        batch = obs.shape[:-2]
        layout = self.members(batch)
        if state is None:
            state = self.initial_state(batch)
        elif reset is not None:
            state = torch.where(reset.reshape(batch), self.initial_state(batch), state)
        z, hidden = self.encoder(layout.pack(self.encoder_inputs(obs, action), 2),
                                 layout.pack(state.get("hidden"), 2), every_step)
        z, hidden = layout.unpack(z, 2), layout.unpack(hidden, 2 + every_step)
        embeddings = torch.cat([state.get("embedding").unsqueeze(-2), z[..., :-1, :]], dim=-2)
        last = TensorDict({"hidden": hidden[..., -1, :, :] if every_step else hidden, "embedding": z[..., -1, :]},
                          batch_size=batch, device=obs.device)
        if not every_step:
            return embeddings, last
        hidden = torch.cat([state.get("hidden").unsqueeze(-3), hidden[..., :-1, :, :]], dim=-3)  # shifted, as z
        return TensorDict({"hidden": hidden, "embedding": embeddings}, obs.shape[:-1], device=obs.device), last

    # ------------------------------------------------------------------ dynamics / decoder
    def predict(self, obs: torch.Tensor, action: torch.Tensor, embedding: torch.Tensor | None,
                member=None):
        """The dynamics head on normalised inputs: a :class:`DynamicsPrediction` (``member``: see
        :meth:`members`)."""
        layout = self.members(obs.shape[:-1], member)
        cond = None if embedding is None else layout.pack(embedding, 1)
        out = self.dynamics(layout.pack(torch.cat([self.normalize_obs(obs), action], dim=-1), 1), cond)
        d = self.obs_dim + 1
        logit = layout.unpack(out[..., 2 * d:], 1) if self.config.learned_termination else None
        # the log-variance bounds are per member: clamp in the members' layout
        return DynamicsPrediction(layout.unpack(out[..., :d], 1),
                                  layout.unpack(self.logvar_clamp(out[..., d:2 * d]), 1), logit)

    def decode(self, obs: torch.Tensor, embedding: torch.Tensor, member=None) -> TanhNormal:
        """The policy decoder ``p(a | s, z)`` as a TorchRL ``TanhNormal`` inside the action bounds."""
        if self.decoder is None:
            raise RuntimeError("PAM (policy_conditioned=False) has no policy decoder")
        layout = self.members(obs.shape[:-1], member)
        out = self.decoder(layout.pack(self.normalize_obs(obs), 1), layout.pack(embedding, 1))
        loc, raw_scale = layout.unpack(out, 1).chunk(2, dim=-1)
        scale = F.softplus(raw_scale) + 1e-4
        return TanhNormal(loc, scale, low=self.action_low, high=self.action_high)

    def forward(
        self,
        tensordict: TensorDictBase,
        sample: bool = False,
        generator: torch.Generator | None = None,
    ) -> TensorDictBase:
        """The model's raw one-step prediction, for any batch dims.

        Reads ``"observation"``, ``"action"``, (PCM) ``("pcm", "hidden")`` /
        ``("pcm", "embedding")`` and (ensembles) ``("pcm", "member")`` ``[*B, 1]``; writes ``("next", "observation")``, ``("next", "reward")``, the
        advanced encoder state under ``("next", "pcm")`` and, with a termination head,
        ``("next", "pcm", "termination_prob")``. Predictions are the Gaussian's mean, or a draw
        from it with ``sample=True``. Nothing is clamped or checked here: the one imagined step
        with those rules is :class:`torchrl_pcm.envs.ImaginedStep`, which calls this.

        Examples:
            >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=3, act_dim=2))
            >>> td = TensorDict({"observation": torch.zeros(4, 3), "action": torch.zeros(4, 2),
            ...                  "pcm": model.initial_state((4,))}, batch_size=[4])
            >>> out = model(td)
            >>> out["next", "observation"].shape, out["next", "pcm", "hidden"].shape
            (torch.Size([4, 3]), torch.Size([4, 3, 128]))
        """
        obs, action = tensordict.get("observation"), tensordict.get("action")
        state = tensordict.get("pcm").select("hidden", "embedding") if self.policy_conditioned else None
        member = tensordict.get(MEMBER, None)
        next_obs, reward, next_state, termination_prob = self.predict_step(
            obs, action, state, sample=sample, generator=generator,
            member=None if member is None else member[..., 0])
        tensordict.set(("next", "observation"), next_obs)
        tensordict.set(("next", "reward"), reward)
        if next_state is not None:
            tensordict.set(("next", "pcm"), next_state)
        if termination_prob is not None:
            tensordict.set(("next", *TERMINATION_PROB), termination_prob)
        return tensordict

    def predict_step(self, obs, action, state=None, sample: bool = False,
                     generator: torch.Generator | None = None, member=None):
        """:meth:`forward` on tensors: ``(next_obs, reward, next_state, termination_prob)``.

        ``state`` and ``next_state`` are encoder-state TensorDicts (``None`` for PAM);
        ``termination_prob`` is ``None`` without a termination head; ``member``: see :meth:`members`.
        """
        layout = self.members(obs.shape[:-1], member)
        pred = self.predict(obs, action, None if state is None else state.get("embedding"), layout)
        loc = pred.loc
        if sample:
            noise = torch.randn(loc.shape, generator=generator, device=loc.device, dtype=loc.dtype)
            loc = loc + noise * (0.5 * pred.logvar).exp()
        next_obs, reward = self.denormalize_targets(obs, loc)
        term = None if pred.termination_logit is None else torch.sigmoid(pred.termination_logit)
        return next_obs, reward, self.advance(state, obs, action, layout), term

    # ------------------------------------------------------------------ ensembles
    def member_parameter_names(self) -> list[str]:
        """State-dict entries with a leading member dimension (every weight; not the statistics)."""
        return [name for name, _ in self.named_parameters()]

    def upgrade_state_dict(self, state_dict: Mapping) -> dict:
        """A format-1 (single-model) state dict in this format: each weight gains a member dim."""
        members = set(self.member_parameter_names())
        return {k: v.unsqueeze(0) if k in members else v for k, v in state_dict.items()}

    def select_members(self, indices) -> PolicyConditionedWorldModel:
        """A new model made of the given members (e.g. the elites), in that order.

        Examples:
            >>> ens = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=3, act_dim=1, ensemble_size=3))
            >>> one = ens.select_members([2])
            >>> one.ensemble_size, torch.equal(one.dynamics.input_layer.weight[0], ens.dynamics.input_layer.weight[2])
            (1, True)
        """
        return select_members(self, indices)

    @classmethod
    def from_members(cls, models: Sequence[PolicyConditionedWorldModel]) -> PolicyConditionedWorldModel:
        """One ensemble of the members of ``models`` (trained apart: per seed, on several machines), in
        order; the inverse of :meth:`select_members`. Same ``config`` but ``ensemble_size``, same data.

        Examples:
            >>> a, b = (PolicyConditionedWorldModel(WorldModelConfig(obs_dim=3, act_dim=1)) for _ in "ab")
            >>> ens = PolicyConditionedWorldModel.from_members([a, b])
            >>> ens.ensemble_size, torch.equal(ens.decoder.input_layer.weight[1], b.decoder.input_layer.weight[0])
            (2, True)
        """
        return stack_members(cls, models)

    # ------------------------------------------------------------------ persistence
    def checkpoint_dict(self, state_dict: Mapping | None = None) -> dict:
        """Everything needed to rebuild the model: format tags, config, weights, buffers
        (``state_dict``: other weights of this architecture to write instead, e.g. the best)."""
        return checkpoint_payload(self, state_dict)

    def check_finite(self, when: str = "", state_dict: Mapping | None = None) -> None:
        """Raise ``FloatingPointError`` if a weight or statistic is NaN/inf (a diverged model)."""
        check_finite_weights(state_dict or self.state_dict(), when)

    def save(self, path: str | os.PathLike, state_dict: Mapping | None = None) -> Path:
        """Write the model (or ``state_dict``, weights of this architecture) atomically
        (temporary file, then rename); refuses non-finite weights."""
        self.check_finite(state_dict=state_dict)
        return atomic_torch_save(self.checkpoint_dict(state_dict), path)

    @classmethod
    def from_checkpoint_dict(cls, payload: Mapping, source: str = "<dict>"):
        """The model a :meth:`checkpoint_dict` (or a trainer checkpoint) describes, any format version."""
        return model_from_payload(cls, payload, source)

    @classmethod
    def load(cls, path: str | os.PathLike, map_location=None) -> PolicyConditionedWorldModel:
        """Load a model saved by :meth:`save` (or a trainer checkpoint).

        Raises ``FileNotFoundError`` (no such file) or a ``ValueError`` that names the file (corrupt,
        not a checkpoint, or of an incompatible version).

        Examples:
            >>> import tempfile, os
            >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=3, act_dim=1))
            >>> path = model.save(os.path.join(tempfile.mkdtemp(), "model.pt"))
            >>> PolicyConditionedWorldModel.load(path).config == model.config
            True
        """
        model = cls.from_checkpoint_dict(read_checkpoint(path), source=str(path))
        return model if map_location is None else model.to(map_location)


def _as_vector(value, dim: int, name: str) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=torch.float32).reshape(-1)
    if t.numel() == 1:
        t = t.expand(dim).clone()
    if t.shape != (dim,):
        raise ValueError(f"{name} must be a scalar or have {dim} entries, got {t.numel()}")
    return t
