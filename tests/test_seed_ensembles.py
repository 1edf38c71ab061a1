"""benchmarks/seed_ensembles.py: one setting's seed models, from one folder or several, joined."""

from __future__ import annotations

import json

import pytest

from benchmarks import seed_ensembles
from torchrl_pcm.evaluation import ValueEstimate
from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig

TRUTH = {"a": 0.0, "b": 10.0}
TINY = dict(obs_dim=3, act_dim=1, hidden_size=8, num_layers=2, encoder_hidden_size=4, encoder_layers=1,
            embedding_size=2, decoder_hidden_size=8, decoder_layers=2)


def _run(folder, errors: dict, updates=100):
    """A finished PCM run: ``results.json`` and one saved model per seed (``errors``: seed -> error)."""
    seeds = [str(s) for s in errors]
    results = {
        "config": {"env_id": "Fake-v0", "policy_dir": None, "num_rollouts": 2, "eval_max_steps": 5,
                   "max_steps": 5, "gamma": 0.99, "confidence": 0.9},
        "true_values": {n: {"value": v, "mean_length": 5.0} for n, v in TRUTH.items()},
        "training": {"PCM": {s: {"updates": updates, "train_cpu_s": 10.0 * (int(s) + 1), "train_s": 1.0,
                                 "holdout_mse": 0.1} for s in seeds}},
        "summary": {"PCM": {k: {"per_seed": [errors[int(s)] for s in seeds]}
                            for k in ("absolute_error", "rank_correlation", "regret@1")}},
        "estimate_details": {"PCM": {s: {n: {"mean_length": 5.0} for n in TRUTH} for s in seeds}},
    }
    for s in seeds:
        (folder / f"seed{s}").mkdir(parents=True)
        PolicyConditionedWorldModel(WorldModelConfig(**TINY)).save(folder / f"seed{s}" / "pcm.pt")
    (folder / "results.json").write_text(json.dumps(results))
    return str(folder)


@pytest.fixture
def rolled_out(monkeypatch):
    """Stands in for the rollouts: each target's estimate has one value per member of the joined
    ensemble, member ``m`` off the ``i``-th target's truth by ``(m + 1) (i + 1)``, so the scores
    say how many members it had."""
    sizes = []

    def fake_estimates(model, targets, ways, **kwargs):
        sizes.append(model.ensemble_size)
        members = list(range(model.ensemble_size))
        return {way: {n: ValueEstimate.from_returns(n, [TRUTH[n] + (m + 1) * (i + 1) for m in members],
                                                    [0.0] * len(members), [5] * len(members), 0.99,
                                                    members=members, confidence=0.9)
                      for i, n in enumerate(targets)} for way in ways}

    monkeypatch.setattr(seed_ensembles, "make_policies", lambda names, env_id, policy_dir: list(names))
    monkeypatch.setattr(seed_ensembles, "estimates_per_way", fake_estimates)
    return sizes


def test_seeds_from_two_folders_join_into_one_ensemble(tmp_path, rolled_out):
    spec = f"{_run(tmp_path / 'pcm', {0: 0.1, 1: 0.3})},{_run(tmp_path / 'pcm-s2', {2: 0.5})}"
    scored = seed_ensembles.score_run(spec, dataset=None)["PCM"]
    assert rolled_out == [3]  # every seed's model, from both folders
    assert scored["seeds"] == ["0", "1", "2"] and scored["seed_errors"] == [0.1, 0.3, 0.5]
    assert scored["cpu_s"] == [10.0, 20.0, 30.0]
    # the members' mean is off by 2 and 4 (members 1, 2, 3 times 1 and 2), the truth's range is 10
    assert scored["ways"]["mean"]["ope_error"] == pytest.approx(0.3)
    alone = seed_ensembles.score_run(str(tmp_path / "pcm"), dataset=None)["PCM"]
    assert rolled_out[-1] == 2 and alone["seeds"] == ["0", "1"]
    # a join's scores are kept apart from its first folder's own
    assert seed_ensembles.saved_scores(spec) != seed_ensembles.saved_scores(str(tmp_path / "pcm"))
    assert seed_ensembles.label(spec) == "pcm (+1 folder)"


def test_a_seed_in_two_folders_or_a_single_seed_is_refused(tmp_path, rolled_out):
    first = _run(tmp_path / "pcm", {0: 0.1})
    with pytest.raises(SystemExit, match="one seed"):
        seed_ensembles.score_run(first, dataset=None)
    again = _run(tmp_path / "again", {0: 0.2})
    with pytest.raises(SystemExit, match="each seed once"):
        seed_ensembles.score_run(f"{first},{again}", dataset=None)
    assert rolled_out == []
