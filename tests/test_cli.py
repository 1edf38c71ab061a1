"""The torchrl-pcm command line, run in-process as a user would run it."""

from __future__ import annotations

import json
import statistics

import pytest
import torch
from tensordict import TensorDict

from torchrl_pcm.cli import build_parser, main
from torchrl_pcm.world_model import PolicyConditionedWorldModel

TINY_TRAIN = ["--max-updates", "30", "--batch-episodes", "4", "--chunk-len", "20", "--eval-every", "10",
              "--quiet", "--logger", "none"]


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "data"
    assert main(["collect", "--env", "Hopper-v5", "--policy", "builtin:hopper_ars_010",
                 "--policy", "random@rand", "--episodes", "3", "--max-steps", "60", "--out", str(out),
                 "--quiet"]) == 0
    return out


def test_every_flag_is_documented():
    parser = build_parser()
    subparsers = next(a for a in parser._actions if a.dest == "command").choices
    assert {"collect", "true-value", "train", "quickstart"} <= set(subparsers)
    for name, sub in subparsers.items():
        for action in sub._actions:
            assert action.help, f"{name} {action.option_strings} has no help text"


def test_one_name_per_concept_old_flags_are_aliases():
    from torchrl_pcm.keys import DEFAULT_GAMMA

    parser = build_parser()
    for command in ("evaluate", "select"):
        base = [command, "--model", "m.pt", "--policy", "zero"]
        new = parser.parse_args([*base, "--num-rollouts", "3", "--max-steps", "7"])
        old = parser.parse_args([*base, "--rollouts", "3", "--horizon", "7"])
        assert (new.num_rollouts, new.max_steps) == (old.num_rollouts, old.max_steps) == (3, 7)
        assert parser.parse_args(base).gamma == DEFAULT_GAMMA
    assert parser.parse_args(["true-value", "--env", "E", "--policy", "zero"]).gamma == DEFAULT_GAMMA
    assert parser.parse_args(["train", "--data", "d", "--out", "m.pt", "--checkpoint-every", "0"]).checkpoint_every == 0


def test_collect_then_train_pcm_and_pam(dataset_dir, tmp_path):
    from torchrl_pcm.data import TrajectoryDataset

    ds = TrajectoryDataset.load(dataset_dir)
    assert ds.num_episodes == 6 and ds.policy_names == ["hopper_ars_010", "rand"]
    for flag, conditioned in (([], True), (["--pam"], False)):
        out = tmp_path / f"model{len(flag)}.pt"
        assert main(["train", "--data", str(dataset_dir), "--out", str(out), *flag, *TINY_TRAIN]) == 0
        model = PolicyConditionedWorldModel.load(out).eval()
        assert model.policy_conditioned is conditioned and model.env_id == "Hopper-v5"
        obs = model.initial_observations[:2]

        def predict(m, obs=obs):
            td = TensorDict({"observation": obs, "action": torch.zeros(2, 3)}, [2])
            if m.policy_conditioned:
                td.set("pcm", m.initial_state((2,)))
            return m(td)["next"]

        pred = predict(model)
        assert torch.isfinite(pred["observation"]).all() and torch.isfinite(pred["reward"]).all()
        again = PolicyConditionedWorldModel.load(model.save(tmp_path / "again.pt")).eval()
        torch.testing.assert_close(predict(again)["observation"], pred["observation"], rtol=0, atol=0)
        assert (tmp_path / f"model{len(flag)}" / "last.pt").exists()


def test_collect_replay_writes_a_loadable_dataset(tmp_path, capsys):
    from torchrl_pcm.data import TrajectoryDataset

    out = tmp_path / "replay"
    args = ["collect-replay", "--env", "Swimmer-v5", "--iterations", "2", "--directions", "2", "--max-steps", "30",
            "--record-every", "2", "--seed", "1", "--out", str(out), "--quiet"]
    assert main(args) == 0
    assert "(4 policies) saved to" in capsys.readouterr().out
    ds = TrajectoryDataset.load(out)
    assert ds.num_episodes == 4 and ds.info.source == "training_run" and ds.info.env_id == "Swimmer-v5"
    assert ds.policy_names == ["ars_000_0+", "ars_000_0-", "ars_000_1+", "ars_000_1-"]
    assert ds.info.extra["record_every"] == 2 and ds.info.extra["settings"]["top"] == 1
    assert main(args) == 2  # a non-empty --out without --overwrite: refused before any work
    assert "--overwrite" in capsys.readouterr().err
    assert main(args + ["--overwrite", "--top", "3"]) == 2  # top > directions: one line
    assert "top <= directions" in capsys.readouterr().err
    assert main(args + ["--overwrite", "--hidden", "8"]) == 2  # a SAC setting on an ARS run
    assert "--hidden: SAC settings, not used by --algorithm ars" in capsys.readouterr().err


