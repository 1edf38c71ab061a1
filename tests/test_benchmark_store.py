"""torchrl_pcm.benchmark_store: a saved dataset or truth.json is reused exactly when the run's
settings are the ones it was made with."""

from __future__ import annotations

import dataclasses
import json

import pytest

from torchrl_pcm import benchmark_store
from torchrl_pcm.benchmark import BenchmarkConfig
from torchrl_pcm.evaluation import ValueEstimate


@pytest.fixture
def measured(monkeypatch):
    """Stands in for the simulator: records each target it measures, its value is the call's number."""
    calls = []

    def fake_true_value(env_id, policy, num_episodes, gamma, max_steps, seed, name):
        calls.append(name)
        v = float(len(calls))
        return ValueEstimate.from_returns(name, [v, v], [v, v], [max_steps] * 2, gamma)

    monkeypatch.setattr(benchmark_store, "true_value", fake_true_value)
    return calls


def test_truth_is_measured_once_per_settings_and_read_back_unchanged(tmp_path, measured):
    c = BenchmarkConfig(behaviour=("random",), targets=("a", "b", "c"), eval_max_steps=20)
    targets = dict.fromkeys(c.targets)
    first = benchmark_store.load_or_measure_truth(c, tmp_path, targets, print)
    assert measured == ["a", "b", "c"]
    again = benchmark_store.load_or_measure_truth(c, tmp_path, targets, print)
    assert measured == ["a", "b", "c"]  # read back, not measured
    assert {n: e.value for n, e in again.items()} == {n: e.value for n, e in first.items()} == {"a": 1, "b": 2, "c": 3}
    # any setting the truth depends on measures again (and the file then describes the new run)
    other = dataclasses.replace(c, gamma=0.9)
    assert benchmark_store.load_or_measure_truth(other, tmp_path, targets, print)["a"].value == 4
    assert json.loads((tmp_path / "truth.json").read_text())["settings"]["gamma"] == 0.9
    # settings that do not change the truth (training, seeds) reuse it
    trained = dataclasses.replace(other, max_updates=7, seeds=(3,))
    assert benchmark_store.load_or_measure_truth(trained, tmp_path, targets, print)["a"].value == 4
    assert len(measured) == 6


def test_truth_is_read_from_the_reuse_folder_before_measuring(tmp_path, measured):
    c = BenchmarkConfig(behaviour=("random",), targets=("a", "b", "c"))
    benchmark_store.load_or_measure_truth(c, tmp_path / "old", dict.fromkeys(c.targets), print)
    logs = []
    reused = dataclasses.replace(c, reuse_dir=str(tmp_path / "old"))
    benchmark_store.load_or_measure_truth(reused, tmp_path / "new", dict.fromkeys(c.targets), logs.append)
    assert len(measured) == 3 and logs == [f"reusing true values from {tmp_path / 'old' / 'truth.json'}"]
    # the new run's folder holds the values it is scored against
    assert (json.loads((tmp_path / "new" / "truth.json").read_text())
            == json.loads((tmp_path / "old" / "truth.json").read_text()))
