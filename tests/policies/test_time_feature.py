"""Time-feature policies (RL-Zoo's TimeFeatureWrapper) read TorchRL's ``"step_count"``: in a real
TorchRL env with ``StepCounter``, and in the package's own real-env rollouts (``true_value``)."""

import numpy as np
import pytest
import torch

from torchrl_pcm.evaluation import true_value
from torchrl_pcm.policies import load_policy
from torchrl_pcm.policies.time_feature import append_time_feature

from ._helpers import assert_agrees, numpy_policy, reference_values


@pytest.fixture
def swimmer(zoo_dir):
    path = zoo_dir / "Swimmer-v5" / "ppo.json"
    if not path.is_file():
        pytest.skip(f"{path} not in this zoo")
    return path


def test_feature_values_and_shapes():
    obs = torch.zeros(2, 3, 4)
    out = append_time_feature(obs, torch.tensor([[0, 1, 2], [1000, 1500, 7]]).unsqueeze(-1), 1000)
    assert out.shape == (2, 3, 5) and out.dtype == torch.float32
    expected = (1.0 - np.array([[0, 1, 2], [1000, 1500, 7]], np.float64) / 1000).astype(np.float32)
    assert np.array_equal(out[..., -1].numpy(), expected)
    # [*B] step counts are accepted as well as [*B, 1]; unbatched works
    assert torch.equal(append_time_feature(obs, torch.tensor([[0, 1, 2], [1000, 1500, 7]]), 1000), out)
    assert append_time_feature(torch.zeros(4), torch.tensor([3]), 10)[-1].item() == pytest.approx(0.7)
    with pytest.raises(KeyError, match="StepCounter"):
        append_time_feature(obs, None, 1000)


def test_swimmer_in_torchrl_env_with_step_counter(swimmer):
    """Acting in GymEnv + StepCounter: each action equals the numpy reference with t = the step."""
    from torchrl.envs import Compose, DoubleToFloat, GymEnv, StepCounter, TransformedEnv

    ref, _ = numpy_policy(swimmer)
    policy = load_policy(swimmer)
    env = TransformedEnv(GymEnv("Swimmer-v5"), Compose(DoubleToFloat(), StepCounter()))
    env.set_seed(0)
    with torch.no_grad():
        traj = env.rollout(30, policy)
    env.close()
    steps = traj["step_count"].squeeze(-1).numpy()
    assert np.array_equal(steps, np.arange(30))
    expected = ref(traj["observation"].numpy(), steps)
    assert np.abs(traj["action"].numpy() - expected).max() < 1e-5


def test_swimmer_collect_and_true_value_match_reference(swimmer):
    """The zoo README's reference for Swimmer-v5 ppo (time feature; 10 episodes, reset seeds
    0..9, gamma 0.995).

    ``collect(seed=0)`` resets episode k with seed k, i.e. the README's own episodes: every
    recorded action equals the numpy reference at that step, and the returns agree with the
    reference. Five envs for ten episodes, so every env slot is reset mid-run and its step count
    must restart. ``true_value`` runs ten other episodes; its values agree as well.
    """
    from torchrl_pcm.data import collect

    ref = reference_values(swimmer.parents[1] / "README.md")[("Swimmer-v5", "ppo (time feature)")]
    policy = load_policy(swimmer)
    data = collect("Swimmer-v5", {"ppo": policy}, 10, max_steps=1000, seed=0, progress=False, num_envs=5)
    episode = data["episode"].numpy()
    assert np.array_equal(np.bincount(episode), [1000] * 10)
    t = np.concatenate([np.arange(n) for n in np.bincount(episode)])  # rows are in step order
    numpy_ref, _ = numpy_policy(swimmer)
    assert np.abs(data["action"].numpy() - numpy_ref(data["observation"].numpy(), t)).max() < 1e-5
    reward = data["next", "reward"].squeeze(-1).double().numpy()
    assert_agrees(np.bincount(episode, weights=reward * 0.995 ** t), ref["discounted"], "collect, discounted")
    assert_agrees(np.bincount(episode, weights=reward), ref["undiscounted"], "collect, undiscounted")

    est = true_value("Swimmer-v5", policy, 10, gamma=0.995, max_steps=1000, seed=0, num_envs=5)
    assert est.lengths == [1000] * 10
    assert_agrees(est.returns, ref["discounted"], "true_value, discounted")
    assert_agrees(est.undiscounted_returns, ref["undiscounted"], "true_value, undiscounted")
