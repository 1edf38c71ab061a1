"""PCMLoss: the paper's eq. (6) as a TorchRL LossModule."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch.nn import functional as F
from torchrl.objectives import LossModule

from torchrl_pcm.keys import EMBEDDING, HIDDEN, IS_INIT, MASK, VALID_NEXT
from torchrl_pcm.world_model import PolicyConditionedWorldModel

ROLLOUT_ENCODERS = ("data", "predicted", "predicted_fixed")


class PCMLoss(LossModule):
    """Negative log-likelihood of the dynamics plus ``lambda`` times the decoder's action NLL.

    Reads a ``[B, T]`` TensorDict of episode chunks (``observation``, ``action``,
    ``("next", "observation")``, ``("next", "reward")``, the padding mask ``("pcm", "mask")``
    and optionally ``("pcm", "valid_next")`` for steps whose next observation is unknown, e.g.
    D4RL timeouts). All terms are averaged over real steps only, so padding never changes the loss.

    Args:
        model: the world model (PCM or PAM).
        action_weight: lambda, the weight of the action-reconstruction term (paper: 0.01).
        logvar_bound_weight: weight of the log-variance bound penalty (paper's code: 0.01).
        dynamics_loss: ``"nll"`` (Gaussian NLL, default) or ``"mse"``.
        termination_weight: weight of the BCE of a learned termination head, when the model has one.
        rollout_steps: ``k``: besides the one-step loss, score the model's own open-loop
            predictions ``2..k`` steps ahead from every step of the chunk, each step fed the
            model's previous predicted state and the data's action, with the gradient through
            the chain (against compounding error; ``1``, the default and the paper's: one-step
            only). ``loss_rollout`` is the squared error in normalised units, averaged over the
            steps ``2..k`` and over each one's usable targets.
        rollout_encoder: PCM: the policy embedding of those chains' steps. ``"data"`` (default):
            the teacher-forced one, read from the real history. ``"predicted"``: the encoder
            branches off the real history at the chain's start and reads the chain's own
            predicted states, as in an imagined rollout, so the gradient reaches how the
            encoder reads the model's errors (one encoder step per chain step).
            ``"predicted_fixed"``: the same embeddings, as constants to the loss at every chain
            step after the first: the dynamics learn to act on the embeddings an imagined
            rollout gives them, and the encoder cannot learn to correct the model's errors (it
            learns from the chains only through the embedding of their first, one-step
            prediction, read from the real history).
        rollout_weight: weight of ``loss_rollout``.
        rollout_stride: start the open-loop chains at every ``rollout_stride``-th step of the
            chunk only (``0, s, 2s, ...``; neighbouring chains overlap nearly step for step),
            which cuts the term's cost, though by less than ``s``: its many small operations cost
            per call (``s = 4``, ``k = 5``: 1.3-1.4x a one-step update instead of 1.7-1.8x on
            the benchmarks' CPU sizes); ``1``: from every step.
        action_stride: score the decoder's action reconstruction at every ``action_stride``-th
            step of the chunk only (``0, s, 2s, ...``): the decoder is as large as the dynamics
            network, and the embedding of every step still gets gradient through the encoder's
            recurrence and the dynamics term; ``1`` (default, the paper's): every step.
        count_reducer: training across processes: a function that turns this process's step
            counts ``[2, K]`` (the steps with a usable next observation, then all real steps,
            per member; then the decoded steps with ``action_stride > 1``; then one row per
            open-loop horizon with ``rollout_steps > 1``) into the counts of the whole batch over every process (an all-reduce
            sum). Each term is then this process's share of the whole batch's mean, and the sum
            of the processes' gradients is the gradient of one process holding the whole batch.
            :class:`~torchrl_pcm.training.WorldModelTrainer` sets it when it trains across
            processes; ``None`` (default): this batch is the whole batch.
        input_noise: ``sigma``: while training, the dynamics read each observation plus Gaussian
            noise of ``sigma`` times the data's observation std, and are scored against the real
            next observation (the delta target is taken from the noisy input), so the model learns
            to steer states that left the data back to it, against compounding error in imagined
            rollouts. The encoder and the decoder read the real observations; a model in eval
            mode (the holdout scores) gets no noise. ``0`` (default): none.
        embedding_dropout: ``p`` (PCM only): while training, each step's dynamics read the
            encoder's start embedding (the one that knows nothing of the policy) in place of
            their own with probability ``p``, so the dynamics cannot lean on every detail of the
            embedding of the episode at hand: on held-out episodes and in imagined rollouts the
            embedding is never the one it trained on. The one-step term only: the decoder and
            the open-loop chains (``rollout_steps > 1``) read the real embeddings; a model in
            eval mode gets none. ``0`` (default): none.
        condition_on_policy: ``False`` (PCM only; the warm-up of
            ``TrainingConfig.encoder_warmup``): every step's dynamics read the encoder's start
            embedding, a constant, and neither the encoder nor the decoder runs, so the update
            costs about a PAM update; ``loss_action`` is zero and no encoder state is returned.

    The encoder state at the chunk's first step is read from the input, TorchRL-style:
    ``("pcm", "hidden")`` ``[B, T, layers, H]`` and ``("pcm", "embedding")`` ``[B, T, E]``, of which
    step 0 is used (an expanded view costs nothing); without them the chunks start their
    episodes. Rows whose ``"is_init"`` is ``True`` at step 0 start their episode there (the
    carried state is ignored), so one batch may mix chunks that continue episodes and chunks
    that start them. The output holds ``loss_dynamics``, ``loss_action``, ``loss_logvar_bound``
    (and ``loss_termination``, ``loss_rollout``), the diagnostics ``dynamics_mse`` and
    ``action_nll`` (and ``member_rollout_mse``, each member's open-loop error before
    ``rollout_weight``), and the detached encoder state after the chunk under
    ``("pcm", "hidden")`` / ``("pcm", "embedding")`` (``[B, ...]``) for truncated BPTT.

    An ensemble of ``K`` members reads ``[K, B, T]`` chunks, member ``k`` its slice ``k``. Each
    term is a per-member average and the loss sums them over members, so every member gets the
    gradient it would get alone; ``member_dynamics_mse`` ``[K]`` holds the members' MSEs and
    ``dynamics_mse`` their mean.

    Examples:
        >>> from torchrl_pcm.world_model import WorldModelConfig
        >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=3, act_dim=2))
        >>> loss = PCMLoss(model)
        >>> td = TensorDict({"observation": torch.randn(4, 5, 3), "action": torch.rand(4, 5, 2) * 2 - 1,
        ...     ("next", "observation"): torch.randn(4, 5, 3), ("next", "reward"): torch.randn(4, 5, 1),
        ...     ("pcm", "mask"): torch.ones(4, 5, dtype=torch.bool)}, batch_size=[4, 5])
        >>> out = loss(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_action', 'loss_dynamics', 'loss_logvar_bound']
    """

    @dataclass
    class _AcceptedKeys:
        observation: str = "observation"
        action: str = "action"
        next_observation: tuple = ("next", "observation")
        reward: tuple = ("next", "reward")
        terminated: tuple = ("next", "terminated")
        mask: tuple = MASK
        valid_next: tuple = VALID_NEXT
        hidden: tuple = HIDDEN
        embedding: tuple = EMBEDDING
        is_init: str = IS_INIT

    default_keys = _AcceptedKeys

    def __init__(
        self,
        model: PolicyConditionedWorldModel,
        action_weight: float = 0.01,
        logvar_bound_weight: float = 0.01,
        dynamics_loss: str = "nll",
        termination_weight: float = 1.0,
        count_reducer=None,
        rollout_steps: int = 1,
        rollout_weight: float = 1.0,
        rollout_stride: int = 1,
        action_stride: int = 1,
        input_noise: float = 0.0,
        condition_on_policy: bool = True,
        rollout_encoder: str = "data",
        embedding_dropout: float = 0.0,
    ):
        super().__init__()
        if dynamics_loss not in ("nll", "mse"):
            raise ValueError(f"dynamics_loss must be 'nll' or 'mse', got {dynamics_loss!r}")
        if action_weight < 0:
            raise ValueError(f"action_weight must be >= 0, got {action_weight}")
        if rollout_steps < 1:
            raise ValueError(f"rollout_steps must be >= 1 (1: the one-step loss only), got {rollout_steps}")
        if rollout_stride < 1:
            raise ValueError(f"rollout_stride must be >= 1 (1: a chain from every step), got {rollout_stride}")
        if action_stride < 1:
            raise ValueError(f"action_stride must be >= 1 (1: decode every step), got {action_stride}")
        if rollout_encoder not in ROLLOUT_ENCODERS:
            raise ValueError(f"rollout_encoder must be one of {ROLLOUT_ENCODERS}, got {rollout_encoder!r}")
        if not 0 <= embedding_dropout < 1:
            raise ValueError(f"embedding_dropout must be in [0, 1) (0: none), got {embedding_dropout}")
        if not input_noise >= 0:
            raise ValueError(f"input_noise must be >= 0 (0: none), got {input_noise}")
        # stored as a plain attribute: LossModule's convert_to_functional is not needed here
        self.model = model
        self.action_weight = action_weight
        self.logvar_bound_weight = logvar_bound_weight
        self.dynamics_loss = dynamics_loss
        self.termination_weight = termination_weight
        self.count_reducer = count_reducer
        self.rollout_steps = rollout_steps
        self.rollout_weight = rollout_weight
        self.rollout_stride = rollout_stride
        self.action_stride = action_stride
        self.input_noise = input_noise
        self.condition_on_policy = condition_on_policy
        self.rollout_encoder = rollout_encoder
        self.embedding_dropout = embedding_dropout

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.observation, k.action, k.next_observation, k.reward, k.mask]

    @property
    def out_keys(self):
        return ["loss_dynamics", "loss_action", "loss_logvar_bound"]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        model = self.model
        obs = tensordict.get(k.observation)
        action = tensordict.get(k.action)
        K = model.ensemble_size
        if obs.ndim != 3 + (K > 1) or (K > 1 and obs.shape[0] != K):
            want = "[B, T, obs_dim]" if K == 1 else f"[{K}, B, T, obs_dim] (one slice per member)"
            raise ValueError(
                f"PCMLoss expects {want} chunks, got {k.observation!r} of shape {tuple(obs.shape)}"
            )
        steps = obs.shape[:-1]
        mask = tensordict.get(k.mask, None)
        mask = torch.ones(steps, dtype=torch.bool, device=obs.device) if mask is None else mask.bool()
        mask = mask.reshape(steps)
        valid_next = tensordict.get(k.valid_next, None)
        dyn_mask = mask if valid_next is None else mask & valid_next.reshape(mask.shape).bool()

        conditioned = model.policy_conditioned and self.condition_on_policy
        state = reset = states = None
        branch = conditioned and self.rollout_steps > 1 and self.rollout_encoder != "data"
        if conditioned and k.hidden in tensordict.keys(True):
            time_dim = obs.ndim - 2
            state = TensorDict({"hidden": tensordict.get(k.hidden).select(time_dim, 0),
                                "embedding": tensordict.get(k.embedding).select(time_dim, 0)},
                               batch_size=obs.shape[:-2])
            if k.is_init in tensordict.keys(True):  # rows whose chunk starts a new episode
                reset = tensordict.get(k.is_init).reshape(steps).select(time_dim, 0)
        if model.policy_conditioned and not conditioned:  # warm-up: the start embedding at every step
            embeddings, last_state = model.initial_state(steps).get("embedding").detach(), None
        elif branch:  # the chains need the encoder's whole state at every step
            states, last_state = model.sequence(obs, action, state, reset, every_step=True)
            embeddings = states.get("embedding")
        else:
            embeddings, last_state = model.sequence(obs, action, state, reset)
        dyn_obs = obs  # what the dynamics read: with input noise, a perturbed copy
        if self.input_noise > 0 and model.training:
            dyn_obs = obs + self.input_noise * model.obs_std * torch.randn_like(obs)
        dyn_embeddings = embeddings
        if conditioned and self.embedding_dropout > 0 and model.training:
            dropped = torch.rand(steps, device=obs.device) < self.embedding_dropout
            dyn_embeddings = torch.where(dropped.unsqueeze(-1), model.initial_state(steps).get("embedding"), embeddings)
        pred = model.predict(dyn_obs, action, dyn_embeddings)
        target = model.normalize_targets(
            dyn_obs, tensordict.get(k.next_observation), tensordict.get(k.reward)
        )
        # zero the unusable targets first, so a zeroed or NaN next observation never reaches the loss
        target = torch.where(dyn_mask.unsqueeze(-1), target, torch.zeros_like(target))
        sq_err = (pred.loc - target).pow(2)
        dyn_weight = dyn_mask.to(obs.dtype)
        weight = mask.to(obs.dtype)
        totals = torch.stack([_member_totals(dyn_weight, K), _member_totals(weight, K)])
        decoded = (slice(None),) * (obs.ndim - 2) + (slice(None, None, self.action_stride),)
        if conditioned and self.action_stride > 1:
            totals = torch.cat([totals, _member_totals(weight[decoded], K)[None]])
        chain = None
        if self.rollout_steps > 1:
            next_obs, reward = tensordict.get(k.next_observation), tensordict.get(k.reward)
            chain = _open_loop_errors(model, dyn_obs, action, embeddings, pred.loc, next_obs, reward, dyn_mask,
                                      self.rollout_steps, self.rollout_stride, states,
                                      train_encoder=self.rollout_encoder == "predicted")
            totals = torch.cat([totals, torch.stack([_member_totals(w, K) for _, w in chain])])
        if self.count_reducer is not None:
            totals = self.count_reducer(totals)
        dyn_total, step_total = totals[0], totals[1]
        member_mse = _member_means(sq_err.mean(-1), dyn_weight, dyn_total)
        mse = member_mse.sum()
        if self.dynamics_loss == "nll":
            nll = 0.5 * (sq_err * torch.exp(-pred.logvar) + pred.logvar).mean(-1)
            loss_dynamics = _member_means(nll, dyn_weight, dyn_total).sum()
        else:
            loss_dynamics = mse
        out = {
            "loss_dynamics": loss_dynamics,
            "loss_logvar_bound": self.logvar_bound_weight * model.logvar_clamp.penalty(),
            "dynamics_mse": mse.detach() / K,
            "member_dynamics_mse": member_mse.detach(),
        }
        if chain is not None:  # each horizon's members' means, averaged over the horizons
            horizons = [_member_means(err, w, total) for (err, w), total in zip(chain, totals[-len(chain):])]
            member_rollout = torch.stack(horizons).mean(0)
            out["loss_rollout"] = self.rollout_weight * member_rollout.sum()
            out["member_rollout_mse"] = member_rollout.detach()
        if conditioned:
            dist = model.decode(obs[decoded], embeddings[decoded])
            margin = 1e-3 * (model.action_high - model.action_low)
            clamped = torch.maximum(torch.minimum(action[decoded], model.action_high - margin),
                                    model.action_low + margin)
            action_total = step_total if self.action_stride == 1 else totals[2]
            action_nll = _member_means(-dist.log_prob(clamped), weight[decoded], action_total).sum()
            out["loss_action"] = self.action_weight * action_nll
            out["action_nll"] = action_nll.detach() / K
        else:
            out["loss_action"] = torch.zeros((), device=obs.device)
        if pred.termination_logit is not None:
            terminated = tensordict.get(k.terminated).reshape(mask.shape).to(obs.dtype)
            bce = F.binary_cross_entropy_with_logits(
                pred.termination_logit.squeeze(-1), terminated, reduction="none"
            )
            out["loss_termination"] = self.termination_weight * _member_means(bce, weight, step_total).sum()
        result = TensorDict(out, batch_size=[])
        if last_state is not None:
            result.set("pcm", last_state.detach())
        return result


def _open_loop_errors(model, obs, action, embeddings, loc, next_obs, reward, usable, steps: int,
                      stride: int = 1, states=None, train_encoder: bool = True) -> list:
    """``[(squared error [*B, n_j], weight)]`` of the predictions ``j = 2..steps`` steps ahead,
    from the chunk's steps ``0, stride, 2 * stride, ...`` (the ``n_j`` of them that have ``j``
    steps left in the chunk), each fed the previous predicted state (normalised units, as the
    one-step target). A chain stops where a target is unusable (padding, an unknown next
    observation), since its next input would be unknown. With ``states`` (the encoder state at
    every step, ``[*B, T]``) the chains' embeddings come from the encoder reading the chain's
    predicted states from its start on (as constants, unless ``train_encoder``); otherwise they
    are ``embeddings``, the real history's."""
    time, length = obs.ndim - 2, obs.shape[obs.ndim - 2]

    def ahead(x, j):  # the real step j after each chain's start, for the chains that reach it
        return x.narrow(time, j, length - j)[(slice(None),) * time + (slice(None, None, stride),)]

    predicted, _ = model.denormalize_targets(ahead(obs, 0), ahead(loc, 0))  # one step ahead
    alive = ahead(usable, 0).to(obs.dtype)
    encoder = None if states is None else ahead(states, 1)  # has read the real (s_t, a_t) of its start
    if encoder is not None and not train_encoder:
        encoder = encoder.detach()
    out, last = [], min(steps, length) - 1
    for j in range(1, last + 1):  # the (j + 1)-step prediction from t reads predicted s_{t+j}
        chains = len(range(0, length - j, stride))
        predicted = predicted.narrow(time, 0, chains)
        alive = alive.narrow(time, 0, chains) * ahead(usable, j).to(obs.dtype)
        if encoder is not None:
            encoder = encoder.narrow(time, 0, chains)
            emb = encoder.get("embedding")
        else:
            emb = None if embeddings is None else ahead(embeddings, j)
        pred = model.predict(predicted, ahead(action, j), emb)
        target = model.normalize_targets(predicted, ahead(next_obs, j), ahead(reward, j))
        target = torch.where(alive.bool().unsqueeze(-1), target, torch.zeros_like(target))
        out.append(((pred.loc - target).pow(2).mean(-1), alive))
        if encoder is not None and j < last:  # the encoder reads predicted s_{t+j} and the data's a_{t+j}
            with torch.set_grad_enabled(train_encoder and torch.is_grad_enabled()):
                encoder = model.advance(encoder, predicted, ahead(action, j))
        predicted, _ = model.denormalize_targets(predicted, pred.loc)
    return out


