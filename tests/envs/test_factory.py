"""make_env and env_action_bounds: the package's real environments."""

from __future__ import annotations

import pytest
import torch

from torchrl_pcm.envs.factory import env_action_bounds, make_env

ENV = "Hopper-v5"


def test_make_env_float32():
    env = make_env(ENV)
    td = env.reset()
    assert td["observation"].dtype == torch.float32 and env.batch_size == torch.Size([])
    env3 = make_env(ENV, num_envs=3, seed=0)
    assert env3.reset()["observation"].shape == (3, 11)
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        make_env(ENV, num_envs=0)


def test_env_action_bounds():
    assert env_action_bounds("Pendulum-v1") == ([-2.0], [2.0])
    with pytest.raises(ValueError, match="No-Such-Env-v0"):
        env_action_bounds("No-Such-Env-v0")


# ---------------------------------------------------------------------------- no legacy gym
_REPO = __import__("pathlib").Path(__file__).resolve().parents[2]


def _run(args):
    import subprocess
    import sys

    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=str(_REPO), timeout=300)


def test_building_envs_never_imports_legacy_gym():
    # d3rlpy pulls in the legacy `gym`, whose import prints "Gym has been unmaintained ...";
    # building the package's envs (single and batched) must not import it
    code = (
        "import sys\n"
        "from torchrl_pcm.envs.factory import make_env\n"
        "env = make_env('Hopper-v5'); env.set_seed(0); env.rollout(3)\n"
        "env = make_env('Hopper-v5', num_envs=2, seed=0); env.rollout(3)\n"
        "print('legacy gym imported:', 'gym' in sys.modules)\n"
    )
    _assert_no_gym(_run(["-c", code]))


def _assert_no_gym(out, imported_line=True):
    assert out.returncode == 0, out.stderr
    if imported_line:
        assert "legacy gym imported: False" in out.stdout
    assert "unmaintained" not in (out.stdout + out.stderr).lower()


def test_a_command_prints_no_gym_banner():
    code = (
        "import sys\n"
        "from torchrl_pcm.cli import main\n"
        "rc = main(['true-value', '--env', 'Hopper-v5', '--policy', 'builtin:hopper_ars_010',\n"
        "           '--episodes', '1', '--max-steps', '5', '--quiet'])\n"
        "print('legacy gym imported:', 'gym' in sys.modules)\n"
        "sys.exit(rc)\n"
    )
    _assert_no_gym(_run(["-c", code]))
    # the console command as a user types it
    out = _run(["-m", "torchrl_pcm.cli", "true-value", "--env", "Hopper-v5", "--policy", "builtin:hopper_ars_010",
                "--episodes", "1", "--max-steps", "5"])
    _assert_no_gym(out, imported_line=False)
    assert "hopper_ars_010" in out.stdout


def test_a_later_import_gym_still_works():
    # the block is only in place while an env is built
    code = (
        "import importlib.util, sys\n"
        "from torchrl_pcm.envs.factory import make_env\n"
        "make_env('Pendulum-v1')\n"
        "print('gym entry:', 'gym' in sys.modules, importlib.util.find_spec('gym') is not None)\n"
    )
    out = _run(["-c", code])
    assert out.returncode == 0, out.stderr
    import importlib.util

    assert f"gym entry: False {importlib.util.find_spec('gym') is not None}" in out.stdout