def test_collect_replay_records_a_sac_run(tmp_path, capsys):
    from torchrl_pcm.data import TrajectoryDataset

    out = tmp_path / "sac"
    args = ["collect-replay", "--env", "Pendulum-v1", "--algorithm", "sac", "--steps", "2000", "--random-steps", "1000",
            "--hidden", "8", "--max-steps", "400", "--out", str(out), "--quiet"]
    assert main(args) == 0
    assert "(10 policies) saved to" in capsys.readouterr().out  # Pendulum-v1's own limit: 200 steps
    ds = TrajectoryDataset.load(out)
    assert ds.info.extra["algorithm"] == "SAC" and ds.info.extra["settings"]["hidden"] == 8
    assert len(ds) == 2000 and ds.info.extra["start_step"] == list(range(0, 2000, 200))
    assert main(args + ["--overwrite", "--iterations", "3"]) == 2
    assert "--iterations: ARS settings, not used by --algorithm sac" in capsys.readouterr().err


def test_train_resume_continues_the_run(dataset_dir, tmp_path):
    out = tmp_path / "m.pt"
    assert main(["train", "--data", str(dataset_dir), "--out", str(out), *TINY_TRAIN]) == 0
    args = ["train", "--data", str(dataset_dir), "--out", str(out), "--resume", str(tmp_path / "m" / "last.pt"),
            "--max-updates", "40", "--quiet", "--logger", "none"]
    assert main(args) == 0
    payload = torch.load(tmp_path / "m" / "last.pt", weights_only=True)
    assert payload["updates"] == 40


def test_train_takes_the_batch_composition_schedule_and_loss_horizon(dataset_dir, tmp_path):
    out = tmp_path / "m.pt"
    assert main(["train", "--data", str(dataset_dir), "--out", str(out), *TINY_TRAIN,
                 "--batch-composition", "streams", "--lr-schedule", "cosine", "--rollout-steps", "3",
                 "--rollout-stride", "2", "--action-stride", "3", "--encoder-warmup", "10",
                 "--input-noise", "0.05", "--rollout-encoder", "predicted", "--holdout-split", "latest",
                 "--holdout-fraction", "0.25", "--embedding-dropout", "0.3"]) == 0
    payload = torch.load(tmp_path / "m" / "last.pt", weights_only=True)
    config = payload["trainer_config"]
    assert (config["batch_composition"], config["lr_schedule"], config["rollout_steps"],
            config["rollout_stride"], config["action_stride"], config["encoder_warmup"],
            config["input_noise"], config["rollout_encoder"], config["holdout_split"], config["holdout_fraction"],
            config["embedding_dropout"]) == ("streams", "cosine", 3, 2, 3, 10, 0.05, "predicted", "latest", 0.25, 0.3)
    assert payload["t0"].shape == (config["batch_episodes"],)  # one position per stream


def test_train_and_benchmark_pass_on_every_flag_of_the_batch_group():
    import argparse

    from torchrl_pcm.cli import commands, parser

    group = argparse.ArgumentParser()
    parser._add_batch_args(group)
    flags = vars(group.parse_args([]))
    assert set(commands._batch_flags(argparse.Namespace(**flags))) == set(flags)


def test_true_value_writes_json(tmp_path):
    out = tmp_path / "truth.json"
    assert main(["true-value", "--env", "Hopper-v5", "--policy", "zero", "--episodes", "2",
                 "--max-steps", "30", "--json", str(out), "--quiet"]) == 0
    payload = json.loads(out.read_text())
    assert set(payload) == {"zero"}
    assert {"value", "stderr", "ci_low", "ci_high", "returns"} <= set(payload["zero"])
    assert len(payload["zero"]["returns"]) == 2


