"""torchrl_pcm.benchmark: presets, spec resolution, the held-out check, the CLI mapping of
``benchmark`` and ``quickstart`` onto the runner, and a tiny end-to-end run."""

from __future__ import annotations

import dataclasses
import json
import math
import statistics

import pytest

from torchrl_pcm import benchmark, benchmark_store, cli
from torchrl_pcm.benchmark import (
    PRESETS,
    BenchmarkConfig,
    make_policies,
    preset,
    resolve_spec,
    run_benchmark,
)
from torchrl_pcm.data import TrajectoryDataset
from torchrl_pcm.evaluation import StateSupport, evaluate
from torchrl_pcm.training import TrainingConfig
from torchrl_pcm.world_model import PolicyConditionedWorldModel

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
    # training settings fail at once, not after the data is collected
    with pytest.raises(ValueError, match="TrainingConfig.rollout_stride must be >= 1"):
        BenchmarkConfig(behaviour=("random",), targets=("a", "b", "c"), rollout_steps=3, rollout_stride=0)
    with pytest.raises(ValueError, match="TrainingConfig.action_stride must be >= 1"):
        BenchmarkConfig(behaviour=("random",), targets=("a", "b", "c"), action_stride=0)
    with pytest.raises(ValueError, match="lr_schedule"):
        BenchmarkConfig(behaviour=("random",), targets=("a", "b", "c"), lr_schedule="linear")
    with pytest.raises(ValueError, match="member_sampling must be one of"):
        BenchmarkConfig(behaviour=("random",), targets=("a", "b", "c"), member_sampling="median")
    with pytest.raises(KeyError, match="unknown preset 'nope'"):
        preset("nope")


