"""The example scripts run end to end (tiny settings, as subprocesses) and print what they claim.

Each script is run once as ``python examples/X.py ...`` from the repository root (all three
concurrently), outputs in a tmp dir; the printed tables and JSON are then checked against independent
computations (in-process evaluation with the same seeds, metrics recomputed with scipy).

Not run here: ``examples/mpc_halfcheetah.py`` and ``examples/select_checkpoints.py`` (owned by
others; even at their smallest settings they train IQL / run CEM with the true simulator, which
does not fit this file's time budget).
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

REPO = Path(__file__).resolve().parents[1]
TINY_DATA = ["--episodes", "2", "--max-steps", "50", "--max-updates", "20", "--threads", "1"]

# script -> tiny-settings arguments. All three are started together (one process each, one
# thread each) by the `runs` fixture: the import of torch/torchrl dominates each run, and on two
# cores three concurrent runs finish well before three sequential ones.
RUNS = {
    "evaluate_checkpoints.py": [*TINY_DATA, "--eval-max-steps", "20", "--num-rollouts", "2", "--true-values",
                                "--true-value-episodes", "1"],
    "rank_policies.py": [*TINY_DATA, "--eval-max-steps", "20", "--num-rollouts", "2", "--check",
                         "--true-value-episodes", "1", "--policy", "builtin:hopper_ars_010",
                         "--policy", "builtin:hopper_ars_300",
                         "--policy", "builtin:hopper_ars_300+gauss=0.5@noisy", "--policy", "zero"],
    # imagined episodes of 15 < 20 steps per collector batch: rows truncate and restart inside a batch
    "imagined_data_pipeline.py": [*TINY_DATA, "--imagined-max-steps", "15", "--num-envs", "8", "--frames", "320",
                                  "--frames-per-batch", "160", "--sac-updates", "2",
                                  "--batch-size", "32"],
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Start every script in RUNS from the repo root, outputs under a tmp dir; ``wait(script)``."""
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    root = tmp_path_factory.mktemp("examples")
    procs = {}
    for script, args in RUNS.items():
        out = root / Path(script).stem
        procs[script] = (out, subprocess.Popen(
            [sys.executable, str(REPO / "examples" / script), *args, "--out", str(out)],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        ))

    def wait(script: str) -> tuple[str, Path]:
        out, proc = procs[script]
        try:
            stdout, stderr = proc.communicate(timeout=300)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
        assert proc.returncode == 0, f"{script} failed:\n{stdout[-3000:]}\n{stderr[-3000:]}"
        return stdout, out

    yield wait
    for _, proc in procs.values():  # a failed test must not leave its siblings running
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def table_rows(stdout: str) -> list[list[str]]:
    """Body rows of the first markdown table in ``stdout``, as stripped cells."""
    lines = [ln for ln in stdout.splitlines() if ln.startswith("|")]
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]
    return [r for r in rows[2:] if r and not set("".join(r)) <= set("-")]


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", REPO / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve string annotations through sys.modules
    sys.path.insert(0, str(REPO / "examples"))  # as when run as a script: finds examples/_args.py
    try:
        spec.loader.exec_module(module)
    finally:
        del sys.modules[spec.name]
        sys.path.remove(str(REPO / "examples"))
    return module


def test_evaluate_checkpoints(runs):
    from torchrl_pcm import PolicyConditionedWorldModel, evaluate
    from torchrl_pcm.policies import load_builtin_policy

    stdout, out = runs("evaluate_checkpoints.py")
    rows = table_rows(stdout)
    results = json.loads((out / "results.json").read_text())
    names = list(results["estimates"])
    assert len(names) == 5 and [r[0] for r in rows] == names
    for row, name in zip(rows, names):
        est, truth = results["estimates"][name], results["true_values"][name]
        assert math.isfinite(est["value"]) and math.isfinite(truth["value"])
        assert float(row[1]) == pytest.approx(est["value"], abs=0.051)
        assert float(row[4]) == pytest.approx(truth["value"], abs=0.051)
        assert row[5] == ("yes" if est["ci_low"] <= truth["value"] <= est["ci_high"] else "no")
        assert len(est["returns"]) == 2 and max(est["lengths"]) <= 20

    # the checkpoints are plain torch.save'd TorchRL modules; an un-noised one is the built-in policy
    ckpt = torch.load(out / "checkpoints" / "ckpt_hopper_ars_160.pt", weights_only=False)
    assert type(ckpt) is TensorDictModule and isinstance(ckpt.module, torch.nn.Sequential)
    obs = TensorDict(observation=torch.randn(16, 11), batch_size=[16])
    torch.testing.assert_close(ckpt(obs.clone())["action"],
                               load_builtin_policy("Hopper-v5", "hopper_ars_160")(obs.clone())["action"],
                               atol=1e-4, rtol=1e-4)
    noisy = torch.load(out / "checkpoints" / "ckpt_hopper_ars_300_noise0.5.pt", weights_only=False)
    exact = torch.load(out / "checkpoints" / "ckpt_hopper_ars_300.pt", weights_only=False)
    assert not torch.allclose(noisy(obs.clone())["action"], exact(obs.clone())["action"])

    # the printed estimates are what evaluate() gives in-process with the saved model and seeds
    model = PolicyConditionedWorldModel.load(out / "pcm.pt")
    policies = {p.stem: torch.load(p, weights_only=False) for p in sorted((out / "checkpoints").glob("*.pt"))}
    again = evaluate(model, policies, num_rollouts=2, max_steps=20, seed=0, progress=False)
    for name in names:
        assert again[name].value == pytest.approx(results["estimates"][name]["value"], rel=1e-5, abs=1e-4)

    summary = results["summary"]
    v = [results["true_values"][n]["value"] for n in names]
    w = [results["estimates"][n]["value"] for n in names]
    assert summary["mean_absolute_error"] == pytest.approx(sum(abs(x - y) for x, y in zip(v, w)) / 5)
    assert summary["spearman"] == pytest.approx(stats.spearmanr(v, w)[0])


