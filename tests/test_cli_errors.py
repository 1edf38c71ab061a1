"""Every user error on the command line is one line naming the problem, with exit status 2
(Ctrl-C: status 130), as docs/cli.md promises; genuine bugs keep their traceback.

docs/reliability.md lists these cases with the test behind each.
"""

from __future__ import annotations

import errno
import importlib
import json
import math
import os
from pathlib import Path

import pytest

from torchrl_pcm.cli import main

TINY_TRAIN = ["--max-updates", "20", "--batch-episodes", "4", "--chunk-len", "20", "--eval-every", "10",
              "--quiet", "--logger", "none"]
FAST_TRUTH = ["true-value", "--env", "Hopper-v5", "--episodes", "1", "--max-steps", "5", "--quiet"]


def one_error_line(capsys) -> str:
    """The single non-empty line the command wrote to stderr."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got:\n{err}"
    assert "Traceback" not in err
    return lines[0]


def strict_json(path: Path):
    """json.loads that rejects NaN/Infinity, as jq and JavaScript do."""
    def reject(constant):
        raise AssertionError(f"{path} holds a bare {constant}, which is not JSON")

    return json.loads(path.read_text(), parse_constant=reject)


def rand_pt(tmp_path: Path) -> Path:
    path = tmp_path / "random.pt"
    path.write_bytes(os.urandom(4096))
    return path


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli-errors") / "data"
    assert main(["collect", "--env", "Hopper-v5", "--policy", "builtin:hopper_ars_010", "--policy", "random",
                 "--episodes", "2", "--max-steps", "40", "--out", str(out), "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def model_file(dataset_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli-errors-model") / "pcm.pt"
    assert main(["train", "--data", str(dataset_dir), "--out", str(out), *TINY_TRAIN]) == 0
    return out


# ---------------------------------------------------------------------------- bad input files
@pytest.mark.parametrize("text, expect", [
    ('{"a": 1.0,', "not valid JSON"),
    ("[1.0, 2.0]", "got a list"),
    ('{"a": "high"}', "must be a number"),
    ('{"a": {"mean": 1.0}}', "must be a number"),
    ('{"a": null}', "must be a number"),
], ids=["malformed", "list", "string", "no-value-key", "null"])
def test_a_bad_true_values_file_is_named(model_file, tmp_path, capsys, text, expect):
    truth = tmp_path / "truth.json"
    truth.write_text(text)
    assert main(["select", "--model", str(model_file), "--policy", "zero@a", "--rollouts", "1",
                 "--horizon", "3", "--true-values", str(truth), "--quiet"]) == 2
    line = one_error_line(capsys)
    assert str(truth) in line and expect in line


def test_a_pt_file_of_random_bytes_is_one_line(dataset_dir, model_file, tmp_path, capsys):
    bad = rand_pt(tmp_path)
    assert main([*FAST_TRUTH, "--policy", str(bad)]) == 2  # as a policy (torch.save'd module)
    assert str(bad) in one_error_line(capsys)
    assert main(["evaluate", "--model", str(bad), "--policy", "zero", "--quiet"]) == 2  # as a model
    assert str(bad) in one_error_line(capsys)
    assert main(["train", "--data", str(dataset_dir), "--out", str(tmp_path / "m.pt"),  # as a checkpoint
                 "--resume", str(bad), "--quiet", "--logger", "none"]) == 2
    assert str(bad) in one_error_line(capsys)


def test_an_empty_pt_policy_file_is_one_line(tmp_path, capsys):
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    assert main([*FAST_TRUTH, "--policy", str(empty)]) == 2
    assert str(empty) in one_error_line(capsys)


# ---------------------------------------------------------------------------- bad arguments
def test_duplicate_policy_names(capsys):
    assert main([*FAST_TRUTH, "--policy", "zero", "--policy", "random@zero"]) == 2
    line = one_error_line(capsys)
    assert "'zero'" in line and "@NAME" in line
    assert main([*FAST_TRUTH, "--policy", "zero", "--policy", "zero"]) == 2
    assert "given twice" in one_error_line(capsys)


@pytest.mark.parametrize("gamma", ["1.5", "-0.1", "nan", "high"])
def test_true_value_validates_gamma_like_evaluate(gamma, capsys):
    assert main([*FAST_TRUTH, "--policy", "zero", "--gamma", gamma]) == 2
    line = one_error_line(capsys)
    assert "--gamma" in line and "[0, 1]" in line


def test_evaluate_rejects_a_bad_gamma_too(model_file, capsys):
    assert main(["evaluate", "--model", str(model_file), "--policy", "zero", "--gamma", "2", "--quiet"]) == 2
    assert "--gamma" in one_error_line(capsys)


def test_argparse_errors_are_one_line(capsys):
    assert main(["train", "--data", "somewhere"]) == 2
    line = one_error_line(capsys)
    assert line.startswith("torchrl-pcm train: error:") and "--out" in line
    assert main([*FAST_TRUTH, "--policy", "zero", "--episodes", "0"]) == 2
    assert "--episodes" in one_error_line(capsys)


# ---------------------------------------------------------------------------- outputs
def test_out_that_is_a_directory_is_refused_before_training(dataset_dir, tmp_path, capsys, monkeypatch):
    from torchrl_pcm.data import TrajectoryDataset

    def no_work(*args, **kwargs):
        raise AssertionError("the dataset was loaded: --out was not checked first")

    monkeypatch.setattr(TrajectoryDataset, "load", staticmethod(no_work))
    out = tmp_path / "models"
    out.mkdir()
    assert main(["train", "--data", str(dataset_dir), "--out", str(out), *TINY_TRAIN]) == 2
    line = one_error_line(capsys)
    assert str(out) in line and "directory" in line


@pytest.mark.parametrize("command", ["train", "benchmark"])
def test_a_holdout_fraction_outside_0_1_is_named(command, dataset_dir, tmp_path, capsys):
    args = (["train", "--data", str(dataset_dir), "--out", str(tmp_path / "m.pt"), *TINY_TRAIN] if command == "train"
            else ["benchmark", "--preset", "hopper-builtin", "--out", str(tmp_path / "b")])
    assert main([*args, "--holdout-fraction", "1.5"]) == 2
    assert "holdout_fraction must be in (0, 1), got 1.5" in one_error_line(capsys)
    assert not (tmp_path / "m.pt").exists() and not (tmp_path / "b").exists()


def test_json_that_is_a_directory_is_refused_before_the_work(tmp_path, capsys, monkeypatch):
    tv = importlib.import_module("torchrl_pcm.evaluation.true_value")  # the package re-exports the function

    def no_work(*args, **kwargs):
        raise AssertionError("ran the policy before checking --json")

    monkeypatch.setattr(tv, "true_value", no_work)
    assert main([*FAST_TRUTH, "--policy", "zero", "--json", str(tmp_path)]) == 2
    assert str(tmp_path) in one_error_line(capsys)


def test_collect_out_is_checked_before_collecting(dataset_dir, tmp_path, capsys, monkeypatch):
    import torchrl_pcm.data as data

    def no_work(*args, **kwargs):
        raise AssertionError("collected before checking --out")

    monkeypatch.setattr(data, "collect", no_work)
    args = ["collect", "--env", "Hopper-v5", "--policy", "zero", "--episodes", "1", "--max-steps", "5", "--quiet"]
    assert main([*args, "--out", str(dataset_dir)]) == 2  # an existing dataset
    assert "--overwrite" in one_error_line(capsys)
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert main([*args, "--out", str(a_file)]) == 2
    assert str(a_file) in one_error_line(capsys)


def test_full_disk_writing_json_is_one_line(tmp_path, capsys, monkeypatch):
    def full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Path, "write_text", full)
    out = tmp_path / "truth.json"
    assert main([*FAST_TRUTH, "--policy", "zero", "--json", str(out)]) == 2
    line = one_error_line(capsys)
    assert str(out) in line and "No space left on device" in line
    assert list(tmp_path.iterdir()) == []  # no partial or temporary file left behind


def test_full_disk_writing_the_model_is_one_line(dataset_dir, tmp_path, capsys, monkeypatch):
    from torchrl_pcm.world_model import PolicyConditionedWorldModel

    out = tmp_path / "pcm.pt"
    save = PolicyConditionedWorldModel.save

    def full(self, path, *args, **kwargs):  # the disk fills up when the model file is written
        if Path(path) == out:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as torch.save to an open file
        return save(self, path, *args, **kwargs)

    monkeypatch.setattr(PolicyConditionedWorldModel, "save", full)
    assert main(["train", "--data", str(dataset_dir), "--out", str(out), *TINY_TRAIN]) == 2
    line = one_error_line(capsys)
    assert str(out) in line and "No space left on device" in line


def test_json_outputs_are_strict_json(model_file, tmp_path):
    out = tmp_path / "truth.json"
    assert main([*FAST_TRUTH, "--policy", "zero", "--json", str(out)]) == 0
    assert math.isfinite(strict_json(out)["zero"]["value"])
    # --no-regret leaves the regret undefined: null, not a bare NaN
    out = tmp_path / "mpc.json"
    assert main(["mpc", "--model", f"PCM={model_file}", "--env", "Hopper-v5", "--steps", "2", "--horizon", "2",
                 "--candidates", "4", "--elites", "2", "--iterations", "1", "--no-regret", "--no-true",
                 "--json", str(out), "--quiet"]) == 0
    assert "null" in out.read_text() and strict_json(out)


def test_json_outputs_follow_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        out = tmp_path / "truth.json"
        assert main([*FAST_TRUTH, "--policy", "zero", "--json", str(out)]) == 0
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o640


def test_model_files_follow_the_umask(dataset_dir, tmp_path):
    old = os.umask(0o027)
    try:
        out = tmp_path / "pcm.pt"
        assert main(["train", "--data", str(dataset_dir), "--out", str(out), *TINY_TRAIN]) == 0
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o640


def test_dataset_directories_follow_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        out = tmp_path / "data"
        assert main(["collect", "--env", "Hopper-v5", "--policy", "zero", "--episodes", "1", "--max-steps", "5",
                     "--out", str(out), "--quiet"]) == 0
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o750


# ---------------------------------------------------------------------------- Ctrl-C, bugs, --debug
def _trainer_class():
    from torchrl_pcm import training

    return getattr(training, "WorldModelTrainer", None) or training.Trainer


def _run_catching_ctrl_c(argv):
    try:
        return main(argv)
    except KeyboardInterrupt:  # escaping would stop the whole pytest session
        pytest.fail("KeyboardInterrupt escaped torchrl-pcm's main()")


def test_ctrl_c_during_train_is_one_line_and_status_130(dataset_dir, tmp_path, capsys, monkeypatch):
    def interrupted(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(_trainer_class(), "fit", interrupted)
    argv = ["train", "--data", str(dataset_dir), "--out", str(tmp_path / "pcm.pt"), *TINY_TRAIN]
    assert _run_catching_ctrl_c(argv) == 130
    assert "interrupted" in one_error_line(capsys)
    assert not (tmp_path / "pcm.pt").exists()


def test_ctrl_c_after_a_checkpoint_says_how_to_resume(dataset_dir, tmp_path, capsys, monkeypatch):
    def interrupted(self, *args, **kwargs):
        (tmp_path / "pcm").mkdir(exist_ok=True)
        (tmp_path / "pcm" / "last.pt").write_bytes(b"checkpoint")
        raise KeyboardInterrupt

    monkeypatch.setattr(_trainer_class(), "fit", interrupted)
    argv = ["train", "--data", str(dataset_dir), "--out", str(tmp_path / "pcm.pt"), *TINY_TRAIN]
    assert _run_catching_ctrl_c(argv) == 130
    line = one_error_line(capsys)
    assert f"--resume {tmp_path / 'pcm' / 'last.pt'}" in line


def test_debug_shows_the_traceback(monkeypatch):
    with pytest.raises(ValueError, match="two policies"):
        main(["--debug", *FAST_TRUTH, "--policy", "zero", "--policy", "zero"])
    monkeypatch.setenv("TORCHRL_PCM_DEBUG", "1")
    with pytest.raises(ValueError, match="two policies"):
        main([*FAST_TRUTH, "--policy", "zero", "--policy", "zero"])


def test_a_bug_is_not_swallowed(monkeypatch):
    tv = importlib.import_module("torchrl_pcm.evaluation.true_value")  # the package re-exports the function

    def bug(*args, **kwargs):
        return 1 / 0

    monkeypatch.setattr(tv, "true_value", bug)
    with pytest.raises(ZeroDivisionError):
        main([*FAST_TRUTH, "--policy", "zero"])


# ---------------------------------------------------------------------------- policy specs
def test_at_name_is_taken_whole(tmp_path):
    out = tmp_path / "truth.json"
    assert main([*FAST_TRUTH, "--policy", "builtin:hopper_ars_010+gauss=0.3@ars+gauss=0.3",
                 "--json", str(out)]) == 0
    assert list(strict_json(out)) == ["ars+gauss=0.3"]


# ---------------------------------------------------------------------------- model vs env
@pytest.mark.parametrize("env", ["Walker2d-v5", "HalfCheetah-v5"])
def test_evaluate_with_an_env_the_model_was_not_trained_on_is_one_line(model_file, env, capsys):
    # the Hopper model records its task: another --env is refused, naming both
    assert main(["evaluate", "--model", str(model_file), "--env", env, "--policy", "zero",
                 "--rollouts", "1", "--horizon", "2", "--quiet"]) == 2
    line = one_error_line(capsys)
    assert "Hopper-v5" in line and env in line


def test_mpc_with_a_model_of_other_dimensions_is_one_line(model_file, capsys):
    assert main(["mpc", "--model", f"PCM={model_file}", "--env", "HalfCheetah-v5", "--steps", "1",
                 "--horizon", "2", "--candidates", "4", "--elites", "2", "--iterations", "1",
                 "--no-regret", "--no-true", "--quiet"]) == 2
    line = one_error_line(capsys)
    assert "Hopper-v5" in line and "HalfCheetah-v5" in line
