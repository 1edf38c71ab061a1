"""Distances to the training data's states (``StateSupport``) and ``evaluate(..., support=...)``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from tests.evaluation.test_ope import OBS, constant_policy, known_model, starts
from torchrl_pcm.evaluation import StateSupport, evaluate, policy_yardstick
from torchrl_pcm.evaluation import support as support_module


def test_distances_are_scipy_s_nearest_neighbours_in_the_data_s_standard_deviations(monkeypatch):
    g = torch.Generator().manual_seed(0)
    data = torch.randn(3000, 5, generator=g) * torch.tensor([1.0, 10.0, 0.1, 3.0, 1.0])
    queries = torch.randn(2, 350, 5, generator=g) * 4
    monkeypatch.setattr(support_module, "_CHUNK_ELEMENTS", 3000 * 64)  # several distance matrices
    support = StateSupport(data)
    scale = data.std(0).numpy()
    expected, _ = cKDTree(data.numpy() / scale).query(queries.reshape(-1, 5).numpy() / scale)
    got = support.distances(queries)
    assert got.shape == (2, 350)
    np.testing.assert_allclose(got.reshape(-1).numpy(), expected, rtol=1e-4, atol=1e-5)
    assert support.median_distance(queries) == pytest.approx(float(np.median(expected)), rel=0.05)
    # a subset of the reference: every distance at least the full data's, the scale the full data's
    small = StateSupport(data, max_reference=100)
    assert small.reference.shape == (100, 5) and torch.equal(small.scale, support.scale)
    assert (small.distances(queries) >= got - 1e-5).all()


def test_heldout_distance_is_the_distance_of_held_out_episodes_to_the_rest():
    # one state per episode at -1, 0 and 1 (std 1; the constant dimension keeps a unit scale):
    # whichever episode is held out, the nearest of the other two is 1 away
    states = torch.tensor([[-1.0, 5.0], [0.0, 5.0], [1.0, 5.0]])
    support = StateSupport(states, episodes=torch.tensor([0, 1, 2]))
    assert support.scale.tolist() == [1.0, 1.0]
    assert [support.heldout_distance(episodes=1, seed=s) for s in range(4)] == [1.0] * 4
    assert support.distances(torch.tensor([[0.5, 5.0]])).item() == pytest.approx(0.5)
    assert support.distances(torch.zeros(2, 0, 2)).shape == (2, 0)  # no states: no distances


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="non-empty"):
        StateSupport(torch.zeros(0, 3))
    with pytest.raises(ValueError, match="non-finite"):
        StateSupport(torch.tensor([[0.0, float("nan")]]))
    with pytest.raises(ValueError, match="one index per state"):
        StateSupport(torch.zeros(4, 2), episodes=torch.zeros(3))
    with pytest.raises(ValueError, match="3 dimensions, the data's 2"):
        StateSupport(torch.zeros(4, 2)).distances(torch.zeros(1, 3))
    with pytest.raises(ValueError, match="needs the episode"):
        StateSupport(torch.randn(4, 2)).heldout_distance()


def test_evaluate_reports_the_imagined_states_distance_up_to_each_rollout_s_end():
    """Height falls 0.1 a step; Hopper's rule ends a rollout at height <= 0.7. From 1.25 and
    0.95 the imagined heights are 1.15 ... 0.65 and 0.85, 0.75, 0.65; the data's heights are -1,
    0 and 1 (std 1), every other coordinate 0. Their distances' median, by hand, is 0.15 (0.25
    if the falling row's steps after its end were counted)."""
    data = torch.zeros(3, OBS)
    data[:, 0] = torch.tensor([-1.0, 0.0, 1.0])
    pool = torch.cat([starts(1, 1.25), starts(1, 0.95)])
    heights = [1.25 - 0.1 * t for t in range(1, 7)] + [0.95 - 0.1 * t for t in range(1, 4)]
    by_hand = float(np.median(sorted(min(abs(h - d) for d in (-1, 0, 1)) for h in heights)))
    est = evaluate(known_model(1.0, height_step=-0.1), {"p": constant_policy(0.0)}, num_rollouts=2, max_steps=50,
                   initial_observations=pool, env_id="Hopper-v5", progress=False, support=StateSupport(data))["p"]
    assert sorted(est.lengths) == [3, 6]
    assert by_hand == pytest.approx(0.15) and est.support_distance == pytest.approx(by_hand, abs=1e-4)
    assert est.to_dict()["support_distance"] == est.support_distance
    plain = evaluate(known_model(1.0, height_step=-0.1), {"p": constant_policy(0.0)}, num_rollouts=2, max_steps=50,
                     initial_observations=pool, env_id="Hopper-v5", progress=False)["p"]
    assert plain.support_distance is None and plain.value == est.value


def test_heldout_episodes_can_be_named():
    # episodes at heights 0, 1 and 3: holding out the last leaves it 2 from the nearest other
    support = StateSupport(torch.tensor([[0.0], [1.0], [3.0]]), episodes=torch.tensor([0, 1, 2]))
    scale = support.scale.item()
    assert support.heldout_distance([2]) == pytest.approx(2 / scale)
    assert support.heldout_distance([0, 1]) == pytest.approx(2 / scale)  # 0 and 1 both against 3: 3 and 2
    for bad in ([0, 1, 2], [5]):
        with pytest.raises(ValueError, match="some, not all"):
            support.heldout_distance(bad)


def test_each_behaviour_policy_s_distance_to_the_others_is_scipy_s():
    g = torch.Generator().manual_seed(2)
    # three policies in three places; policy 2 far from the other two
    centres = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 6.0, 0.0]])
    policies = torch.arange(3).repeat_interleave(301)  # odd counts: torch's median is numpy's
    states = centres[policies] + 0.3 * torch.randn(903, 3, generator=g)
    support = StateSupport(states, episodes=torch.arange(903) // 43, policies=policies)
    scale = states.std(0).numpy()
    got = support.heldout_policy_distances()
    assert list(got) == [0, 1, 2]
    for p in range(3):
        held, rest = states[policies == p].numpy() / scale, states[policies != p].numpy() / scale
        assert got[p] == pytest.approx(float(np.median(cKDTree(rest).query(held)[0])), rel=1e-4)
    assert got[2] > 3 * max(got[0], got[1])  # the far policy is far; the near two are near each other
    # a new episode of a known policy lies nearer than a held-out policy: the episodes' yardstick is smaller
    assert support.heldout_distance(5) < min(got.values())
    assert len(support.heldout_policy_distances(policies=2)) == 2  # a seeded choice of 2 of them
    with pytest.raises(ValueError, match="needs the policy of each state"):
        StateSupport(states).heldout_policy_distances()
    with pytest.raises(ValueError, match="at least 2 of them"):
        StateSupport(states, policies=torch.zeros(903)).heldout_policy_distances()


def test_the_policy_yardstick_is_the_median_of_the_held_out_policies_distances():
    by_policy = {"a": 0.4, "b": 1.9, "c": 0.7, "d": 1.0}
    assert policy_yardstick(by_policy) == pytest.approx(float(np.median(list(by_policy.values()))))  # 0.85
    with pytest.raises(ValueError, match="at least one held-out policy"):
        policy_yardstick({})