def test_every_preset_builds_and_holds_its_targets_out(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCHRL_PCM_ZOO", str(tmp_path))
    for name in PRESETS:
        c = preset(name)
        assert not set(c.behaviour) & set(c.targets), name
        if c.policy_dir is not None:
            assert c.policy_dir.startswith(str(tmp_path)), name


def test_old_field_names_are_deprecated_aliases():
    with pytest.warns(DeprecationWarning, match="rollouts=") as caught:
        c = preset("hopper-builtin", rollouts=3, horizon=20)
    assert (c.num_rollouts, c.eval_max_steps, c.eval_steps) == (3, 20, 20)
    assert len(caught) == 2
    with pytest.raises(TypeError, match="both"):
        BenchmarkConfig(behaviour=("random",), targets=("a", "b", "c"), rollouts=1, num_rollouts=2)
    c = preset("hopper-builtin", max_steps=30)
    assert c.eval_max_steps is None and c.eval_steps == 30  # default: the dataset's episode limit


def _strict_json(path):
    """json.loads that refuses NaN and Infinity, as jq and JavaScript do."""
    def refuse(constant):
        raise ValueError(f"{path} holds a bare {constant}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_true_values_read_back_with_null_as_nan(tmp_path):
    from torchrl_pcm.evaluation.results import ValueEstimate
    from torchrl_pcm.reporting import write_json

    est = ValueEstimate.from_returns("pi", [1.0, 2.0], [1.0, 2.0], [3, 3], gamma=0.9)
    est = dataclasses.replace(est, stderr=math.nan, returns=[1.0, math.nan])
    back = benchmark_store.estimate_from_dict(_strict_json(write_json(tmp_path / "t.json", est.to_dict())))
    assert math.isnan(back.stderr) and math.isnan(back.returns[1])
    assert dataclasses.replace(back, stderr=0.0, returns=[]) == dataclasses.replace(est, stderr=0.0, returns=[])


def test_targets_must_be_held_out(tmp_path):
    c = BenchmarkConfig(env_id="Hopper-v5", behaviour=("builtin:hopper_ars_010", "random"),
                        targets=("random", "zero", "builtin:hopper_ars_040"), methods=("PAM",),
                        out_dir=str(tmp_path))
    with pytest.raises(ValueError, match="held out"):
        run_benchmark(c)


@pytest.fixture
def captured(monkeypatch):
    """Run CLI commands with the runner replaced by a recorder of its configuration."""
    configs = []
    monkeypatch.setattr(benchmark, "run_benchmark", lambda c, log=None: configs.append(c))
    return configs


def test_quickstart_is_the_quickstart_preset(captured):
    assert cli.main(["quickstart"]) == 0
    assert cli.main(["benchmark", "--preset", "quickstart"]) == 0
    assert captured[0] == captured[1] == preset("quickstart")
    assert cli.main(["quickstart", "--seed", "3", "--episodes", "2", "--max-updates", "5", "--max-steps", "7",
                     "--out", "qs", "--quiet"]) == 0
    assert captured[2] == preset("quickstart", data_seed=3, seeds=(3,), episodes_per_policy=2, max_updates=5,
                                 eval_max_steps=7, out_dir="qs", progress=False)
    assert captured[2].max_steps == preset("quickstart").max_steps  # the dataset's episodes keep theirs
    assert cli.main(["quickstart", "--horizon", "7"]) == 0  # the old name of --max-steps
    assert captured[3].eval_max_steps == 7


def test_benchmark_flags_override_the_preset(captured):
    assert cli.main(["benchmark", "--preset", "hopper-builtin", "--seeds", "4", "5", "--methods", "PCM", "PAM",
                     "--action-weight", "0", "--embedding-size", "8", "--eval-max-steps", "50", "--num-rollouts",
                     "3", "--reuse", "old", "--out", "new", "--quiet"]) == 0
    c = captured[-1]
    assert (c.seeds, c.methods, c.action_weight, c.eval_max_steps, c.num_rollouts, c.reuse_dir, c.out_dir) == (
        (4, 5), ("PCM", "PAM"), 0.0, 50, 3, "old", "new")
    assert c.model == {**benchmark.CPU_MODEL, "embedding_size": 8} and c.eval_steps == 50
    assert c.max_steps == preset("hopper-builtin").max_steps
    # the batch's shape reaches each model's TrainingConfig; by default the library's
    assert (c.training_config("PAM", 0).batch_episodes, c.training_config("PAM", 0).chunk_len) == (
        TrainingConfig.batch_episodes, TrainingConfig.chunk_len)
    assert cli.main(["benchmark", "--preset", "hopper-builtin", "--batch-episodes", "16", "--chunk-len", "40",
                     "--action-stride", "4", "--encoder-warmup", "100", "--input-noise", "0.1",
                     "--rollout-encoder", "predicted", "--holdout-split", "policies", "--holdout-fraction", "0.3",
                     "--embedding-dropout", "0.2"]) == 0
    trained = captured[-1].training_config("PCM", 0)
    assert (trained.batch_episodes, trained.chunk_len, trained.action_stride, trained.encoder_warmup,
            trained.input_noise, trained.rollout_encoder, trained.holdout_split, trained.holdout_fraction,
            trained.embedding_dropout) == (16, 40, 4, 100, 0.1, "predicted", "policies", 0.3, 0.2)
    # the old flag names are aliases
    assert cli.main(["benchmark", "--preset", "hopper-builtin", "--horizon", "40", "--rollouts", "2"]) == 0
    assert (captured[-1].eval_max_steps, captured[-1].num_rollouts) == (40, 2)
    assert cli.main(["benchmark", "--preset", "quickstart", "--paper-size"]) == 0
    assert captured[-1].model == {}
    assert cli.main(["benchmark", "--behaviour", "random", "--targets", "zero", "random,seed=1",
                     "random,seed=2", "--methods", "PAM"]) == 0
    assert captured[-1].model == benchmark.CPU_MODEL and captured[-1].targets[0] == "zero"
    assert cli.main(["benchmark", "--preset", "hopper-zoo", "--fqe-grid", "3e-4:5", "1e-4:20"]) == 0
    assert captured[-1].fqe_grid == ((3e-4, 5), (1e-4, 20))


@pytest.mark.parametrize("bad", ["3e-4", "x:5", "3e-4:0", "0:5", "3e-4:2.5"])
def test_a_bad_fqe_candidate_is_a_one_line_error(captured, capsys, bad):
    assert cli.main(["benchmark", "--preset", "hopper-zoo", "--fqe-grid", bad]) == 2
    assert f"expected LEARNING_RATE:TARGET_UPDATE_INTERVAL such as 3e-4:5, got {bad!r}" in capsys.readouterr().err
    assert not captured


@pytest.mark.parametrize("grid", [(), ((1e-3, 2),)])
def test_fqe_in_a_tiny_run_records_its_cpu_time(tmp_path, grid):
    pytest.importorskip("d3rlpy", reason="d3rlpy not installed (extra 'fqe')")
    c = preset("hopper-builtin", episodes_per_policy=1, max_steps=15, true_value_episodes=2,
               seeds=(0,), methods=("FQE",), fqe_steps=3, fqe_grid=grid, out_dir=str(tmp_path / "run"))
    res = run_benchmark(c)
    saved = json.loads((tmp_path / "run" / "results.json").read_text())
    fits = saved["training"]["FQE"]["0"]
    # all its fits, one per target, in process CPU time beside wall (equal-CPU comparisons)
    assert fits["steps"] == 3 and fits["train_cpu_s"] > 0 and fits["train_s"] > 0
    assert set(saved["estimates"]["FQE"]["0"]) == set(saved["true_values"])
    assert len(res["summary"]["FQE"]["absolute_error"]["per_seed"]) == 1
    # one candidate (or none: the fqe_lr and fqe_target_update_interval fields) is used as given
    assert (fits["learning_rate"], fits["target_update_interval"]) == (grid or [(c.fqe_lr, c.fqe_target_update_interval)])[0]
    assert "selection" not in fits


def test_fqe_settings_chosen_per_seed_on_the_behaviour_policies(tmp_path):
    pytest.importorskip("d3rlpy", reason="d3rlpy not installed (extra 'fqe')")
    c = preset("hopper-builtin", episodes_per_policy=1, max_steps=15, true_value_episodes=2, seeds=(0, 1),
               methods=("FQE",), fqe_steps=3, fqe_grid=((1e-6, 1), (1e-3, 2)), out_dir=str(tmp_path / "run"))
    run_benchmark(c)
    saved = json.loads((tmp_path / "run" / "results.json").read_text())
    for seed in ("0", "1"):
        fits = saved["training"]["FQE"][seed]
        scores = fits["selection"]
        assert [(s["learning_rate"], s["target_update_interval"]) for s in scores] == [(1e-6, 1), (1e-3, 2)]
        best = min(scores, key=lambda s: s["absolute_error"])
        assert (fits["learning_rate"], fits["target_update_interval"]) == (
            best["learning_rate"], best["target_update_interval"])
        # scored on the behaviour policies only, never on a target
        assert all(set(s["values"]) == set(saved["dataset"]["behaviour_values_in_data"]) for s in scores)


def test_fqe_grid_needs_behaviour_policies_and_valid_candidates():
    with pytest.raises(ValueError, match="has no behaviour policies to score"):
        preset("hopper-replay", fqe_grid=((3e-4, 5), (1e-4, 5)))
    preset("hopper-replay", fqe_grid=((3e-4, 5), (1e-4, 5)), methods=("PCM", "PAM"))  # no FQE: nothing to score
    preset("hopper-replay", fqe_grid=((1e-4, 5),))  # one candidate: used as given, nothing to choose
    with pytest.raises(ValueError, match="learning_rate must be > 0"):
        preset("hopper-zoo", fqe_grid=((0.0, 5),))


def test_benchmark_without_preset_or_policies_is_a_one_line_error(captured, capsys):
    assert cli.main(["benchmark"]) == 2
    assert "--preset NAME" in capsys.readouterr().err
    assert not captured


def test_tiny_run_writes_table_json_and_plot(tmp_path):
    c = preset("hopper-builtin", episodes_per_policy=1, max_steps=15, true_value_episodes=2,
               seeds=(0, 1), methods=("PCM", "PAM"), max_updates=2, batch_episodes=2,
               model=TINY_MODEL, num_rollouts=2, out_dir=str(tmp_path / "run"))
    res = run_benchmark(c)
    out = tmp_path / "run"
    for name in ("results.json", "table.md", "estimates.png", "truth.json", "seed1/pcm.pt"):
        assert (out / name).is_file(), name
    assert not (out / "seed1" / "pcm").exists()  # training_logs=False keeps no checkpoints
    saved = json.loads((out / "results.json").read_text())
    names = list(saved["true_values"])
    assert len(names) == len(c.targets)
    for kind in ("PCM", "PAM"):
        s = res["summary"][kind]
        assert set(s["absolute_error"]) >= {"mean", "seed_std", "bootstrap_std", "per_seed"}
        assert len(s["absolute_error"]["per_seed"]) == 2
        # training cost is kept as process CPU time beside wall time (equal-CPU comparisons)
        assert all(t["train_cpu_s"] > 0 and t["train_s"] > 0 for t in saved["training"][kind].values())
        assert s["absolute_error"]["mean"] == pytest.approx(
            sum(saved["metrics"][kind][str(k)]["absolute_error"] for k in (0, 1)) / 2)
        for seed in ("0", "1"):
            for n in names:
                detail = saved["estimate_details"][kind][seed][n]
                assert detail["value"] == saved["estimates"][kind][seed][n] and len(detail["returns"]) == 2
    table = (out / "table.md").read_text()
    assert "| PCM |" in table and names[0] in table and "mean ± std over seeds" in table
    # every estimate says how far its imagined states are from the data, beside the data's own
    data = TrajectoryDataset.load(out / "data")
    support = StateSupport.from_dataset(data)
    assert saved["dataset"]["heldout_support_distance"] == pytest.approx(support.heldout_distance())
    by_policy = support.heldout_policy_distances()  # and each behaviour policy's, by its name
    assert saved["dataset"]["heldout_policy_support_distances"] == pytest.approx(
        {data.policy_names[p]: d for p, d in by_policy.items()})
    model = PolicyConditionedWorldModel.load(out / "seed1" / "pam.pt")
    again = evaluate(model, make_policies(c.targets, c.env_id), num_rollouts=2, max_steps=c.eval_steps, seed=1,
                     initial_observations=data, env_id=c.env_id, progress=False, support=support)
    for n in names:
        assert saved["estimate_details"]["PAM"]["1"][n]["support_distance"] == pytest.approx(again[n].support_distance)
    assert "| policy | PCM support | PAM support |" in table
    assert f"a held-out behaviour policy's: {statistics.median(by_policy.values()):.2f}" in table
    # a second run with the same data settings reuses the dataset and the true values
    again = run_benchmark(dataclasses.replace(c, seeds=(0,), methods=("PAM",), training_logs=True))
    assert again["true_values"] == saved["true_values"]
    assert (out / "seed0" / "pam" / "last.pt").is_file()
    single = (out / "table.md").read_text()  # one seed: estimates with their own stderr
    assert single.splitlines()[0] == "| policy | true value | PAM estimate |"
    # one seed (as in the quickstart) has no std over seeds: strict JSON says null, never a bare NaN
    assert math.isnan(again["summary"]["PAM"]["absolute_error"]["seed_std"])
    saved = _strict_json(out / "results.json")
    assert saved["summary"]["PAM"]["absolute_error"]["seed_std"] is None
    assert saved["config"]["num_rollouts"] == c.num_rollouts and saved["config"]["seeds"] == [0]
    for name in ("truth.json", "data_settings.json"):
        _strict_json(out / name)


def test_tiny_ensemble_run_reports_coverage_against_the_true_values(tmp_path):
    c = preset("hopper-builtin", episodes_per_policy=1, max_steps=15, true_value_episodes=2,
               seeds=(0, 1), methods=("PCM", "PAM"), max_updates=2, batch_episodes=2,
               model=TINY_MODEL, num_rollouts=2, out_dir=str(tmp_path / "run"), ensemble_size=3,
               bootstrap=True)
    res = run_benchmark(c)
    truth = [res["true_values"][n]["value"] for n in res["true_values"]]
    for kind in ("PCM", "PAM"):
        cal = res["summary"][kind]["calibration"]
        per_seed = []
        for seed in (0, 1):
            details = [res["estimate_details"][kind][seed][n] for n in res["true_values"]]
            # the default: the members' mean each step, one rollout per start; members' own for the interval
            assert all(len(d["member_values"]) == 3 and len(d["returns"]) == 2 for d in details)
            inside = [d["total_low"] <= v <= d["total_high"] for d, v in zip(details, truth)]
            per_seed.append(sum(inside) / len(inside))
        assert cal["coverage_per_seed"] == pytest.approx(per_seed)
        assert 0.0 <= cal["member_absolute_error"] and -1.0 <= cal["member_error_correlation"] <= 1.0
    assert (tmp_path / "run" / "intervals.png").is_file()
    assert "total interval" in (tmp_path / "run" / "table.md").read_text()
    assert PolicyConditionedWorldModel.load(tmp_path / "run" / "seed0" / "pcm.pt").ensemble_size == 3
    # one member per rollout: every member rolls out from each start, the estimate evaluate() gives
    each_run = tmp_path / "trajectory"
    res = run_benchmark(dataclasses.replace(c, member_sampling="trajectory", seeds=(0,), methods=("PAM",),
                                            out_dir=str(each_run), reuse_dir=str(tmp_path / "run")))
    details = res["estimate_details"]["PAM"][0]
    assert all(len(d["member_values"]) == 3 and len(d["returns"]) == 3 * 2 for d in details.values())
    dataset = TrajectoryDataset.load(tmp_path / "run" / "data")
    expected = evaluate(PolicyConditionedWorldModel.load(each_run / "seed0" / "pam.pt"),
                        make_policies(c.targets, c.env_id), num_rollouts=2, max_steps=c.eval_steps,
                        gamma=c.gamma, initial_observations=dataset, env_id=c.env_id,
                        member_sampling="trajectory", progress=False)
    assert [d["value"] for d in details.values()] == pytest.approx([e.value for e in expected.values()], rel=1e-5)
