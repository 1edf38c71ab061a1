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
    return TrajectoryDataset(collect("Hopper-v5", policies, num_episodes=6, max_steps=80,
                                     seed=0, progress=False))


@pytest.fixture(scope="module")
def two_policy_data():
    # two policies whose actions differ sharply: z must tell them apart to predict actions
    policies = {"zero": ZeroPolicy(3), "random": RandomPolicy(3, seed=1)}
    return TrajectoryDataset(collect("Hopper-v5", policies, num_episodes=10, max_steps=40,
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


@pytest.mark.parametrize("warmup", [0, 10, 25, 30],
                         ids=["no-warmup", "resumed-after-warmup", "resumed-at-warmup-end", "resumed-in-warmup"])
def test_resume_gives_the_same_result_as_an_uninterrupted_run(hopper_data, tmp_path, warmup):
    # chunk_len 30 and updates 25: the interruption falls in the middle of a batch's episodes
    cfg = dict(max_updates=50, chunk_len=30, eval_every=25, checkpoint_every=25, seed=2, encoder_warmup=warmup)
    torch.manual_seed(2)
    full = WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data, quiet(**cfg), out_dir=tmp_path / "full").fit()

    torch.manual_seed(2)
    first = WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data, quiet(**{**cfg, "max_updates": 25}),
                    out_dir=tmp_path / "part")
    first.fit()
    assert first.batches.batch is not None  # really interrupted mid-episode
    resumed = WorldModelTrainer.resume(tmp_path / "part" / "last.pt", hopper_data, max_updates=50)
    assert resumed.updates == 25
    model = resumed.fit()
    for key, value in full.state_dict().items():
        torch.testing.assert_close(value, model.state_dict()[key], rtol=0, atol=0)
    assert [h["updates"] for h in resumed.history] == [25, 50]


def test_a_checkpoint_from_before_action_stride_resumes_decoding_every_step(hopper_data, tmp_path):
    trainer = WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data, quiet(max_updates=5), out_dir=tmp_path)
    trainer.fit()
    assert trainer.config.action_stride == TrainingConfig.action_stride == 4
    assert WorldModelTrainer.resume(tmp_path / "last.pt", hopper_data).loss.action_stride == 4
    payload = torch.load(tmp_path / "last.pt", weights_only=False)
    del payload["trainer_config"]["action_stride"]  # what an older version saved
    del payload["trainer_config"]["encoder_warmup"]
    torch.save(payload, tmp_path / "old.pt")
    old = WorldModelTrainer.resume(tmp_path / "old.pt", hopper_data)
    assert (old.loss.action_stride, old.config.warmup_updates) == (1, 0)


def test_a_fractional_warmup_ends_where_it_did_when_a_resume_raises_max_updates(hopper_data, tmp_path):
    config = quiet(max_updates=10, encoder_warmup=0.6)
    assert config.warmup_updates == 6
    WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data, config, out_dir=tmp_path).fit()
    resumed = WorldModelTrainer.resume(tmp_path / "last.pt", hopper_data, max_updates=100)
    assert resumed.config.warmup_updates == 6 and resumed.updates == 10
    resumed._update()
    assert resumed.loss.condition_on_policy  # past the warm-up it trained with, not inside 0.6 x 100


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
                      quiet(max_updates=10_000, lr=0.0, eval_every=5, patience=2, encoder_warmup=0))
    trainer.fit()
    assert trainer.updates == 15  # first evaluation is the best; two more without improvement
    # inside an encoder warm-up the patience ends the warm-up (at 15), then runs again for the whole model
    trainer = WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data,
                      quiet(max_updates=10_000, lr=0.0, eval_every=5, patience=2, encoder_warmup=1000))
    trainer.fit()
    assert (trainer.warmup_end, trainer.updates) == (15, 25)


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


