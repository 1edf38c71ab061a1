"""benchmarks/ope_benchmark.py: spec resolution, held-out check, and a tiny end-to-end run."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from benchmarks.ope_benchmark import (  # noqa: E402
    BenchmarkConfig,
    preset,
    resolve_spec,
    run_benchmark,
)

TINY_MODEL = {"hidden_size": 16, "num_layers": 2, "encoder_hidden_size": 8, "encoder_layers": 1,
              "embedding_size": 4, "decoder_hidden_size": 16, "decoder_layers": 2}


def test_resolve_spec_looks_up_bare_sources(tmp_path):
    (tmp_path / "ppo.json").write_text("{}")
    assert resolve_spec("ppo+gauss=0.3@x", str(tmp_path)) == str(tmp_path / "ppo+gauss=0.3@x")
    assert resolve_spec("sac", str(tmp_path)) == "sac"  # no sac.json there
    assert resolve_spec("builtin:hopper_ars_010", str(tmp_path)) == "builtin:hopper_ars_010"
    assert resolve_spec("random,seed=2", str(tmp_path)) == "random,seed=2"


def test_config_validation():
    with pytest.raises(ValueError, match="unknown method"):
        BenchmarkConfig(behaviour=("random",), targets=("a", "b", "c"), methods=("MC",))
    with pytest.raises(ValueError, match="at least 3 target"):
        BenchmarkConfig(behaviour=("random",), targets=("a", "b"))


def test_targets_must_be_held_out(tmp_path):
    c = BenchmarkConfig(env_id="Hopper-v5", behaviour=("builtin:hopper_ars_010", "random"),
                        targets=("random", "zero", "builtin:hopper_ars_040"), methods=("PAM",),
                        out_dir=str(tmp_path))
    with pytest.raises(ValueError, match="held out"):
        run_benchmark(c)


def test_tiny_run_writes_table_json_and_plot(tmp_path):
    c = preset("hopper-builtin", episodes_per_policy=1, max_steps=15, true_value_episodes=2,
               seeds=(0, 1), methods=("PCM", "PAM"), max_updates=2, batch_episodes=2,
               model=TINY_MODEL, rollouts=2, out_dir=str(tmp_path / "run"))
    res = run_benchmark(c)
    out = tmp_path / "run"
    for name in ("results.json", "table.md", "estimates.png", "truth.json", "seed1/pcm.pt"):
        assert (out / name).is_file(), name
    saved = json.loads((out / "results.json").read_text())
    names = list(saved["true_values"])
    assert len(names) == len(c.targets)
    for kind in ("PCM", "PAM"):
        s = res["summary"][kind]
        assert set(s["absolute_error"]) >= {"mean", "seed_std", "bootstrap_std", "per_seed"}
        assert len(s["absolute_error"]["per_seed"]) == 2
        assert s["absolute_error"]["mean"] == pytest.approx(
            sum(saved["metrics"][kind][str(k)]["absolute_error"] for k in (0, 1)) / 2)
    table = (out / "table.md").read_text()
    assert "| PCM |" in table and names[0] in table
    # a second run with the same data settings reuses the dataset and the true values
    again = run_benchmark(dataclasses_replace(c, seeds=(0,), methods=("PAM",)))
    assert again["true_values"] == saved["true_values"]


def dataclasses_replace(c, **kw):
    import dataclasses

    return dataclasses.replace(c, **kw)
