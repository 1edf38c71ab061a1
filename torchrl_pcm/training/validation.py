"""Validation measures from data alone: how well a model replays held-out episodes.

The one-step holdout error (teacher forcing) says little about an imagined rollout, where errors
compound. :func:`replay_errors` rolls each held-out episode's *own actions* from its *own start*
inside the model (open loop, through the same imagined step as OPE) and compares with what
really happened: the discounted return (what OPE estimates) and the observations along the way.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_pcm.evaluation.returns import discounted_return
from torchrl_pcm.keys import DEFAULT_GAMMA, MASK, MEMBER, VALID_NEXT

__all__ = ["replay_errors"]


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