def test_encoder_warmup_trains_the_dynamics_alone_then_starts_the_encoder_from_each_episode_s_start(hopper_data):
    model = build_model(hopper_data, **SMALL)
    trainer = WorldModelTrainer(model, hopper_data, quiet(max_updates=20, encoder_warmup=6, chunk_len=10))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    for _ in range(6):
        losses = trainer._update()
    assert losses["loss_action"].item() == 0.0 and trainer.batches.state is None
    changed = {k.split(".")[0] for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    assert "dynamics" in changed and not changed & {"encoder", "decoder"}
    # the warm-up's checks score the dynamics on the start embedding and keep the best weights
    for _ in range(3):  # no update between: the first is the best, two do not improve
        assert trainer._evaluate() is False
    assert trainer.best_state is not None and trainer.bad_evals == 2 and trainer.history[-1]["warmup"]
    obs, action = hopper_data.episodes([0]).get("observation")[0, :20], hopper_data.episodes([0]).get("action")[0, :20]
    start = model.initial_state([20]).get("embedding")
    with torch.no_grad():
        warmed = model.eval().predict(obs, action, start).loc
    warmup_score = trainer.holdout_error()  # scored as trained, on the start embedding
    trainer._condition_on_policy(True)  # what the 7th update does first
    with torch.no_grad():  # the switch keeps the warmed predictions, whatever the encoder says
        torch.testing.assert_close(model.predict(obs, action, torch.randn(20, start.shape[-1])).loc, warmed)
    assert trainer.holdout_error() == pytest.approx(warmup_score, rel=1e-4)  # the model in use scores so
    assert trainer.bad_evals == 0  # the patience restarts with the whole model
    model.train()
    batches = trainer.batches
    assert (batches.positions > 0).any()
    with torch.no_grad():
        for row, position in enumerate(batches.positions.tolist()):
            # the state after the episode's first `position` steps, read in one pass
            episode = batches.batch[row:row + 1, :position]
            _, state = model.sequence(episode["observation"], episode["action"]) if position else (
                None, model.initial_state([1]))
            torch.testing.assert_close(batches.state[row]["hidden"], state[0]["hidden"])
    losses = trainer._update()
    assert losses["loss_action"].item() > 0 and "pcm" in losses.keys()
    assert not torch.equal(model.state_dict()["encoder.gru.weight_hh_l0"], before["encoder.gru.weight_hh_l0"])


def test_a_run_that_ends_inside_the_warmup_returns_the_dynamics_it_trained(hopper_data, tmp_path):
    model = build_model(hopper_data, **SMALL)
    trainer = WorldModelTrainer(model, hopper_data, quiet(max_updates=8, encoder_warmup=20, eval_every=4),
                                out_dir=tmp_path)
    model = trainer.fit()
    episode = hopper_data.episodes([0])[0, :20]
    start = model.initial_state([20]).get("embedding")
    with torch.no_grad():
        as_trained = model.predict(episode["observation"], episode["action"], start).loc
        encoded, _ = model.sequence(episode["observation"], episode["action"])
        in_use = model.predict(episode["observation"], episode["action"], encoded).loc
    assert not torch.allclose(encoded, start)  # the untrained encoder's z moves ...
    torch.testing.assert_close(in_use, as_trained)  # ... and the predictions do not follow it
    assert trainer.history[-1]["warmup"]
    best = PolicyConditionedWorldModel.load(tmp_path / "best.pt")  # written folded, as returned
    for key, value in model.state_dict().items():
        torch.testing.assert_close(best.state_dict()[key], value)


def test_a_replay_selection_scores_the_warmup_as_folded(hopper_data):
    import copy

    from torchrl_pcm.training.holdout import fold_start_embedding
    from torchrl_pcm.training.validation import replay_errors

    model = build_model(hopper_data, **SMALL)
    trainer = WorldModelTrainer(model, hopper_data, quiet(max_updates=20, encoder_warmup=10,
                                                          selection_metric="replay_mse"))
    for _ in range(4):
        trainer._update()
    trainer._evaluate()
    folded = copy.deepcopy(model)
    fold_start_embedding(folded)
    expected = float(replay_errors(folded.eval(), trainer._holdout_episodes())["replay_mse"].mean())
    assert trainer.history[-1]["holdout_replay_mse"] == pytest.approx(expected, rel=1e-5)
    unfolded = float(replay_errors(model.eval(), trainer._holdout_episodes())["replay_mse"].mean())
    assert unfolded != pytest.approx(expected, rel=1e-3)


def test_bad_encoder_warmups_are_named(hopper_data):
    from torchrl_pcm.training.distributed import DistributedContext

    ddp = DistributedContext(rank=0, world_size=2, device=torch.device("cpu"), backend="gloo")
    with pytest.raises(ValueError, match=r"encoder_warmup=0.6 is not supported across processes yet: "
                                         r"train with encoder_warmup=0 \(--encoder-warmup 0\)"):
        WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data, quiet(max_updates=20, encoder_warmup=0.6),
                          distributed=ddp)
    for bad in (-1, 1.0, 1.5, True, "0.6"):
        with pytest.raises(ValueError, match="encoder_warmup must be a fraction of max_updates in"):
            TrainingConfig(encoder_warmup=bad)


