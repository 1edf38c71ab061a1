"""The d3rlpy side of FQE: our datasets and TorchRL policies in the shapes d3rlpy expects.

- :func:`to_d3rlpy_dataset`: a :class:`~torchrl_pcm.data.TrajectoryDataset` as a d3rlpy
  ``ReplayBuffer`` (terminated episodes absorb; truncated ones keep their real last next
  observation and bootstrap from it).
- :class:`TransitionSampler`: uniform transition mini-batches, vectorised.
- :class:`PolicyAlgo`: a TorchRL policy module as the "algo" d3rlpy's FQE asks for next
  actions (un-scaling observations first when the Q network scales them).

d3rlpy is imported inside the functions: importing this module works without it.
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch
from tensordict import TensorDict

__all__ = ["PolicyAlgo", "TransitionSampler", "require_d3rlpy", "to_d3rlpy_dataset"]

_MISSING = (
    "FQE needs d3rlpy, an optional dependency: install the extra with "
    "`pip install \"torchrl-pcm[fqe]\"` (or `pip install d3rlpy`)"
)


def require_d3rlpy():
    """Import and return d3rlpy, or raise an ImportError naming the ``fqe`` extra.

    Examples:
        >>> d3rlpy = require_d3rlpy()  # doctest: +SKIP
    """
    try:
        import d3rlpy
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(_MISSING) from err
    return d3rlpy


def _policy_actions(policy, observations: torch.Tensor) -> torch.Tensor:
    """Call a TorchRL policy module on a batch of raw observations ``[B, obs_dim]``."""
    td = TensorDict({"observation": observations.to(torch.float32)}, batch_size=observations.shape[:1])
    with torch.no_grad():
        out = policy(td)
    action = out.get("action", None) if out is not None else None
    if action is None:
        action = td.get("action", None)
    if action is None:
        raise KeyError(f"policy {type(policy).__name__} did not write an 'action' entry")
    return action.to(torch.float32)


class _PolicyImpl:
    """What d3rlpy's FQE implementation calls on ``algo.impl``: next actions for a batch."""

    def __init__(self, policy, observation_scaler=None, exploration_type=None):
        self.policy = policy
        self.observation_scaler = observation_scaler
        self.exploration_type = exploration_type
        self.num_calls = 0

    def _context(self):
        if self.exploration_type is None:
            return contextlib.nullcontext()
        from torchrl.envs.utils import set_exploration_type

        return set_exploration_type(self.exploration_type)

    def predict_best_action(self, x: torch.Tensor) -> torch.Tensor:
        """Actions of the target policy at observations ``x`` as FQE's Q network sees them."""
        raw = x
        if self.observation_scaler is not None:
            raw = self.observation_scaler.reverse_transform(x)
        self.num_calls += 1
        with self._context():
            return _policy_actions(self.policy, raw.detach().cpu()).to(x.device)

    # d3rlpy calls this name for stochastic sampling; a TorchRL policy samples when called.
    sample_action = predict_best_action


class PolicyAlgo:
    """A TorchRL policy module dressed as the d3rlpy "algo" that :class:`d3rlpy.ope.FQE` evaluates.

    FQE only needs ``algo.impl.predict_best_action(obs)`` for next actions during training and
    ``algo.predict(obs)`` for numpy use. Both call the TorchRL policy on raw observations.

    Args:
        policy: TensorDict module reading ``"observation"`` and writing ``"action"``.
        observation_scaler: the d3rlpy scaler of the FQE's Q network, if any; the observations
            d3rlpy passes to ``impl`` are then scaled and are un-scaled before the policy sees them.
        exploration_type: optional ``torchrl.envs.utils.ExplorationType`` set around policy calls
            (e.g. ``RANDOM`` to sample a ``ProbabilisticActor``).

    Examples:
        >>> from tensordict.nn import TensorDictModule
        >>> pi = TensorDictModule(torch.nn.Linear(3, 1), in_keys=["observation"], out_keys=["action"])
        >>> PolicyAlgo(pi).predict(np.zeros((2, 3), dtype=np.float32)).shape
        (2, 1)
    """

    def __init__(self, policy, observation_scaler=None, exploration_type=None):
        self.policy = policy
        self.impl = _PolicyImpl(policy, observation_scaler, exploration_type)

    def predict(self, x) -> np.ndarray:
        """Actions for raw observations ``x`` (numpy ``[B, obs_dim]``), as numpy."""
        with self.impl._context():
            return _policy_actions(self.policy, torch.as_tensor(np.asarray(x))).numpy()

    sample_action = predict