def _member_totals(weight: torch.Tensor, ensemble_size: int) -> torch.Tensor:
    """Each member's total weight ``[K]`` (``weight`` ``[*steps]``, member first)."""
    if ensemble_size == 1:
        return weight.sum().reshape(1)
    return weight.sum(tuple(range(1, weight.ndim)))


def _member_means(values: torch.Tensor, weight: torch.Tensor, total: torch.Tensor) -> torch.Tensor:
    """Weighted means ``[K]`` of ``values`` over each member's steps, divided by ``total`` ``[K]``
    (the members' total weights, here or over the whole batch of every process)."""
    if total.shape == (1,):  # one model: every step is its
        return ((values * weight).sum() / total.clamp_min(1.0)).reshape(1)
    dims = tuple(range(1, values.ndim))
    return (values * weight).sum(dims) / total.clamp_min(1.0)


def total_loss(losses: TensorDictBase) -> torch.Tensor:
    """Sum of every ``loss_*`` entry.

    Examples:
        >>> total_loss(TensorDict({"loss_a": torch.tensor(1.0), "loss_b": torch.tensor(2.0),
        ...                        "dynamics_mse": torch.tensor(5.0)}, [])).item()
        3.0
    """
    return sum(v for key, v in losses.items() if isinstance(key, str) and key.startswith("loss_"))


__all__ = ["PCMLoss", "total_loss"]
