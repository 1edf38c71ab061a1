"""The benchmark's dataset and true values, saved in its output folder and reused.

A run writes its dataset to ``out/data`` (with the settings it was collected with in
``out/data_settings.json``) and the targets' true values to ``out/truth.json``. A later run with
the same settings, in the same folder or with ``BenchmarkConfig(reuse_dir=...)`` /
``--reuse``, reads them back instead of collecting and measuring again; any other settings
collect afresh, so a saved file is never used for a run it does not describe.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

from torchrl_pcm.data import TrajectoryDataset, collect
from torchrl_pcm.data.replay_run import is_replay_spec, parse_replay_spec, record_training_run
from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.evaluation.true_value import true_value
from torchrl_pcm.reporting import write_json

if TYPE_CHECKING:
    from torchrl_pcm.benchmark import BenchmarkConfig

__all__ = ["estimate_from_dict", "load_or_collect", "load_or_measure_truth", "replay_run"]

_DATA_KEYS = ("env_id", "behaviour", "policy_dir", "episodes_per_policy", "max_steps", "data_seed")
_TRUTH_KEYS = ("env_id", "targets", "policy_dir", "true_value_episodes", "gamma", "data_seed")


def _settings(c: BenchmarkConfig, keys, **extra) -> dict:
    """The settings a saved dataset / truth.json depends on, as JSON would read them back."""
    return json.loads(json.dumps({**{k: getattr(c, k) for k in keys}, **extra}, default=list))


def replay_run(c: BenchmarkConfig) -> dict | None:
    """The keyword arguments of the training run that makes the data, when ``behaviour`` names one."""
    if not is_replay_spec(c.behaviour[0]):
        return None
    return parse_replay_spec(c.behaviour[0], c.env_id)  # every setting filled in: they key the data


def load_or_collect(c: BenchmarkConfig, out: Path, behaviour: dict, log) -> TrajectoryDataset:
    """The dataset ``c`` asks for: read back from ``c.reuse_dir`` or ``out`` when it was collected
    with the same settings, else collected (or recorded from ``c``'s training run) and saved in ``out``."""
    run = replay_run(c)
    # a run's resolved settings join the key only when there is a run: older runs' keys stay valid
    want = _settings(c, _DATA_KEYS, **({"training_run": run} if run else {}))
    for base in ([Path(c.reuse_dir)] if c.reuse_dir else []) + [out]:
        manifest = base / "data_settings.json"
        if manifest.is_file() and json.loads(manifest.read_text()) == want:
            log(f"reusing dataset from {base / 'data'}")
            return TrajectoryDataset.load(base / "data")
    if run:
        data = record_training_run(c.env_id, run, seed=c.data_seed, max_steps=c.max_steps, progress=c.progress)
    else:
        data = collect(c.env_id, behaviour, num_episodes=c.episodes_per_policy, max_steps=c.max_steps,
                       seed=c.data_seed, progress=c.progress)
    dataset = TrajectoryDataset(data)
    dataset.save(out / "data", overwrite=True)
    write_json(out / "data_settings.json", want)
    return dataset


def load_or_measure_truth(c: BenchmarkConfig, out: Path, targets: dict, log) -> dict[str, ValueEstimate]:
    """The targets' true values: read back from a ``truth.json`` measured with the same settings,
    else measured in the simulator; either way written to ``out / "truth.json"``, so every run
    folder holds the values its results were scored against."""
    want = _settings(c, _TRUTH_KEYS, max_steps=c.eval_steps)
    for base in ([Path(c.reuse_dir)] if c.reuse_dir else []) + [out]:
        path = base / "truth.json"
        if path.is_file() and (saved := json.loads(path.read_text()))["settings"] == want:
            log(f"reusing true values from {path}")
            if base != out:
                write_json(out / "truth.json", saved)
            return {n: estimate_from_dict(d) for n, d in saved["values"].items()}
    truth = {name: true_value(c.env_id, pol, num_episodes=c.true_value_episodes, gamma=c.gamma,
                              max_steps=c.eval_steps, seed=c.data_seed, name=name)
             for name, pol in targets.items()}
    write_json(out / "truth.json", {"settings": want, "values": {n: t.to_dict() for n, t in truth.items()}})
    return truth


def estimate_from_dict(d: dict) -> ValueEstimate:
    """A ``ValueEstimate.to_dict()`` read back from strict JSON, where ``null`` is a non-finite number.

    Files written before ensembles lack the ensemble fields (their defaults apply). Those fields
    are ``null`` for a single model, so there ``null`` stays ``None``; once ``member_values`` is
    present a ``null`` in them is a non-finite number again. A ``null`` ``support_distance`` is
    one not measured.
    """
    def number(v):
        return math.nan if v is None else v

    ensemble = ("member_values", "disagreement", "epistemic_low", "epistemic_high", "total_low", "total_high")
    single = d.get("member_values") is None
    return ValueEstimate(**{k: None if v is None and (single and k in ensemble or k == "support_distance")
                            else [number(x) for x in v] if isinstance(v, list) else number(v)
                            for k, v in d.items() if k != "mean_length"})