def to_d3rlpy_dataset(dataset, reward_scale: float = 1.0):
    """A d3rlpy ``ReplayBuffer`` with the same transitions as ``dataset``.

    d3rlpy stores only observations per episode and takes the next observation from the next
    row. So a *terminated* episode is stored as is (``terminated=True``: its last transition has
    no bootstrap), and a *truncated* one (time limit) gets its real final next observation
    appended as an extra row (with a dummy action and reward that no transition uses), so that
    every real transition, the last one included, bootstraps from its real next observation.

    Args:
        dataset: a :class:`~torchrl_pcm.data.TrajectoryDataset`.
        reward_scale: rewards are divided by this.

    Returns:
        ``d3rlpy.dataset.ReplayBuffer`` (an ``InfiniteBuffer``) with one episode per dataset
        episode and exactly ``len(dataset)`` transitions.

    Raises:
        ValueError: the dataset has transitions whose next observation is unknown
            (``("pcm", "valid_next")`` False, e.g. D4RL timeouts) inside an episode.

    Examples:
        >>> buf = to_d3rlpy_dataset(dataset)  # doctest: +SKIP
        >>> buf.transition_count == len(dataset)  # doctest: +SKIP
        True
    """
    require_d3rlpy()
    from d3rlpy.constants import ActionSpace
    from d3rlpy.dataset import Episode, InfiniteBuffer, ReplayBuffer

    data = dataset.data
    obs = data.get("observation").numpy()
    nobs = data.get(("next", "observation")).numpy()
    act = data.get("action").numpy()
    rew = (data.get(("next", "reward")).reshape(-1, 1).double() / float(reward_scale)).float().numpy()
    term = data.get(("next", "terminated")).reshape(-1).numpy()
    valid = data.get(("pcm", "valid_next")).reshape(-1).numpy()
    episodes = []
    for start, length in dataset.episode_bounds.tolist():
        end = start + length
        last = end - 1
        if not valid[start:end].all():
            bad = start + int(np.flatnonzero(~valid[start:end])[0])
            if bad != last or not term[last]:
                raise ValueError(
                    f"episode starting at row {start}: transition {bad} has an unknown next "
                    "observation (('pcm', 'valid_next') False); FQE needs real next observations"
                )
        if term[last]:
            episodes.append(Episode(observations=obs[start:end], actions=act[start:end],
                                    rewards=rew[start:end], terminated=True))
        else:
            episodes.append(Episode(
                observations=np.concatenate([obs[start:end], nobs[last:end]], 0),
                actions=np.concatenate([act[start:end], np.zeros_like(act[last:end])], 0),
                rewards=np.concatenate([rew[start:end], np.zeros_like(rew[last:end])], 0),
                terminated=False,
            ))
    return ReplayBuffer(InfiniteBuffer(), episodes=episodes, action_space=ActionSpace.CONTINUOUS,
                        action_size=int(act.shape[-1]))


class TransitionSampler:
    """Uniform mini-batches of transitions as d3rlpy ``TransitionMiniBatch``\\ es, vectorised.

    d3rlpy's ``ReplayBuffer.sample_transition_batch`` picks transitions one by one in Python
    (about 10 ms for 256); this draws the same kind of batch (uniform over all transitions, the
    same fields as d3rlpy's ``BasicTransitionPicker``: zero next observation and ``terminal = 1``
    after a termination, the real next observation otherwise) with one numpy index.

    Args:
        dataset: a :class:`~torchrl_pcm.data.TrajectoryDataset`.
        reward_scale: rewards are divided by this.
        seed: seed of the index generator.

    Examples:
        >>> sampler = TransitionSampler(dataset, seed=0)  # doctest: +SKIP
        >>> sampler.sample(256).observations.shape  # doctest: +SKIP
        (256, 11)
    """

    def __init__(self, dataset, reward_scale: float = 1.0, seed: int = 0):
        data = dataset.data
        self.terminals = data.get(("next", "terminated")).reshape(-1, 1).float().numpy()
        self.observations = data.get("observation").numpy().astype(np.float32)
        self.actions = data.get("action").numpy().astype(np.float32)
        self.rewards = (data.get(("next", "reward")).reshape(-1, 1).double() / float(reward_scale)).float().numpy()
        nobs = data.get(("next", "observation")).numpy().astype(np.float32)
        self.next_observations = np.where(self.terminals > 0, 0.0, nobs).astype(np.float32)
        # the dataset's next action (d3rlpy fills it; FQE does not use it): zeros at episode ends
        nact = np.zeros_like(self.actions)
        same = data.get("episode")[1:] == data.get("episode")[:-1]
        nact[:-1][same.numpy()] = self.actions[1:][same.numpy()]
        self.next_actions = nact
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self.observations.shape[0]

    def sample(self, batch_size: int):
        """A ``d3rlpy.dataset.TransitionMiniBatch`` of ``batch_size`` uniform transitions."""
        from d3rlpy.dataset import TransitionMiniBatch

        i = self.rng.integers(0, len(self), size=int(batch_size))
        return TransitionMiniBatch(
            observations=self.observations[i], actions=self.actions[i], rewards=self.rewards[i],
            next_observations=self.next_observations[i], next_actions=self.next_actions[i],
            terminals=self.terminals[i], intervals=np.ones((len(i), 1), dtype=np.float32),
            transitions=[],
        )
