"""Record a TorchRL SAC training run as a dataset, like D4RL's medium-replay sets.

D4RL's ``*-medium-replay`` datasets are the replay buffer of a Soft Actor-Critic run stopped
when its policy reached medium quality: many policies of rising quality, the first ones random.
:func:`collect_sac_run` makes such a buffer with TorchRL's own parts: a
:class:`~torchrl.collectors.Collector` over the task's TorchRL env (:func:`~torchrl_pcm.envs.make_env`), :class:`~torchrl.objectives.SACLoss`
with two Q-networks and a learned temperature, :class:`~torchrl.objectives.SoftUpdate` and a
:class:`~torchrl.data.ReplayBuffer` big enough to hold the whole run, which is the data.

Unlike ARS's data (:func:`~torchrl_pcm.data.replay_run.collect_training_run`) the policy
changes after every collector batch, which need not line up with episodes (it does when
``frames_per_batch == max_steps`` and the env never terminates). Each episode is given a
``policy_id`` of its own, the policy that acted in it being the run's policy over those steps;
``DatasetInfo.extra["start_step"]`` says when in the run each episode began.

``snapshot_dir`` keeps the behaviour policies: the actor of every collector batch.

An ARS run of linear policies levels off well below what the zoo's HalfCheetah policies reach,
so its data never visits their states; a SAC run of a few hundred thousand steps does.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from tqdm.auto import tqdm

from torchrl_pcm.data.info import DatasetInfo
from torchrl_pcm.envs.factory import make_env

__all__ = ["SAC_DEFAULTS", "collect_sac_run", "sac_actor"]

#: The run's settings when not given (Haarnoja et al. 2018's, but 128-unit networks: on this
#: project's 2-core CPU one SACLoss update with 256-unit networks costs about 15-18 ms, with
#: 128-unit ones about 11 ms, mostly TorchRL's own overhead).
SAC_DEFAULTS = {"steps": 100_000, "random_steps": 5_000, "hidden": 128, "batch_size": 256, "lr": 3e-4,
                "gamma": 0.99, "tau": 0.005, "frames_per_batch": 1_000}


def collect_sac_run(
    env_id: str,
    steps: int = SAC_DEFAULTS["steps"],
    seed: int = 0,
    max_steps: int = 1000,
    random_steps: int = SAC_DEFAULTS["random_steps"],
    hidden: int = SAC_DEFAULTS["hidden"],
    batch_size: int = SAC_DEFAULTS["batch_size"],
    lr: float = SAC_DEFAULTS["lr"],
    gamma: float = SAC_DEFAULTS["gamma"],
    tau: float = SAC_DEFAULTS["tau"],
    frames_per_batch: int = SAC_DEFAULTS["frames_per_batch"],
    progress: bool = True,
    snapshot_dir: str | os.PathLike | None = None,
) -> TensorDict:
    """Train SAC for ``steps`` env steps and return every transition it collected, in order.

    The first ``random_steps`` actions are uniform; from then on, after each collector batch of
    ``frames_per_batch`` steps, SAC makes as many updates (one per collected step) on batches of
    ``batch_size`` drawn from everything so far. The result has the layout of
    :func:`~torchrl_pcm.data.collect`, so :class:`~torchrl_pcm.data.TrajectoryDataset` accepts
    it; the episode the run stops in is marked truncated. Same arguments and torch thread count,
    same data (torch's global random state is left as it was).

    Args:
        env_id: gymnasium id with flat observations and a bounded action box, e.g.
            ``"HalfCheetah-v5"``.
        steps: env steps of the run (the dataset's transitions).
        seed: seed of the run (networks, exploration, batches, env resets).
        max_steps: step limit per episode (then ``truncated = done = True``).
        random_steps: leading steps with uniform random actions, before any update.
        hidden: width of the actor's and each Q-network's two hidden layers.
        batch_size, lr, gamma, tau: SAC's batch, Adam learning rate, discount and target-network
            averaging rate.
        frames_per_batch: env steps per collector batch (the policy is updated between batches).
        progress: show a tqdm bar (env steps, and the mean reward per step of the last batch).
        snapshot_dir: if given, the ``state_dict`` of the actor that collected each collector
            batch ``k`` is saved there as ``batch_{k:04d}.pt`` (load it into
            :func:`sac_actor` ``(env_id, hidden)``): the behaviour policies, to evaluate or
            validate with. With ``frames_per_batch == max_steps`` and no terminations, batch
            ``k`` is episode ``k``; otherwise ``extra["start_step"]`` maps episodes to batches.

    Returns:
        TensorDict ``[steps]`` with ``observation``, ``action``, ``("next", "observation")``,
        ``("next", "reward")``, ``("next", "terminated"|"truncated"|"done")``, ``episode`` and
        ``policy_id`` (equal), and a :class:`DatasetInfo` (``source="training_run"``; ``extra``
        holds the algorithm, its settings and each episode's ``start_step`` and ``return``).

    Examples:
        >>> td = collect_sac_run("Pendulum-v1", steps=60, random_steps=20, hidden=8, batch_size=8,
        ...                      frames_per_batch=20, max_steps=25, progress=False)
        >>> td.batch_size, DatasetInfo.from_tensordict(td).policy_names
        (torch.Size([60]), ['sac_0000', 'sac_0001', 'sac_0002'])
    """
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.envs import StepCounter
    from torchrl.modules import MLP, ValueOperator
    from torchrl.objectives import SACLoss, SoftUpdate

    for name, value in (("steps", steps), ("max_steps", max_steps), ("hidden", hidden),
                        ("batch_size", batch_size), ("frames_per_batch", frames_per_batch)):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if not 0 <= random_steps < steps:
        raise ValueError(f"random_steps must be in [0, steps={steps}), got {random_steps}")
    if steps % frames_per_batch or random_steps % frames_per_batch:  # the collector would round them up
        raise ValueError(f"steps ({steps}) and random_steps ({random_steps}) must be multiples of "
                         f"frames_per_batch ({frames_per_batch})")
    settings = dict(random_steps=random_steps, hidden=hidden, batch_size=batch_size, lr=lr, gamma=gamma, tau=tau,
                    frames_per_batch=frames_per_batch)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        env = make_env(env_id, seed=seed)
        env.append_transform(StepCounter(max_steps))
        spec = env.action_spec
        if len(spec.shape) != 1 or len(env.observation_spec["observation"].shape) != 1:
            raise ValueError(f"{env_id}: SAC here needs flat observation and action vectors, got "
                             f"{env.observation_spec['observation'].shape} and {spec.shape}")
        obs_dim, act_dim = env.observation_spec["observation"].shape[-1], spec.shape[-1]
        actor = _actor(obs_dim, spec, hidden)
        qvalue = ValueOperator(MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=[hidden] * 2,
                                   activation_class=nn.ReLU), in_keys=["observation", "action"])
        loss = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2")
        loss.make_value_estimator(gamma=gamma)
        target_update = SoftUpdate(loss, tau=tau)
        optimiser = torch.optim.Adam(loss.parameters(), lr=lr)
        buffer = ReplayBuffer(storage=LazyTensorStorage(steps), batch_size=batch_size)
        collector = Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=steps,
                              init_random_frames=random_steps, auto_register_policy_transforms=False)
        pbar = tqdm(total=steps, desc=f"SAC {env_id}", unit="step", disable=not progress)
        if snapshot_dir is not None:
            snapshot_dir = Path(snapshot_dir)
            snapshot_dir.mkdir(parents=True, exist_ok=True)
        try:
            for k, batch in enumerate(collector):
                if snapshot_dir is not None:  # the actor that collected this batch, before it learns from it
                    torch.save(actor.state_dict(), snapshot_dir / f"batch_{k:04d}.pt")
                batch = batch.reshape(-1)
                buffer.extend(batch)
                if len(buffer) >= random_steps:
                    for _ in range(batch.numel()):
                        losses = loss(buffer.sample())
                        optimiser.zero_grad()
                        (losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]).backward()
                        optimiser.step()
                        target_update.step()
                pbar.update(batch.numel())
                pbar.set_postfix(reward_per_step=f"{float(batch['next', 'reward'].mean()):.2f}")
        finally:
            pbar.close()
            collector.shutdown()
    return _as_dataset_layout(buffer[:], env_id, seed, max_steps, dict(steps=steps, **settings))


def _actor(obs_dim: int, spec, hidden: int):
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

    return ProbabilisticActor(
        TensorDictModule(nn.Sequential(MLP(in_features=obs_dim, out_features=2 * spec.shape[-1],
                                           num_cells=[hidden] * 2, activation_class=nn.ReLU), NormalParamExtractor()),
                         in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high})


def sac_actor(env_id: str, hidden: int = SAC_DEFAULTS["hidden"]):
    """The actor :func:`collect_sac_run` trains (a tanh-Gaussian :class:`~torchrl.modules.ProbabilisticActor`),
    untrained: load a ``snapshot_dir`` file into it. It samples actions under
    ``set_exploration_type(ExplorationType.RANDOM)``, as it did while collecting.

    Examples:
        >>> actor = sac_actor("Pendulum-v1", hidden=8)
        >>> actor(TensorDict({"observation": torch.zeros(3)})).get("action").shape
        torch.Size([1])
    """
    env = make_env(env_id)
    try:
        return _actor(env.observation_spec["observation"].shape[-1], env.action_spec, hidden)
    finally:
        env.close()


def _as_dataset_layout(run: TensorDict, env_id: str, seed: int, max_steps: int, settings: dict) -> TensorDict:
    """The collector's transitions in :func:`~torchrl_pcm.data.collect`'s layout, one policy per episode."""
    traj = run.get(("collector", "traj_ids")).long()
    new = torch.ones_like(traj, dtype=torch.bool)
    new[1:] = traj[1:] != traj[:-1]
    episode = torch.cumsum(new.long(), 0) - 1
    term, trunc = run.get(("next", "terminated")).clone(), run.get(("next", "truncated")).clone()
    trunc[-1] |= ~term[-1]  # the run stops mid-episode: that episode ends here, truncated
    reward = run.get(("next", "reward"))
    starts = new.nonzero().flatten()
    returns = torch.zeros(int(episode[-1]) + 1).index_add_(0, episode, reward.squeeze(-1))
    td = TensorDict(
        {
            "observation": run.get("observation"),
            "action": run.get("action"),
            "next": {"observation": run.get(("next", "observation")), "reward": reward,
                     "terminated": term, "truncated": trunc, "done": term | trunc},
            "episode": episode,
            "policy_id": episode.clone(),
        },
        batch_size=run.batch_size,
    )
    width = max(4, len(str(len(starts) - 1)))
    DatasetInfo(
        env_id=env_id,
        policy_names=[f"sac_{k:0{width}d}" for k in range(len(starts))],
        episodes_per_policy=1,
        max_steps=int(max_steps),
        seed=int(seed),
        source="training_run",
        extra={"algorithm": "SAC", "settings": settings, "start_step": starts.tolist(), "return": returns.tolist()},
    ).attach(td)
    return td