def test_a_policy_holdout_scores_a_policy_the_model_never_trains_on(hopper_data):
    model = build_model(hopper_data, **SMALL)
    trainer = WorldModelTrainer(model, hopper_data, quiet(max_updates=1, holdout_split="policies", seed=3))
    held = trainer.holdout_set.episode_policy_ids.unique().tolist()
    assert len(held) == 1 and trainer.holdout_set.num_episodes == 6  # one of the two policies, all its episodes
    assert (trainer.holdout_data["policy_id"][:, 0] == held[0]).all()
    assert not (trainer.batches.data["policy_id"] == held[0]).any()
    latest = WorldModelTrainer(model, hopper_data, quiet(max_updates=1, holdout_split="latest", holdout_fraction=0.25))
    assert latest.holdout_set.episode_ids.tolist() == hopper_data.episode_ids[-3:].tolist()


def test_config_errors_are_named():
    with pytest.raises(ValueError, match="chunk_len"):
        TrainingConfig(chunk_len=0)
    with pytest.raises(ValueError, match="holdout_fraction"):
        TrainingConfig(holdout_fraction=1.0)
    with pytest.raises(ValueError, match="rollout_steps"):
        TrainingConfig(rollout_steps=0)
    with pytest.raises(ValueError, match="rollout_stride"):
        TrainingConfig(rollout_stride=0)
    with pytest.raises(ValueError, match="action_stride"):
        TrainingConfig(action_stride=0)
    with pytest.raises(ValueError, match="input_noise must be a std >= 0"):
        TrainingConfig(input_noise=-0.01)
    with pytest.raises(ValueError, match="embedding_dropout must be a probability"):
        TrainingConfig(embedding_dropout=1.5)
    with pytest.raises(ValueError, match="TrainingConfig.rollout_encoder must be one of"):
        TrainingConfig(rollout_encoder="imagined")
    with pytest.raises(ValueError, match="TrainingConfig.holdout_split must be one of"):
        TrainingConfig(holdout_split="policy")


def test_resume_refuses_same_size_data_with_other_content(hopper_data, tmp_path):
    """Same episodes and lengths, one reward changed: the content fingerprint differs."""
    WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data, quiet(max_updates=5),
                      out_dir=tmp_path).fit()
    data = hopper_data.data.clone()
    data["next", "reward"][3] += 1.0
    tampered = TrajectoryDataset(data, info=hopper_data.info)
    assert tampered.num_episodes == hopper_data.num_episodes and len(tampered) == len(hopper_data)
    with pytest.raises(ValueError, match="different dataset"):
        WorldModelTrainer.resume(tmp_path / "last.pt", tampered)


def test_a_diverging_run_stops_with_an_error_and_saves_no_nan_model(hopper_data, tmp_path):
    torch.manual_seed(0)
    model = build_model(hopper_data, **SMALL)
    trainer = WorldModelTrainer(model, hopper_data, quiet(max_updates=40, lr=1e8, checkpoint_every=1),
                                out_dir=tmp_path)
    with pytest.raises(FloatingPointError, match=r"diverged (at|by) update \d+"):
        trainer.fit()
    for path in tmp_path.glob("*.pt"):  # whatever was saved before the divergence is finite
        loaded = PolicyConditionedWorldModel.load(path)
        assert all(bool(torch.isfinite(v).all()) for k, v in loaded.state_dict().items()
                   if k not in ("obs_low", "obs_high"))
    with torch.no_grad():
        model.dynamics.output_layer.bias[0] = float("nan")
    with pytest.raises(FloatingPointError, match=r"dynamics.output_layer.bias.*never saved"):
        model.save(tmp_path / "nan.pt")
    assert not (tmp_path / "nan.pt").exists()


def test_train_takes_a_tensordict_or_a_replay_buffer(hopper_data):
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    cfg = quiet(max_updates=3)
    from_td = train(hopper_data.data.clone(), config=cfg, **SMALL)
    rb = ReplayBuffer(storage=LazyTensorStorage(len(hopper_data)))
    rb.extend(hopper_data.data.clone())
    from_rb = train(rb, config=cfg, **SMALL)
    direct = train(hopper_data, config=cfg, **SMALL)
    for m in (from_td, from_rb):
        for (k, a), b in zip(m.state_dict().items(), direct.state_dict().values()):
            torch.testing.assert_close(a, b, rtol=0, atol=0, msg=k)
    with pytest.raises(TypeError, match="TrajectoryDataset, a TensorDict"):
        train([1, 2, 3], config=cfg)


