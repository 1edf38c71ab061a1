"""benchmarks/embedding_reliance.py: its one-step errors against the trainer's holdout score."""

from __future__ import annotations

import torch

from benchmarks.embedding_reliance import donors, one_step_errors
from tests.test_training import quiet
from torchrl_pcm.data import TrajectoryDataset, collect
from torchrl_pcm.policies import RandomPolicy, ZeroPolicy
from torchrl_pcm.training import WorldModelTrainer, build_model


def test_donors_are_other_episodes_of_the_same_or_another_policy():
    ids = torch.tensor([0, 0, 1, 1, 1, 2])
    same, other = donors(ids, True), donors(ids, False)
    for i in range(len(ids)):
        if i == 5:  # the only episode of its policy lends itself
            assert same[i] == 5
        else:
            assert same[i] != i and ids[same[i]] == ids[i]
        assert ids[other[i]] != ids[i]
    assert torch.equal(donors(ids, False, seed=0), other)  # seeded


def test_the_own_embedding_s_error_is_the_trainer_s_holdout_score():
    policies = {"zero": ZeroPolicy(3), "random": RandomPolicy(3, seed=1)}
    data = TrajectoryDataset(collect("Hopper-v5", policies, num_episodes=6, max_steps=30, seed=2, progress=False))
    torch.manual_seed(0)
    model = build_model(data, hidden_size=32, encoder_hidden_size=16, embedding_size=8, decoder_hidden_size=32)
    trainer = WorldModelTrainer(model, data, quiet(max_updates=30, holdout_fraction=0.3, seed=4))
    trainer.fit()
    _, holdout = data.split(0.3, seed=4)
    errors = one_step_errors(model.eval(), holdout)
    assert abs(errors["own"] - trainer.holdout_error()) < 1e-5
    assert len(set(errors.values())) == 4  # each embedding source predicts differently
