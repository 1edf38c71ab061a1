"""Model-based off-policy evaluation: the value of policies from imagined PCM/PAM rollouts.

:func:`evaluate` is the paper's Algorithm 2 made batched: every rollout of every policy runs in
one :meth:`PCMEnv.lean_rollout <torchrl_pcm.envs.PCMEnv.lean_rollout>` (one model call per
step for all rows), the encoder consuming each row's own imagined ``(s, a)`` history.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import set_exploration_type

from torchrl_pcm.envs.pcm_env import PCMEnv
from torchrl_pcm.envs.starts import as_initial_observations
from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.evaluation.returns import discounted_return
from torchrl_pcm.evaluation.support import StateSupport
from torchrl_pcm.keys import DEFAULT_GAMMA, MEMBER, NONFINITE, OPE_MEMBER_SAMPLING
from torchrl_pcm.policies.perturbations import reset_policy_rng
from torchrl_pcm.world_model import PolicyConditionedWorldModel

__all__ = ["evaluate", "rollout_returns", "starting_observations"]


def rollout_returns(trajectory: TensorDictBase, gamma: float):
    """Per-rollout returns of a trajectory ``[*B, T]``, rewards after the first done masked.

    Works on both :meth:`PCMEnv.lean_rollout` output and ``env.rollout(...)`` output (where
    TorchRL may have auto-reset finished rows: everything after a row's first done is ignored).

    Args:
        trajectory: TensorDict with ``("next", "reward")`` ``[*B, T, 1]``, ``("next", "done")`` and
            optionally ``("next", "pcm", "nonfinite")``.
        gamma: discount.

    Returns:
        ``(discounted [*B], undiscounted [*B], lengths [*B] int64, nonfinite [*B] bool)`` in
        float64; ``lengths`` counts steps up to and including the first done.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"next": {"reward": torch.ones(1, 4, 1),
        ...     "done": torch.tensor([[[False], [True], [False], [False]]])}}, [1, 4])
        >>> [x.tolist() for x in rollout_returns(td, 0.5)]
        [[1.5], [2.0], [2], [False]]
    """
    done = trajectory.get(("next", "done")).squeeze(-1)
    disc, undisc, lengths = discounted_return(trajectory.get(("next", "reward")).squeeze(-1), gamma, done)
    nonfinite = trajectory.get(("next", *NONFINITE), None)
    if nonfinite is None:
        bad = torch.zeros(done.shape[:-1], dtype=torch.bool, device=done.device)
    else:  # a non-finite prediction up to and including the first done
        before = (torch.cumsum(done.long(), -1) - done.long()) == 0
        bad = (nonfinite.squeeze(-1) & before).any(-1)
    return disc, undisc, lengths, bad


def starting_observations(pool: torch.Tensor, num: int, seed: int = 0) -> torch.Tensor:
    """``num`` starts from ``pool`` ``[E, obs_dim]``, spread as evenly as possible (seeded).

    Each pass over the pool is a random permutation, so with ``num == E`` every start is used
    exactly once and with ``num < E`` no start repeats.

    Examples:
        >>> pool = torch.arange(6.0).reshape(3, 2)
        >>> sorted(starting_observations(pool, 3)[:, 0].tolist())
        [0.0, 2.0, 4.0]
    """
    g = torch.Generator().manual_seed(int(seed))
    e = pool.shape[0]
    reps = -(-num // e)
    idx = torch.cat([torch.randperm(e, generator=g) for _ in range(reps)])[:num]
    return pool[idx.to(pool.device)]


def check_policy_output(name: str, policy, env: PCMEnv, observation: torch.Tensor) -> None:
    """Call ``policy`` once on a fresh start and check its action: present, right shape, finite.

    A policy that emits NaN would otherwise end every imagined rollout at its first step with
    reward 0 (the non-finite guard), a value that can outrank real policies.
    """
    td = env.step_module.reset_state(observation.to(env.device))
    try:
        action = policy(td).get("action", None)
    except Exception as err:
        raise ValueError(f"policy {name!r} failed on a start observation: {err}") from err
    act_dim = env.model.act_dim
    if action is None:
        raise ValueError(f"policy {name!r} wrote no 'action' (it must write 'action' [*B, {act_dim}])")
    if action.shape[-1:] != (act_dim,):
        raise ValueError(
            f"policy {name!r} wrote actions of shape {list(action.shape)}; the model's actions "
            f"have {act_dim} dimensions"
        )
    if not bool(torch.isfinite(action).all()):
        raise ValueError(f"policy {name!r} wrote non-finite actions (NaN/inf) on a start observation")


def _chunks(names: list[str], rows_per_policy: int, max_batch_size: int, batch_policies: bool):
    if not batch_policies:
        return [[n] for n in names]
    per = max(1, max_batch_size // max(rows_per_policy, 1))
    return [names[i:i + per] for i in range(0, len(names), per)]


def evaluate(
    model_or_env: PolicyConditionedWorldModel | PCMEnv,
    policies: Mapping,
    num_rollouts: int = 10,
    max_steps: int = 1000,
    gamma: float = DEFAULT_GAMMA,
    seed: int = 0,
    initial_observations=None,
    progress: bool = True,
    *,
    env_id: str | None = None,
    termination="auto",
    sample: bool = False,
    exploration_type=None,
    batch_policies: bool = True,
    max_batch_size: int = 16384,
    compact: bool | None = None,
    confidence: float = 0.95,
    member_sampling: str = OPE_MEMBER_SAMPLING,
    member_intervals: bool = True,
    horizon: int | None = None,
    support: StateSupport | None = None,
) -> dict[str, ValueEstimate]:
    """Estimate each policy's value by imagined rollouts in a world model.

    Every policy is rolled out ``num_rollouts`` times for up to ``max_steps`` steps from the same
    seeded starting observations (common random numbers, which sharpens comparisons). The value
    is the mean discounted return ``sum_t gamma^t r_t`` over rollouts, counting rewards up to and
    including each rollout's first done. Rollouts of several policies share one batched model
    call per step (``batch_policies``), with at most ``max_batch_size`` rows per batch.

    With an ensemble of ``K`` members each step takes the members' mean prediction (the default
    ``member_sampling="mean"``), and every member also rolls out ``num_rollouts`` times on its
    own from the same starts (``K * num_rollouts`` rows per policy, in batched calls). The
    estimate then carries each member's value and an interval from their spread: how far
    another independently trained model could land, which a single model's rollout interval
    cannot say.

    Args:
        model_or_env: a world model (a :class:`~torchrl_pcm.envs.PCMEnv` is built with
            ``max_steps``) or a ready ``PCMEnv`` (its termination, sampling and
            ``max_steps`` apply).
        policies: name -> TensorDict policy module (reads ``"observation"``, writes ``"action"``).
        num_rollouts: rollouts per policy.
        max_steps: maximum steps per rollout (the paper's horizon, 1000).
        gamma: discount.
        seed: seeds the starts, the model's sampling noise and (inside a forked RNG, leaving the
            global state untouched) stochastic policies. Both noise streams restart from
            ``seed`` at each batched rollout, so an estimate does not depend on the batches
            run before its own; with mean predictions (the default) and policies that draw
            from their own seeded generators (every spec perturbation), it does not depend on
            the other policies in the call either, up to float rounding (the CPU's matrix
            kernels round a row slightly differently at different batch sizes).
        initial_observations: pool of starts (tensor ``[E, obs_dim]`` or a TrajectoryDataset);
            default: the env's ``initial_observations``. Starts are drawn by
            :func:`starting_observations`.
        progress: show a tqdm bar over imagined steps.
        env_id, termination, sample: passed to ``PCMEnv`` when a model is given.
        exploration_type: e.g. ``ExplorationType.DETERMINISTIC``; ``None`` keeps the caller's.
        batch_policies: run several policies in one batched rollout.
        max_batch_size: maximum rows per batched rollout.
        compact: step only the rollouts still running (see :meth:`PCMEnv.lean_rollout
            <torchrl_pcm.envs.PCMEnv.lean_rollout>`; default: on unless predictions are sampled).
        confidence: level of the rollout, epistemic and total intervals.
        member_sampling: ensembles, passed to ``PCMEnv`` when a model is given: ``"step"``
            draws a random member each step, ``"mean"`` steps with the members' mean
            prediction; their rollouts mix the members. Both usually estimate better
            than ``"trajectory"``, whose value is the mean of the members' own rollouts (see
            docs/howto/ope.md).
        member_intervals: ensembles stepped with ``"step"`` or ``"mean"``: also roll every
            member out on its own, as ``"trajectory"`` does (twice the OPE work), for the
            member values and the model-error interval
            (:meth:`ValueEstimate.with_member_spread`); the estimate stays the chosen way's.
            ``False`` skips that rollout (no member values). Not for a ``TransformedEnv``.
        horizon: deprecated name of ``max_steps``.
        support: a :class:`~torchrl_pcm.evaluation.support.StateSupport` of the training data:
            each estimate's ``support_distance`` is then the median distance of the policy's
            imagined states (up to each rollout's first done) to the nearest data state.

    Returns:
        ``{name: ValueEstimate}`` in the order of ``policies`` (value, stderr, bootstrap CI,
        per-rollout returns and lengths, number of rollouts stopped by a non-finite prediction;
        for ensembles also ``member_values``, ``disagreement`` and the epistemic and total
        intervals).

    Examples:
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
        >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=3, act_dim=1, hidden_size=16,
        ...     encoder_hidden_size=8, embedding_size=4, decoder_hidden_size=16))
        >>> policy = TensorDictModule(torch.nn.Linear(3, 1), ["observation"], ["action"])
        >>> est = evaluate(model, {"linear": policy}, num_rollouts=4, max_steps=20,
        ...                initial_observations=torch.zeros(5, 3), progress=False)
        >>> est["linear"].lengths, est["linear"].ci_low <= est["linear"].value <= est["linear"].ci_high
        ([20, 20, 20, 20], True)
    """
    from tqdm.auto import tqdm

    if not isinstance(policies, Mapping) or not policies:
        raise TypeError(
            f"policies must be a non-empty mapping name -> policy module, got {type(policies).__name__}"
        )
    if horizon is not None:
        warnings.warn("evaluate(horizon=...) is deprecated; use max_steps=...", DeprecationWarning,
                      stacklevel=2)
        max_steps = horizon
    if int(num_rollouts) < 1 or int(max_steps) < 1:
        raise ValueError(f"num_rollouts and max_steps must be >= 1, got {num_rollouts}, {max_steps}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    num_rollouts, max_steps = int(num_rollouts), int(max_steps)
    transformed = isinstance(model_or_env, TransformedEnv)
    base = model_or_env.base_env if transformed else model_or_env
    if isinstance(base, PCMEnv):
        env = model_or_env
        if base.batch_size != torch.Size([]):
            raise ValueError(
                f"evaluate needs a PCMEnv with batch_size=() (the rollouts set the batch), got "
                f"batch_size={list(base.batch_size)}"
            )
        env.set_seed(seed)
    elif isinstance(model_or_env, PolicyConditionedWorldModel):
        env = base = PCMEnv(model_or_env, initial_observations, env_id=env_id,
                            termination=termination, max_steps=max_steps, sample=sample, seed=seed,
                            member_sampling=member_sampling)
    else:
        raise TypeError(
            "model_or_env must be a PolicyConditionedWorldModel, a PCMEnv or a TransformedEnv "
            f"over a PCMEnv, got {type(model_or_env).__name__}"
        )
    pool, _ = as_initial_observations(initial_observations, base.model.obs_dim)
    pool = base.initial_observations if pool is None else pool.to(base.device)
    if pool is None:
        raise ValueError(
            "no starting observations: pass initial_observations= (tensor [E, obs_dim] or a "
            "TrajectoryDataset) to evaluate, or a PCMEnv built with initial_observations"
        )
    K = base.model.ensemble_size if base.step_module.tracks_member else 1
    # every member rolls out from the same starts (member-major rows), so members differ only by model
    starts = starting_observations(pool, num_rollouts, seed).repeat(K, 1)
    members = torch.arange(K, device=base.device).repeat_interleave(num_rollouts)
    rows = K * num_rollouts
    names = [str(k) for k in policies]
    # a TransformedEnv runs TorchRL's own rollout (its transforms apply), one policy at a time
    chunks = _chunks(names, rows, max_batch_size, batch_policies and not transformed)
    returns: dict[str, tuple] = {}
    distances: dict[str, float] = {}
    bar = tqdm(total=len(chunks) * max_steps, disable=not progress, desc="evaluate", unit="step")
    explore = (set_exploration_type(exploration_type) if exploration_type is not None
               else contextlib.nullcontext())
    try:
        devices = [base.device] if base.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices), explore, torch.no_grad():
            for name in names:
                check_policy_output(name, policies[name], base, starts)
                # seeded perturbations start from their own seed: an estimate never depends on
                # what ran before it
                reset_policy_rng(policies[name])
            for chunk in chunks:
                # every batched rollout restarts the model's noise and torch's global RNG from
                # seed: an estimate depends on its own batch only, not on the batches before it,
                # so a shard of whole batches run elsewhere (torchrl_pcm.distributed) gives the
                # same values
                torch.manual_seed(seed)
                base._seed_generators(seed)
                given = TensorDict({"observation": starts.repeat(len(chunk), 1)}, [len(chunk) * rows],
                                   device=base.device)
                if K > 1:
                    given.set(MEMBER, members.repeat(len(chunk)).unsqueeze(-1))
                start = env.reset(given, set_state=True)
                done_steps = [0]

                def tick(t, _d=done_steps):
                    _d[0] = t + 1
                    bar.update(1)

                if transformed:
                    traj = env.rollout(max_steps, policies[chunk[0]], tensordict=start,
                                       auto_reset=False, break_when_any_done=False)
                    bar.update(max_steps)
                else:
                    traj = env.lean_rollout([policies[n] for n in chunk] if len(chunk) > 1
                                            else policies[chunk[0]], max_steps, start,
                                            compact=compact, callback=tick)
                bar.update(max_steps - done_steps[0])
                disc, undisc, lengths, bad = rollout_returns(traj, gamma)
                for i, name in enumerate(chunk):
                    s = slice(i * rows, (i + 1) * rows)
                    returns[name] = (disc[s], undisc[s], lengths[s], bad[s])
                    if support is not None:
                        steps = torch.arange(traj.shape[-1], device=lengths.device)
                        states = traj.get(("next", "observation"))[s][steps < lengths[s, None]]
                        distances[name] = support.median_distance(states, seed=seed)
    finally:
        bar.close()
    out = {}
    for name in names:
        disc, undisc, lengths, bad = returns[name]
        out[name] = ValueEstimate.from_returns(
            name, disc.cpu().tolist(), undisc.cpu().tolist(), lengths.cpu().tolist(), gamma,
            num_nonfinite=int(bad.sum()), seed=seed, confidence=confidence,
            members=members.cpu().tolist() if K > 1 else None, support_distance=distances.get(name),
        )
    if member_intervals and base.step_module.every_member and not transformed:
        # rollouts that mix the members cannot say how far the members disagree: each member
        # rolls out on its own too, from the same starts
        each = evaluate(base.with_member_sampling("trajectory"), policies, num_rollouts, max_steps, gamma, seed,
                        initial_observations, progress, exploration_type=exploration_type,
                        batch_policies=batch_policies, max_batch_size=max_batch_size, compact=compact,
                        confidence=confidence)
        out = {name: out[name].with_member_spread(each[name]) for name in names}
    return out