def test_any_torchrl_logger_and_the_log_interval(hopper_data, tmp_path):
    from torchrl.record.loggers import Logger

    class Recording(Logger):
        def __init__(self):
            super().__init__(exp_name="rec", log_dir=str(tmp_path))
            self.rows = []

        def _create_experiment(self):
            return None

        def log_scalar(self, name, value, step=None):
            self.rows.append((name, step))

        def log_video(self, *a, **k): ...
        def log_hparams(self, *a, **k): ...
        def log_histogram(self, *a, **k): ...
        def __repr__(self):
            return "Recording()"

    rec = Recording()
    WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data,
                      quiet(max_updates=20, logger=rec, log_every=7, eval_every=10)).fit()
    train_steps = sorted({s for n, s in rec.rows if n.startswith("train/")})
    holdout_steps = sorted({s for n, s in rec.rows if n.startswith("holdout/")})
    assert train_steps == [7, 14] and holdout_steps == [10, 20]


def test_a_named_logger_without_out_dir_says_nothing_is_logged(hopper_data):
    with pytest.warns(UserWarning, match="nothing is logged"):
        WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data,
                          quiet(max_updates=2, logger="csv")).fit()


def test_ctrl_c_finishes_the_update_and_leaves_a_resumable_checkpoint(hopper_data, tmp_path):
    import os
    import signal

    cfg = dict(max_updates=30, checkpoint_every=0)
    torch.manual_seed(0)
    full = WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data, quiet(**cfg),
                             out_dir=tmp_path / "full").fit()
    torch.manual_seed(0)
    trainer = WorldModelTrainer(build_model(hopper_data, **SMALL), hopper_data, quiet(**cfg),
                                out_dir=tmp_path / "part")
    update = trainer._update

    def interrupting_update():  # SIGINT arrives in the middle of update 12
        if trainer.updates == 11:
            os.kill(os.getpid(), signal.SIGINT)
        return update()

    trainer._update = interrupting_update
    with pytest.raises(KeyboardInterrupt, match="after update 12"):
        trainer.fit()
    resumed = WorldModelTrainer.resume(tmp_path / "part" / "last.pt", hopper_data).fit()
    for (k, a), b in zip(resumed.state_dict().items(), full.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=k)


def test_replay_errors_match_a_hand_rolled_replay_and_can_drive_model_selection(tmp_path):
    from torchrl_pcm.data import TrajectoryDataset, collect
    from torchrl_pcm.envs import ImaginedStep, termination_fn
    from torchrl_pcm.policies import RandomPolicy
    from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model
    from torchrl_pcm.training.validation import replay_errors

    data = TrajectoryDataset(collect("Hopper-v5", {"r": RandomPolicy(3, -1.0, 1.0, seed=0)},
                                     num_episodes=6, max_steps=30, progress=False))
    torch.manual_seed(0)
    model = build_model(data, hidden_size=16, encoder_hidden_size=8, embedding_size=4,
                        decoder_hidden_size=16, ensemble_size=2).eval()
    episodes = data.episodes([0, 1, 2])
    got = replay_errors(model, episodes, gamma=0.9)
    low, high = ImaginedStep(model).observation_bounds()
    imagined = []
    for k in range(2):  # one member alone, step by step: predict, clamp, compare
        member = model.select_members([k]).eval()
        sq, n, real, imag = 0.0, 0, [], []
        for e in range(3):
            length = int(episodes["pcm", "mask"][e].sum())
            obs, state = episodes["observation"][e, :1], member.initial_state((1,))
            g_real = g_imag = 0.0
            alive = True
            for t in range(length):
                act = episodes["action"][e, t:t + 1].clamp(-1, 1)
                if alive:  # after the rule fires the row keeps its last state, as in OPE
                    nxt, rew, state, _ = member.predict_step(obs, act, state)
                    obs = torch.clamp(nxt, low, high)
                    g_imag += 0.9 ** t * float(rew)
                    alive = not bool(termination_fn("Hopper-v5")(obs).any())
                g_real += 0.9 ** t * float(episodes["next", "reward"][e, t])
                true_next = episodes["next", "observation"][e, t:t + 1]
                sq += float((member.normalize_obs(obs) - member.normalize_obs(true_next)).pow(2).mean())
                n += 1
            real.append(g_real)
            imag.append(g_imag)
        scale = max(real) - min(real)
        expected = sum(abs(a - b) for a, b in zip(imag, real)) / 3 / scale
        assert float(got["replay_return_error"][k]) == pytest.approx(expected, rel=1e-4)
        assert float(got["replay_mse"][k]) == pytest.approx(sq / n, rel=1e-4)
        imagined.append(imag)
    ensemble_mean = [(a + b) / 2 for a, b in zip(*imagined)]  # the ensemble's estimate per episode
    expected = sum(abs(a - b) for a, b in zip(ensemble_mean, real)) / 3 / scale
    assert float(got["ensemble_return_error"]) == pytest.approx(expected, rel=1e-4)
    config = TrainingConfig(max_updates=6, eval_every=3, batch_episodes=2, chunk_len=10, logger=None, encoder_warmup=0,
                            progress=False, selection_metric="replay_return_error")
    trainer = WorldModelTrainer(build_model(data, hidden_size=16, encoder_hidden_size=8, embedding_size=4,
                                            decoder_hidden_size=16), data, config)
    trainer.fit()
    assert [set(h) >= {"holdout_mse", "holdout_replay_return_error"} for h in trainer.history] == [True, True]
    assert trainer.best_score == pytest.approx(min(h["holdout_replay_return_error"] for h in trainer.history))
    with pytest.raises(ValueError, match="selection_metric must be one of"):
        TrainingConfig(selection_metric="loss")


