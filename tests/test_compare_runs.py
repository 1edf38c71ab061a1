"""benchmarks/compare_runs.py: one setting's seeds read from several folders."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.compare_runs import setting_rows


def _run(folder, method, errors: dict, updates=100, **config):
    """A finished run's ``results.json`` with what compare_runs reads: ``errors`` per seed."""
    seeds = [str(s) for s in errors]
    results = {
        "config": {"seeds": [int(s) for s in errors], "out_dir": str(folder), **config}, "true_values": {"a": {"mean_length": 10.0}, "b": {"mean_length": 20.0}},
        "training": {method: {s: {"updates": updates, "train_cpu_s": 1.0 + i, "train_s": 2.0, "holdout_mse": 0.1}
                              for i, s in enumerate(seeds)}},
        "summary": {method: {k: {"per_seed": [errors[int(s)] for s in seeds]}
                             for k in ("absolute_error", "rank_correlation", "regret@1")}},
        "estimate_details": {method: {s: {"b": {"mean_length": 15.0}} for s in seeds}},
    }
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps(results))
    return str(folder)


def test_a_setting_s_seeds_from_two_folders_make_one_row(tmp_path):
    first = _run(tmp_path / "pcm", "PCM", {0: 0.1, 1: 0.3})
    later = _run(tmp_path / "pcm-s2", "PCM", {2: 0.5})
    (row,) = setting_rows(f"{first},{later}")
    assert row["seeds"] == ["0", "1", "2"] and row["run"] == "pcm (+1 folder)"
    assert np.mean(row["error"]) == pytest.approx(0.3)
    assert row["cpu_s"] == [1.0, 2.0, 1.0] and row["imagined_length"] == [15.0] * 3
    (alone,) = setting_rows(first)
    assert alone["error"] == [0.1, 0.3] and alone["run"] == "pcm"


def test_joining_the_same_seed_twice_or_another_budget_is_refused(tmp_path):
    first = _run(tmp_path / "pcm", "PCM", {0: 0.1})
    again = _run(tmp_path / "again", "PCM", {0: 0.2})
    longer = _run(tmp_path / "longer", "PCM", {1: 0.2}, updates=200)
    with pytest.raises(SystemExit, match=r"seeds \['0'\] are in pcm too"):
        setting_rows(f"{first},{again}")
    with pytest.raises(SystemExit, match="differs from pcm in updates"):
        setting_rows(f"{first},{longer}")


def test_seeds_trained_another_way_are_refused_unless_the_method_ignores_it(tmp_path):
    warm = _run(tmp_path / "warm", "PCM", {0: 0.1}, encoder_warmup=0.6, lr=1e-3)
    whole = _run(tmp_path / "whole", "PCM", {1: 0.2}, encoder_warmup=0, lr=1e-3)
    with pytest.raises(SystemExit, match=r"differs from warm in encoder_warmup \(0.6 there, 0 here\)"):
        setting_rows(f"{warm},{whole}")
    # PAM has no encoder: the warm-up a preset sets does not change its training
    pam_a = _run(tmp_path / "pam-a", "PAM", {0: 0.1}, encoder_warmup=0.6, lr=1e-3)
    pam_b = _run(tmp_path / "pam-b", "PAM", {1: 0.2}, encoder_warmup=0, lr=1e-3)
    (row,) = setting_rows(f"{pam_a},{pam_b}")
    assert row["seeds"] == ["0", "1"]
    faster = _run(tmp_path / "pam-c", "PAM", {2: 0.3}, encoder_warmup=0, lr=3e-3)
    with pytest.raises(SystemExit, match="in lr"):
        setting_rows(f"{pam_a},{faster}")
