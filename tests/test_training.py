"""Training on real Hopper data from the built-in policies: the loss falls, z carries policy
information, runs are deterministic, checkpoints resume exactly, and the logger writes."""

from __future__ import annotations

import pytest
import torch

from torchrl_pcm.data import TrajectoryDataset, collect
from torchrl_pcm.objectives import PCMLoss
from torchrl_pcm.policies import RandomPolicy, ZeroPolicy, load_builtin_policy
from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model, train
from torchrl_pcm.world_model import PolicyConditionedWorldModel

SMALL = dict(hidden_size=64, encoder_hidden_size=32, embedding_size=16, decoder_hidden_size=64)


def quiet(**kw):
    return TrainingConfig(**{"progress": False, "logger": None, "batch_episodes": 8, "chunk_len": 25,
                            "eval_every": 20, **kw})


@pytest.fixture(scope="module")
def hopper_data():
    policies = {"ars_010": load_builtin_policy("Hopper-v5", "hopper_ars_010"),
                "ars_160": load_builtin_policy("Hopper-v5", "hopper_ars_160")}
    return TrajectoryDataset(collect("Hopper-v5", policies, episodes_per_policy=6, max_steps=80,
                                     seed=0, progress=False))


@pytest.fixture(scope="module")
def two_policy_data():
    # two policies whose actions differ sharply: z must tell them apart to predict actions
    policies = {"zero": ZeroPolicy(3), "random": RandomPolicy(3, seed=1)}
    return TrajectoryDataset(collect("Hopper-v5", policies, episodes_per_policy=10, max_steps=40,
                                     seed=1, progress=False))


def test_loss_falls_on_real_data(hopper_data):
    torch.manual_seed(0)
    model = build_model(hopper_data, **SMALL)
    trainer = WorldModelTrainer(model, hopper_data, quiet(max_updates=120))
    before = trainer.holdout_error()
    trainer.fit()
    assert trainer.best_score < 0.5 * before
    assert [h["updates"] for h in trainer.history] == list(range(20, 121, 20))


def test_embedding_carries_policy_information(two_policy_data):
    model = train(two_policy_data, config=quiet(max_updates=150, lr=3e-3, action_weight=1.0), **SMALL)
    batch = two_policy_data.episodes()
    mask = batch["pcm", "mask"]
    obs, act = batch["observation"], batch["action"].clamp(-0.999, 0.999)
    with torch.no_grad():
        emb, _ = model.sequence(obs, batch["action"])
        def nll(z):
            return -(model.decode(obs, z).log_prob(act) * mask).sum() / mask.sum()
        with_z = nll(emb)
        zeroed = nll(torch.zeros_like(emb))
        # the embedding of an episode of the other policy (episodes alternate between policies)
        ids = two_policy_data.episode_policy_ids
        other = torch.stack([emb[int(torch.nonzero(ids != ids[i])[0])] for i in range(len(ids))])
        swapped = nll(other)
    assert with_z < zeroed - 0.5
    assert with_z < swapped - 0.5


def test_same_seed_gives_the_same_weights(hopper_data):
    a = train(hopper_data, config=quiet(max_updates=30, seed=3), **SMALL)
    b = train(hopper_data, config=quiet(max_updates=30, seed=3), **SMALL)
    c = train(hopper_data, config=quiet(max_updates=30, seed=4), **SMALL)
    for key, value in a.state_dict().items():
        torch.testing.assert_close(value, b.state_dict()[key], rtol=0, atol=0)
    assert not torch.equal(a.dynamics.input_layer.weight, c.dynamics.input_layer.weight)


def test_resume_gives_the_same_result_as_an_uninterrupted_run(hopper_data, tmp_path):
    # chunk_len 30 and updates 25: the interruption falls in the middle of a batch's episodes
    cfg = dict(max_updates=50, chunk_len=30, eval_every=25, checkpoint_every=25, seed=2)
    torch.manual_seed(2)
    full = WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data, quiet(**cfg), out_dir=tmp_path / "full").fit()

    torch.manual_seed(2)
    first = WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data, quiet(**{**cfg, "max_updates": 25}),
                    out_dir=tmp_path / "part")
    first.fit()
    assert first._batch is not None  # really interrupted mid-episode
    resumed = WorldModelTrainer.resume(tmp_path / "part" / "last.pt", hopper_data, max_updates=50)
    assert resumed.updates == 25
    model = resumed.fit()
    for key, value in full.state_dict().items():
        torch.testing.assert_close(value, model.state_dict()[key], rtol=0, atol=0)
    assert [h["updates"] for h in resumed.history] == [25, 50]


def test_best_weights_restored_and_checkpoints_load(hopper_data, tmp_path):
    trainer = WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data, quiet(max_updates=60), out_dir=tmp_path)
    model = trainer.fit()
    best = PolicyConditionedWorldModel.load(tmp_path / "best.pt").eval()
    for key, value in best.state_dict().items():
        torch.testing.assert_close(value, model.state_dict()[key], rtol=0, atol=0)
    assert trainer.holdout_error() == pytest.approx(trainer.best_score, rel=1e-5)
    # the trainer checkpoint also loads as a model (its current weights)
    assert isinstance(PolicyConditionedWorldModel.load(tmp_path / "last.pt"), PolicyConditionedWorldModel)
    assert not list(tmp_path.glob("*.tmp"))


def test_early_stopping_stops_before_the_budget(hopper_data):
    trainer = WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data,
                      quiet(max_updates=10_000, lr=0.0, eval_every=5, patience=2))
    trainer.fit()
    assert trainer.updates == 15  # first evaluation is the best; two more without improvement


def test_pam_trains_and_has_no_action_term(hopper_data):
    model = train(hopper_data, policy_conditioned=False, config=quiet(max_updates=20), **SMALL)
    assert model.encoder is None
    out = PCMLoss(model)(hopper_data.episodes([0, 1]))
    assert out["loss_action"].item() == 0.0


def test_csv_logger_writes_metrics(hopper_data, tmp_path):
    WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data,
            quiet(max_updates=50, logger="csv"), out_dir=tmp_path).fit()
    files = {p.name for p in tmp_path.rglob("*.csv")}
    assert any("dynamics_mse" in name for name in files), files


def test_resume_refuses_other_data(hopper_data, two_policy_data, tmp_path):
    WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data, quiet(max_updates=5), out_dir=tmp_path).fit()
    with pytest.raises(ValueError, match="different dataset"):
        WorldModelTrainer.resume(tmp_path / "last.pt", two_policy_data)
    with pytest.raises(ValueError, match="best.pt is not a torchrl-pcm trainer checkpoint"):
        WorldModelTrainer.resume(tmp_path / "best.pt", hopper_data)


def test_action_bounds_come_from_the_env(hopper_data):
    model = build_model(hopper_data, **SMALL)
    assert model.action_low.tolist() == [-1.0] * 3 and model.action_high.tolist() == [1.0] * 3
    torch.testing.assert_close(model.obs_std, hopper_data.stats.obs_std)


def test_config_errors_are_named():
    with pytest.raises(ValueError, match="chunk_len"):
        TrainingConfig(chunk_len=0)
    with pytest.raises(ValueError, match="holdout_fraction"):
        TrainingConfig(holdout_fraction=1.0)
