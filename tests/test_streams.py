"""Batches of independent episode streams: every chunk is the right slice of its episode, the
carried encoder state equals the state computed from the episode's start, finished streams move
to fresh episodes, and a streams run resumes exactly."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_pcm.data import TrajectoryDataset, collect
from torchrl_pcm.keys import IS_INIT, MASK
from torchrl_pcm.objectives import PCMLoss
from torchrl_pcm.policies import RandomPolicy, load_builtin_policy
from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model
from torchrl_pcm.training.streams import burn_in_state

SMALL = dict(hidden_size=32, encoder_hidden_size=16, embedding_size=8, decoder_hidden_size=32)


@pytest.fixture(scope="module")
def data():
    # Hopper episodes of very different lengths (a random policy falls within ~20-40 steps)
    policies = {"ars": load_builtin_policy("Hopper-v5", "hopper_ars_160"), "random": RandomPolicy(3, seed=0)}
    return TrajectoryDataset(collect("Hopper-v5", policies, num_episodes=5, max_steps=90, seed=0, progress=False))


def config(**kw):
    return TrainingConfig(**{"batch_composition": "streams", "batch_episodes": 4, "chunk_len": 10,
                             "eval_every": 10, "logger": None, "progress": False, **kw})


def encoder_state_from_start(model, episode: TensorDict, steps: int):
    """The encoder state after an episode's first ``steps`` steps, in one pass from its start."""
    _, state = model.sequence(episode["observation"][None, :steps], episode["action"][None, :steps])
    return state[0]


def test_chunks_are_their_streams_slices_and_the_carried_state_is_exact(data):
    torch.manual_seed(0)
    model = build_model(data, **SMALL)
    trainer = WorldModelTrainer(model, data, config(lr=0.0))  # fixed weights: states comparable
    batches = trainer.batches
    episodes, lengths = batches.data, batches.lengths
    seen_positions, switched = set(), 0
    for _ in range(40):
        chunk = batches.next_chunk()
        idx, t0 = batches.indices.clone(), batches.positions.clone()
        for row in range(len(idx)):
            ep, pos = episodes[idx[row]], int(t0[row])
            assert pos % 10 == 0 and pos < lengths[idx[row]]
            n = min(10, int(lengths[idx[row]]) - pos)
            torch.testing.assert_close(chunk["observation"][row, :n], ep["observation"][pos:pos + n], rtol=0, atol=0)
            assert chunk[MASK][row].tolist() == [True] * n + [False] * (10 - n)
            assert bool(chunk[IS_INIT][row, 0]) == (pos == 0)
            if pos > 0:  # the carried state is the state from the episode's start
                with torch.no_grad():
                    ref = encoder_state_from_start(model, ep, pos)
                torch.testing.assert_close(chunk["pcm", "hidden"][row, 0], ref["hidden"], rtol=1e-5, atol=1e-6)
            seen_positions.add(pos)
        losses = trainer.loss(chunk)
        before = batches.indices.clone()
        batches.advance(losses.get("pcm"))
        switched += int((batches.positions == 0).sum())
        assert torch.equal(batches.indices[batches.positions > 0], before[batches.positions > 0])
    assert switched > 4 and len(seen_positions) > 3  # streams moved on, at mixed positions


def test_burn_in_matches_a_pass_from_the_start(data):
    torch.manual_seed(1)
    model = build_model(data, **SMALL)
    batch = data.episodes([0, 1, 2])
    positions = torch.tensor([0, 20, 40])
    state = burn_in_state(model, batch, positions, chunk_len=10)
    with torch.no_grad():
        for row in (1, 2):
            ref = encoder_state_from_start(model, batch[row], int(positions[row]))
            torch.testing.assert_close(state["hidden"][row], ref["hidden"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(state[0], model.initial_state(()), rtol=0, atol=0)


def test_is_init_rows_start_from_the_initial_state(data):
    torch.manual_seed(0)
    model = build_model(data, **SMALL).eval()
    chunk = data.episodes([0, 1])[:, :10]
    junk = TensorDict({"hidden": torch.randn(2, 10, *model.initial_state(()).get("hidden").shape),
                       "embedding": torch.randn(2, 10, model.config.embedding_size)}, [2, 10])
    carried = chunk.clone().update({"pcm": chunk.get("pcm").clone().update(junk)})
    carried.set(IS_INIT, torch.tensor([[True] + [False] * 9, [False] * 10]))
    fresh = PCMLoss(model)(chunk)
    mixed = PCMLoss(model)(carried)
    # row 0 ignores its junk state, row 1 uses it: the row-0 parts of the losses agree
    assert torch.equal(mixed["pcm", "hidden"][0], fresh["pcm", "hidden"][0])
    assert not torch.equal(mixed["pcm", "hidden"][1], fresh["pcm", "hidden"][1])


def test_streams_read_more_real_steps_per_update_than_whole_episodes(data):
    def seen(composition):
        torch.manual_seed(0)
        t = WorldModelTrainer(build_model(data, **SMALL), data, config(max_updates=30, batch_composition=composition))
        t.fit()
        return t.transitions_seen

    assert seen("streams") > 1.3 * seen("episodes")


@pytest.mark.parametrize("ensemble_size, schedule", [(1, "cosine"), (2, "constant")])
def test_a_streams_run_resumes_exactly(data, tmp_path, ensemble_size, schedule):
    def trainer(out, **kw):
        torch.manual_seed(3)
        return WorldModelTrainer(build_model(data, ensemble_size=ensemble_size, **SMALL), data,
                                 config(seed=3, checkpoint_every=13, bootstrap=ensemble_size > 1,
                                        lr_schedule=schedule, **kw), out_dir=out)

    full = trainer(tmp_path / "full", max_updates=30).fit()
    part = trainer(tmp_path / "part", max_updates=30, max_time_s=0.2)  # stops early; its schedule is 30 updates'
    part.fit()
    assert 0 < part.updates < 30
    resumed = WorldModelTrainer.resume(tmp_path / "part" / "last.pt", data, max_time_s=None)
    assert resumed.batches.positions.shape == ((4,) if ensemble_size == 1 else (2, 4))
    for key, value in resumed.fit().state_dict().items():
        torch.testing.assert_close(value, full.state_dict()[key], rtol=0, atol=0)


def test_an_unknown_composition_is_refused():
    with pytest.raises(ValueError, match="batch_composition must be one of"):
        TrainingConfig(batch_composition="windows")


def test_the_cosine_schedule_sets_every_updates_learning_rate(data):
    trainer = WorldModelTrainer(build_model(data, **SMALL), data, config(max_updates=20, lr_schedule="cosine"))
    rates = []
    step = trainer.optimizer.step
    trainer.optimizer.step = lambda: (rates.append(trainer.optimizer.param_groups[0]["lr"]), step())
    trainer.fit()
    assert rates == [trainer.config.learning_rate(u) for u in range(20)]
    assert rates[0] == pytest.approx(1e-3) and rates[-1] == pytest.approx(1e-4, rel=0.1)