def test_rank_policies(runs):
    stdout, out = runs("rank_policies.py")
    rows = table_rows(stdout)
    assert sorted(r[1] for r in rows) == sorted(["hopper_ars_010", "hopper_ars_300", "noisy", "zero"])
    assert [int(r[0]) for r in rows] == [1, 2, 3, 4]
    values = [float(r[2]) for r in rows]
    assert all(math.isfinite(x) for x in values) and values == sorted(values, reverse=True)

    results = json.loads((out / "results.json").read_text())
    ranking = results["ranking"]
    assert results["best"] == ranking[0]["name"] == rows[0][1]
    assert f"selected: {results['best']}" in stdout
    # regret@1 and Spearman, recomputed from the reported values
    v = [e["true_value"] for e in ranking]
    w = [e["value"] for e in ranking]
    regret = (max(v) - v[0]) / (max(v) - min(v))  # ranking[0] is the top pick
    assert results["metrics"]["regret@1"] == pytest.approx(regret)
    assert results["metrics"]["rank_correlation"] == pytest.approx(stats.spearmanr(v, w)[0])
    line = re.search(r"regret@1 ([0-9.]+) .*Spearman (-?[0-9.]+)", stdout)
    assert line and float(line[1]) == pytest.approx(regret, abs=1e-3)
    assert float(line[2]) == pytest.approx(stats.spearmanr(v, w)[0], abs=1e-3)


def test_imagined_data_pipeline(runs):
    stdout, out = runs("imagined_data_pipeline.py")
    batches = [ln for ln in stdout.splitlines() if ln.startswith("batch ")]
    assert len(batches) == 2
    for ln in batches:
        assert "[8, 20] transitions" in ln
        assert "carried step to step True" in ln and "reset rows start fresh True" in ln
        assert "done == terminated | truncated True" in ln
        m = re.search(r"(\d+) terminated, (\d+) truncated", ln)
        # a row is truncated at step 15 unless it terminated first, so each of the 8 rows is
        # done at least once in any 20 consecutive steps
        assert int(m[1]) + int(m[2]) >= 8
    assert len(re.findall(r"SAC loss_actor (-?[0-9.]+), loss_qvalue ([0-9.]+)", stdout)) == 2
    assert "replay buffer: 320 imagined transitions" in stdout
    keys = dict(re.findall(r"^  (\S.*?)\s+(\[\d+(?:, \d+)?\])\s+torch\.\w+$", stdout, re.M))
    assert keys["('next', 'terminated')"] == "[32, 1]" and keys["observation"] == "[32, 11]"
    assert keys["action"] == "[32, 3]"
    assert not any("hidden" in k for k in keys)  # kept out of the buffer by default
    assert (out / "pcm.pt").is_file() and (out / "data").is_dir()


def test_parse_args_from_dataclass():
    rank = load_script("rank_policies")
    a = rank.parse_args(["--policy", "random", "--policy", "zero@z", "--check", "--eval-max-steps", "7"])
    assert a.policy == ("random", "zero@z") and a.check is True and a.eval_max_steps == 7
    assert rank.parse_args(["--horizon", "9", "--rollouts", "3"]).eval_max_steps == 9  # old names
    assert isinstance(a.gamma, float) and a.behaviour == rank.Args().behaviour  # defaults kept
    assert rank.parse_args(["--no-check"]).check is False
    with pytest.raises(SystemExit):
        rank.parse_args(["--horizon", "seven"])