def test_errors_name_the_problem(dataset_dir, tmp_path, capsys):
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"garbage")
    assert main(["train", "--data", str(dataset_dir), "--out", str(tmp_path / "x.pt"),
                 "--resume", str(corrupt), "--quiet"]) == 2
    assert "corrupt.pt" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "x.pt"), "--quiet"]) == 2
    assert "nope" in capsys.readouterr().err
    assert main(["collect", "--env", "Hopper-v5", "--policy", "builtin:no_such_policy", "--out",
                 str(tmp_path / "d"), "--quiet"]) == 2
    assert "no_such_policy" in capsys.readouterr().err
    # an existing dataset is never overwritten without --overwrite
    assert main(["collect", "--env", "Hopper-v5", "--policy", "zero", "--episodes", "1", "--max-steps", "5",
                 "--out", str(dataset_dir), "--quiet"]) == 2
    assert str(dataset_dir) in capsys.readouterr().err


@pytest.fixture(scope="module")
def model_file(dataset_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli-model") / "pcm.pt"
    assert main(["train", "--data", str(dataset_dir), "--out", str(out), *TINY_TRAIN]) == 0
    return out


def test_evaluate_writes_the_documented_json_fields(model_file, tmp_path):
    out = tmp_path / "ope.json"
    assert main(["evaluate", "--model", str(model_file), "--policy", "builtin:hopper_ars_040",
                 "--policy", "zero", "--num-rollouts", "3", "--max-steps", "20", "--json", str(out), "--quiet"]) == 0
    payload = json.loads(out.read_text())
    assert set(payload) == {"hopper_ars_040", "zero"}
    for entry in payload.values():
        assert {"name", "value", "stderr", "ci_low", "ci_high"} <= set(entry)
        assert entry["ci_low"] <= entry["value"] <= entry["ci_high"]
        assert len(entry["returns"]) == 3 and max(entry["lengths"]) <= 20


def test_evaluate_support_reports_how_far_the_imagined_states_are_from_the_data(dataset_dir, model_file, tmp_path,
                                                                                 capsys):
    from torchrl_pcm.data import TrajectoryDataset
    from torchrl_pcm.evaluation import StateSupport, evaluate
    from torchrl_pcm.policies import make_policy
    from torchrl_pcm.world_model import PolicyConditionedWorldModel

    out = tmp_path / "ope.json"
    flags = ["--policy", "zero", "--num-rollouts", "3", "--max-steps", "20", "--quiet"]
    assert main(["evaluate", "--model", str(model_file), "--data", str(dataset_dir), "--support", "--json", str(out),
                 *flags]) == 0
    printed = capsys.readouterr().out
    assert "| support |" in printed and "held-out episodes lie" in printed
    data = TrajectoryDataset.load(dataset_dir)
    support = StateSupport.from_dataset(data)
    direct = evaluate(PolicyConditionedWorldModel.load(model_file), dict([make_policy("zero", "Hopper-v5")]),
                      num_rollouts=3, max_steps=20, initial_observations=data, progress=False, support=support)
    assert json.loads(out.read_text())["zero"]["support_distance"] == pytest.approx(direct["zero"].support_distance)
    assert f"lie {support.heldout_distance():.2f} from the rest" in printed
    by_policy = support.heldout_policy_distances()
    assert len(by_policy) == support.policy_count > 1
    assert f"policies' states (median) {statistics.median(by_policy.values()):.2f} from the other" in printed
    assert main(["evaluate", "--model", str(model_file), "--support", *flags]) == 2
    assert "--support measures against the training data: pass --data DIR" in capsys.readouterr().err


def test_select_ranks_and_reports_metrics_with_true_values(model_file, tmp_path, capsys):
    truth = tmp_path / "truth.json"
    truth.write_text(json.dumps({"a": {"value": 1.0}, "b": {"value": 5.0}, "c": 3.0}))
    out = tmp_path / "sel.json"
    assert main(["select", "--model", str(model_file), "--policy", "builtin:hopper_ars_040@a",
                 "--policy", "zero@b", "--policy", "random@c", "--rollouts", "2", "--horizon", "10",  # old names
                 "--true-values", str(truth), "--json", str(out), "--quiet"]) == 0
    payload = json.loads(out.read_text())
    values = [entry["value"] for entry in payload["ranking"]]
    assert values == sorted(values, reverse=True)
    assert payload["best"] == payload["ranking"][0]["name"]
    assert "regret@1" in payload["metrics"]
    assert f"selected: {payload['best']}" in capsys.readouterr().out
    truth.write_text(json.dumps({"a": 1.0}))
    assert main(["select", "--model", str(model_file), "--policy", "zero@b", "--num-rollouts", "2",
                 "--max-steps", "5", "--true-values", str(truth), "--quiet"]) == 2
    assert "no true value for ['b']" in capsys.readouterr().err


def test_mpc_runs_a_few_real_steps_with_tiny_settings(model_file, tmp_path):
    out = tmp_path / "mpc.json"
    assert main(["mpc", "--model", f"PCM={model_file}", "--env", "Hopper-v5", "--episodes", "1",
                 "--steps", "3", "--horizon", "3", "--candidates", "8", "--elites", "2",
                 "--iterations", "2", "--no-regret", "--no-true", "--json", str(out), "--quiet"]) == 0
    payload = json.loads(out.read_text())
    assert "PCM" in json.dumps(payload)


def test_an_ensemble_trained_from_the_cli_reports_epistemic_intervals(dataset_dir, tmp_path, capsys):
    model = tmp_path / "ens.pt"
    assert main(["train", "--data", str(dataset_dir), "--out", str(model), *TINY_TRAIN,
                 "--ensemble-size", "3", "--bootstrap", "--num-elites", "2"]) == 0
    assert "ensemble of 3" in capsys.readouterr().out
    assert PolicyConditionedWorldModel.load(model).ensemble_size == 2  # the elites
    out = tmp_path / "ope.json"
    assert main(["evaluate", "--model", str(model), "--policy", "builtin:hopper_ars_040", "--policy", "zero",
                 "--num-rollouts", "3", "--max-steps", "20", "--json", str(out), "--quiet"]) == 0
    # the default: the members' mean prediction each step (one rollout per start), its interval
    # from every member's own rollouts
    for entry in json.loads(out.read_text()).values():
        assert len(entry["member_values"]) == 2 and len(entry["returns"]) == 3
        assert entry["total_low"] < entry["value"] < entry["total_high"] and entry["disagreement"] >= 0
    assert main(["select", "--model", str(model), "--policy", "builtin:hopper_ars_040", "--policy", "zero",
                 "--num-rollouts", "3", "--max-steps", "20", "--rank-by", "lcb", "--quiet"]) == 0
    assert "disagreement" in capsys.readouterr().out
    # one member per rollout: every member rolls out from each start, the values evaluate() gives
    out = tmp_path / "ope-each.json"
    assert main(["evaluate", "--model", str(model), "--policy", "zero", "--num-rollouts", "3", "--max-steps", "20",
                 "--member-sampling", "trajectory", "--json", str(out), "--quiet"]) == 0
    entry = json.loads(out.read_text())["zero"]
    assert len(entry["returns"]) == 2 * 3 and len(entry["member_values"]) == 2
    assert entry["epistemic_low"] <= entry["value"] <= entry["epistemic_high"]
    from torchrl_pcm.evaluation import evaluate
    from torchrl_pcm.policies.spec import make_policy

    expected = evaluate(PolicyConditionedWorldModel.load(model), dict([make_policy("zero", "Hopper-v5")]),
                        num_rollouts=3, max_steps=20, member_sampling="trajectory", progress=False)["zero"]
    assert entry["value"] == pytest.approx(expected.value, rel=1e-5)


def test_models_of_several_seeds_evaluate_as_one_ensemble(dataset_dir, model_file, tmp_path, capsys):
    other = tmp_path / "seed1.pt"
    assert main(["train", "--data", str(dataset_dir), "--out", str(other), *TINY_TRAIN, "--seed", "1"]) == 0
    common = ["--policy", "zero", "--num-rollouts", "3", "--max-steps", "20", "--quiet"]
    each = []
    for path in (model_file, other):
        out = tmp_path / f"{path.stem}.json"
        assert main(["evaluate", "--model", str(path), *common, "--json", str(out)]) == 0
        each.append(json.loads(out.read_text())["zero"]["value"])
    out = tmp_path / "both.json"
    assert main(["evaluate", "--model", str(model_file), str(other), *common,
                 "--member-sampling", "trajectory", "--json", str(out)]) == 0
    entry = json.loads(out.read_text())["zero"]
    assert entry["member_values"] == pytest.approx(each, rel=1e-5, abs=1e-4)
    assert entry["total_low"] < entry["value"] < entry["total_high"]
    # a model of other data cannot join: its statistics differ, and the message names the files
    data2 = tmp_path / "data2"
    assert main(["collect", "--env", "Hopper-v5", "--policy", "random", "--episodes", "2", "--max-steps", "15",
                 "--out", str(data2), "--quiet"]) == 0
    stranger = tmp_path / "stranger.pt"
    assert main(["train", "--data", str(data2), "--out", str(stranger), *TINY_TRAIN]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--model", str(model_file), str(stranger), *common]) == 2
    err = capsys.readouterr().err
    assert "stranger.pt" in err and "other data" in err
