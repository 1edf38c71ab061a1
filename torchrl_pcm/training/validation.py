"""Validation measures from data alone: how well a model replays held-out episodes.

The one-step holdout error (teacher forcing) says little about an imagined rollout, where errors
compound. :func:`replay_errors` rolls each held-out episode's *own actions* from its *own start*
inside the model (open loop, through the same imagined step as OPE) and compares with what
really happened: the discounted return (what OPE estimates) and the observations along the way.
:func:`behaviour_value_errors` closes the loop: each held-out episode's own behaviour policy is
rolled out in the model as OPE rolls out a target, and its value is scored against the episode's
real return.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_pcm.evaluation.returns import discounted_return
from torchrl_pcm.keys import DEFAULT_GAMMA, MASK, MEMBER, VALID_NEXT

__all__ = ["behaviour_estimates", "behaviour_value_errors", "replay_errors"]


@torch.no_grad()
def replay_errors(model, episodes: TensorDictBase, gamma: float = DEFAULT_GAMMA,
                  member_sampling: str = "trajectory") -> dict[str, torch.Tensor]:
    """Replay held-out episodes' actions in every member; errors per member, float64 ``[K]``.

    Args:
        model: a PCM/PAM (any ensemble size); its train/eval mode is restored afterwards.
        episodes: padded episodes ``[E, T]`` as :meth:`TrajectoryDataset.episodes
            <torchrl_pcm.data.TrajectoryDataset.episodes>` returns them.
        gamma: discount of the compared returns.
        member_sampling: ensembles: how the members step (as in
            :class:`~torchrl_pcm.envs.PCMEnv`); ``"step"`` and ``"mean"`` replay each episode
            once, so their errors have one entry.

    Returns:
        ``"replay_return_error"``: mean over episodes of ``|imagined return - real return|`` divided by
        the range of the real returns (the normalisation of OPE's absolute error; the mean
        ``|real return|`` when all are equal); ``"replay_mse"``: the squared error of the
        normalised imagined observations against the real ones, averaged over real steps;
        ``"ensemble_return_error"`` (one entry): the same return error for the mean of the
        replays' returns per episode, i.e. the error an ensemble's value estimate makes.
        Rollouts run at most the episode's real length and end where OPE's would: at the
        task's termination rule (``model.env_id``; none if unknown), so a model whose imagined
        hopper falls too early is charged for the lost rewards; a finished row keeps its last
        state.

    Examples:
        >>> from torchrl_pcm.data import TrajectoryDataset, collect
        >>> from torchrl_pcm.policies import RandomPolicy
        >>> from torchrl_pcm.training import build_model
        >>> data = TrajectoryDataset(collect("Hopper-v5", {"r": RandomPolicy(3, -1.0, 1.0, seed=0)},
        ...                                  num_episodes=3, max_steps=20, progress=False))
        >>> model = build_model(data, hidden_size=16, encoder_hidden_size=8, embedding_size=4,
        ...                     decoder_hidden_size=16, ensemble_size=2)
        >>> errors = replay_errors(model, data.episodes())
        >>> errors["replay_return_error"].shape, bool((errors["replay_mse"] > 0).all())
        (torch.Size([2]), True)
    """
    from torchrl_pcm.envs.pcm_env import PCMEnv

    was_training = model.training
    E, T = episodes.shape
    dev = model.action_low.device
    episodes = episodes.to(dev)
    mask = episodes.get(MASK)
    # OPE's termination; puts the model in eval mode
    env = PCMEnv(model, max_steps=None, member_sampling=member_sampling)
    K = model.ensemble_size if env.step_module.tracks_member else 1
    try:
        start = TensorDict({"observation": episodes.get("observation")[:, 0].repeat(K, 1)}, [K * E], device=dev)
        if env.step_module.tracks_member:
            start.set(MEMBER, torch.arange(K, device=dev).repeat_interleave(E).unsqueeze(-1))
        traj = env.lean_rollout(actions=episodes.get("action").repeat(K, 1, 1),
                                tensordict=env.reset(start, set_state=True), break_when_all_done=False)
    finally:
        model.train(was_training)
    steps = mask.repeat(K, 1)
    real_return = discounted_return(episodes.get(("next", "reward")).squeeze(-1) * mask, gamma)[0]
    imagined = discounted_return(traj.get(("next", "reward")).squeeze(-1).double() * steps, gamma,
                                 traj.get(("next", "done")).squeeze(-1))[0]
    scale = float(real_return.max() - real_return.min()) or float(real_return.abs().mean()) or 1.0
    return_error = ((imagined.reshape(K, E) - real_return).abs() / scale).mean(-1)
    ensemble_error = ((imagined.reshape(K, E).mean(0) - real_return).abs() / scale).mean(-1, keepdim=True)
    valid = (steps & episodes.get(VALID_NEXT).repeat(K, 1)).double()
    sq = (model.normalize_obs(traj.get(("next", "observation")))
          - model.normalize_obs(episodes.get(("next", "observation")).repeat(K, 1, 1))).pow(2).mean(-1)
    replay_mse = (sq.double() * valid).reshape(K, -1).sum(-1) / valid.reshape(K, -1).sum(-1).clamp_min(1.0)
    return {"replay_return_error": return_error.double().cpu(), "replay_mse": replay_mse.cpu(),
            "ensemble_return_error": ensemble_error.double().cpu()}


def behaviour_value_errors(model, episodes: TensorDictBase, policies, gamma: float = DEFAULT_GAMMA,
                           num_rollouts: int = 5, seed: int = 0, exploration_type=None) -> torch.Tensor:
    """OPE's normalised absolute error on held-out episodes' own behaviour policies, per member.

    Each policy is evaluated in the model with :func:`~torchrl_pcm.evaluation.evaluate`, the
    targets' own path (``num_rollouts`` rollouts from the episodes' starts, as long as the
    longest episode), and scored against its episode's real discounted return, normalised by
    the range of those returns (:func:`~torchrl_pcm.metrics.absolute_error`). Unlike
    :func:`replay_errors`, the actions react to the imagined states, as a target's do.

    Args:
        model: a PCM/PAM (any ensemble size).
        episodes: padded episodes ``[E, T]``, ``E >= 2`` with returns not all equal.
        policies: ``E`` TensorDict policies, ``policies[i]`` the one that collected episode ``i``.
        gamma, num_rollouts, seed: as in ``evaluate``.
        exploration_type: how the policies act, e.g. ``ExplorationType.RANDOM`` for stochastic
            behaviour policies that sampled their actions (``None``: the caller's setting).

    Returns:
        float64 ``[K]``: each member's error (an ensemble's members each roll out on their own).

    Examples:
        >>> from torchrl_pcm.data import TrajectoryDataset, collect
        >>> from torchrl_pcm.policies import RandomPolicy
        >>> from torchrl_pcm.training import build_model
        >>> policies = [RandomPolicy(3, -1.0, 1.0, seed=s) for s in range(3)]
        >>> data = TrajectoryDataset(collect("Hopper-v5", {f"r{s}": p for s, p in enumerate(policies)},
        ...                                  num_episodes=1, max_steps=20, progress=False))
        >>> model = build_model(data, hidden_size=16, encoder_hidden_size=8, embedding_size=4, decoder_hidden_size=16)
        >>> behaviour_value_errors(model, data.episodes(), policies).shape
        torch.Size([1])
    """
    from torchrl_pcm.metrics import absolute_error

    real, est = behaviour_estimates(model, episodes, policies, gamma, num_rollouts, seed, exploration_type)
    values = torch.tensor([e.member_values or [e.value] for e in est], dtype=torch.float64)  # [E, K]
    return torch.tensor([absolute_error(real.tolist(), values[:, k].tolist()) for k in range(values.shape[1])],
                        dtype=torch.float64)


def behaviour_estimates(model, episodes: TensorDictBase, policies, gamma: float = DEFAULT_GAMMA,
                        num_rollouts: int = 5, seed: int = 0, exploration_type=None):
    """Each held-out episode's real discounted return (float64 ``[E]``) and its own behaviour
    policy's :class:`~torchrl_pcm.evaluation.ValueEstimate` in the model (a list of ``E``; with its
    model-error interval for an ensemble): the pairs :func:`behaviour_value_errors` scores, and
    what an interval's coverage of unseen behaviour policies is read from. Arguments as there."""
    from torchrl_pcm.evaluation import evaluate

    E = episodes.shape[0]
    if len(policies) != E:
        raise ValueError(f"behaviour estimates need one policy per episode: {E} episodes, {len(policies)} policies")
    mask = episodes.get(MASK)
    real = discounted_return(episodes.get(("next", "reward")).squeeze(-1).double() * mask, gamma)[0]
    est = evaluate(model, {f"episode_{i}": p for i, p in enumerate(policies)}, num_rollouts=num_rollouts,
                   max_steps=int(mask.sum(-1).max()), gamma=gamma, seed=seed,
                   initial_observations=episodes.get("observation")[:, 0], exploration_type=exploration_type,
                   progress=False)
    return real, list(est.values())