def test_behaviour_value_errors_score_each_episodes_own_policy_against_its_real_return():
    from torchrl_pcm.data import TrajectoryDataset, collect
    from torchrl_pcm.evaluation import evaluate
    from torchrl_pcm.policies import RandomPolicy, ZeroPolicy
    from torchrl_pcm.training import build_model
    from torchrl_pcm.training.validation import behaviour_estimates, behaviour_value_errors

    policies = [RandomPolicy(3, -1.0, 1.0, seed=0), ZeroPolicy(3), RandomPolicy(3, 0.5, 1.0, seed=1)]
    data = TrajectoryDataset(collect("Hopper-v5", {f"r{s}": p for s, p in enumerate(policies)},
                                     num_episodes=1, max_steps=25, progress=False))
    torch.manual_seed(0)
    model = build_model(data, hidden_size=16, encoder_hidden_size=8, embedding_size=4, decoder_hidden_size=16,
                        ensemble_size=2).eval()
    episodes = data.episodes()
    got = behaviour_value_errors(model, episodes, policies, gamma=0.9, num_rollouts=2)
    real = []  # each episode's discounted return, by hand
    for e in range(3):
        rewards = episodes["next", "reward"][e, :int(episodes["pcm", "mask"][e].sum()), 0].tolist()
        real.append(sum(0.9 ** t * r for t, r in enumerate(rewards)))
    est = evaluate(model, {f"p{i}": p for i, p in enumerate(policies)}, num_rollouts=2,
                   max_steps=int(episodes["pcm", "mask"].sum(-1).max()), gamma=0.9,
                   initial_observations=episodes["observation"][:, 0], progress=False)
    values = [e.member_values for e in est.values()]
    scale = max(real) - min(real)
    want = [sum(abs(v[k] - r) for v, r in zip(values, real)) / 3 / scale for k in range(2)]
    torch.testing.assert_close(got, torch.tensor(want, dtype=torch.float64))
    swapped = behaviour_value_errors(model, episodes, policies[::-1], gamma=0.9, num_rollouts=2)
    assert not torch.allclose(swapped, got)  # each episode is scored with its own policy
    with pytest.raises(ValueError, match="one policy per episode: 3 episodes, 2 policies"):
        behaviour_value_errors(model, episodes, policies[:2])
    # the pairs it scores: the real returns by hand, and each policy's estimate with its interval
    real_t, pairs = behaviour_estimates(model, episodes, policies, gamma=0.9, num_rollouts=2)
    torch.testing.assert_close(real_t, torch.tensor(real, dtype=torch.float64))
    assert [e.member_values for e in pairs] == values and all(e.total_low < e.value < e.total_high for e in pairs)
