"""The raw RL-Zoo runs of ``../shared/sb3-zoo`` load without SB3, gym, shimmy or cloudpickle,
act exactly as SB3's own ``predict`` (with RL-Zoo's own wrappers and VecNormalize), agree with
their ``mlp-policy/1`` conversions, and reproduce the README's reference values."""

from __future__ import annotations

import importlib
import io
import json
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from tensordict import TensorDict

from torchrl_pcm.evaluation import true_value
from torchrl_pcm.policies import load_policy, load_sb3, make_policy
from torchrl_pcm.policies.rl_zoo import find_rl_zoo_run, read_rl_zoo_config
from torchrl_pcm.policies.sb3_pickle import load_vecnormalize

from ._helpers import assert_agrees, reference_values
from .conftest import find_sb3_zoo

REPO = Path(__file__).resolve().parents[2]
_ZOO = find_sb3_zoo()
_ROWS = sorted(reference_values(_ZOO / "README.md").items()) if _ZOO is not None else []
RUNS = [pytest.param(run, env, ref, id=run) for (run, env), ref in _ROWS] or [
    pytest.param(None, None, None, marks=pytest.mark.skip(reason="../shared/sb3-zoo not found"))
]
BANNER = "unmaintained"  # gym's import-time notice


# ---------------------------------------------------------------- independent references (trusted)
class _GymAsGymnasium(pickle.Unpickler):
    """Plain pickle (these are trusted test files) with gym's spaces read as gymnasium's."""

    def find_class(self, module, name):
        if module.startswith("gym.spaces"):
            module = "gymnasium" + module[len("gym"):]
        return super().find_class(module, name)


def _trusted_config(run_dir: Path) -> dict:
    path = next(run_dir.glob("*/config.yml"))
    return dict(yaml.load(path.read_text(), Loader=yaml.UnsafeLoader))


def _sb3_reference(run_dir: Path, env_id: str):
    """``(wrapped gymnasium env, act(obs) -> actions)`` built by SB3 / RL-Zoo's own classes."""
    import gymnasium
    import sb3_contrib  # noqa: F401 - RL-Zoo's TimeFeatureWrapper
    import stable_baselines3

    config = _trusted_config(run_dir)
    env = gymnasium.make(env_id)
    wrapper = config.get("env_wrapper")
    if wrapper:
        module, _, cls = wrapper.rpartition(".")
        env = getattr(importlib.import_module(module), cls)(env)
    algo = getattr(stable_baselines3, run_dir.parent.name.upper())
    custom = {"observation_space": env.observation_space, "action_space": env.action_space,
              "lr_schedule": lambda _: 0.0, "learning_rate": 0.0, "clip_range": lambda _: 0.0}
    model = algo.load(next(run_dir.glob("*.zip")), device="cpu", custom_objects=custom)
    vn = None
    if config.get("normalize"):
        with open(next(run_dir.glob("*/vecnormalize.pkl")), "rb") as f:
            vn = _GymAsGymnasium(f).load()

    def act(obs):
        x = vn.normalize_obs(obs) if vn is not None else obs
        return model.predict(x, deterministic=True)[0]

    return env, act, vn


def _observations(env, n=300, seed=0):
    """Observations of random-action episodes in ``env`` (with any wrapper) and their step counts."""
    rng = np.random.default_rng(seed)
    obs, steps = [], []
    o, _ = env.reset(seed=seed)
    t = 0
    for _ in range(n):
        obs.append(o)
        steps.append(t)
        o, _, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        t += 1
        if term or trunc:
            o, _ = env.reset()
            t = 0
    return np.asarray(obs, dtype=np.float32), np.asarray(steps)


def _act(policy, obs, steps=None):
    td = TensorDict(observation=torch.from_numpy(np.ascontiguousarray(obs)), batch_size=obs.shape[:-1])
    if "step_count" in policy.in_keys:
        td["step_count"] = torch.as_tensor(steps).reshape(*obs.shape[:-1], 1)
    return policy(td)["action"].detach().numpy()


# ---------------------------------------------------------------- acting
@pytest.mark.parametrize("run,env_id,ref", RUNS)
def test_actions_equal_sb3_predict(run, env_id, ref):
    run_dir = _ZOO / run
    env, expected, _ = _sb3_reference(run_dir, env_id)
    obs, steps = _observations(env)
    name, policy = make_policy(f"sb3:{run_dir}", env_id)
    assert name == f"{run.replace('/', '_')}" and policy.algo == run.split("/")[0].upper()
    timed = "step_count" in policy.in_keys
    assert policy.time_feature == (env.get_wrapper_attr("_max_steps") if timed else None)
    env_obs = obs[:, :-1] if timed else obs  # the policy reads the env's own observation
    if timed:  # the wrapper's last value is 1 - t / max_steps with our step counts
        assert np.allclose(obs[:, -1], 1 - steps / policy.time_feature)
    got = _act(policy, env_obs, steps)
    assert got.dtype == np.float32 and got.shape == (len(obs), policy.act_dim)
    assert np.abs(got - expected(obs)).max() < 1e-6
    # far-away inputs hit the VecNormalize clip and the action bounds
    wide = (np.random.default_rng(1).standard_normal(obs.shape) * 50).astype(np.float32)
    if timed:
        wide[:, -1] = obs[:, -1]
    assert np.abs(_act(policy, wide[:, :env_obs.shape[1]], steps) - expected(wide)).max() < 1e-6
    env.close()


@pytest.mark.parametrize("run,env_id,ref", RUNS)
def test_agrees_with_mlp_policy_conversion(run, env_id, ref, zoo_dir):
    policy = load_sb3(_ZOO / run)
    converted = load_policy(zoo_dir / env_id / f"{run.split('/')[0]}.json")
    assert converted.in_keys == policy.in_keys
    rng = np.random.default_rng(2)
    obs = (rng.standard_normal((500, policy.obs_dim)) * 3).astype(np.float32)
    steps = rng.integers(0, 1000, 500)
    assert np.abs(_act(policy, obs, steps) - _act(converted, obs, steps)).max() < 1e-5


@pytest.mark.parametrize("run,env_id,ref", RUNS)
def test_true_value_matches_reference(run, env_id, ref):
    """Ten episodes (about 2 s each run) of ``true_value``, independent of the README's seeds."""
    est = true_value(env_id, load_sb3(_ZOO / run), 10, gamma=0.995, max_steps=1000, seed=0)
    assert_agrees(est.returns, ref["discounted"], f"{run} discounted")
    assert_agrees(est.undiscounted_returns, ref["undiscounted"], f"{run} undiscounted")


# ---------------------------------------------------------------- safety
def test_runs_load_and_act_without_sb3_gym_or_pickle(sb3_zoo_dir):
    """In a fresh interpreter where SB3, gym and shimmy cannot be imported and pickle/cloudpickle
    loads raise, every run still loads and acts; and importing the CLI and the SB3 loader never
    imports gym (so gym's banner is never printed by them)."""
    runs = [str(p.parent) for p in sorted(sb3_zoo_dir.glob("*/*/*.zip"))]
    assert len(runs) == len(_ROWS) >= 4
    code = f"""
import sys, pickle
for name in ("gym", "shimmy", "stable_baselines3", "sb3_contrib"):
    sys.modules[name] = None
import cloudpickle
def boom(*a, **k):
    raise AssertionError("pickle / cloudpickle used")
cloudpickle.load = cloudpickle.loads = pickle.load = pickle.loads = boom
import torch
from tensordict import TensorDict
import torchrl_pcm.cli
from torchrl_pcm.policies import load_sb3
for run in {runs!r}:
    p = load_sb3(run)
    td = TensorDict(observation=torch.zeros(2, p.obs_dim), step_count=torch.zeros(2, 1, dtype=torch.long), batch_size=[2])
    assert p(td)["action"].shape == (2, p.act_dim)
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(REPO))
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
    code = "import sys, torchrl_pcm.cli, torchrl_pcm.policies.sb3; assert 'gym' not in sys.modules"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(REPO))
    assert out.returncode == 0, out.stderr
    assert BANNER not in out.stderr


def test_vecnormalize_reader_matches_and_refuses_code(sb3_zoo_dir, tmp_path):
    for path in sorted(sb3_zoo_dir.glob("*/*/*/vecnormalize.pkl")):
        with open(path, "rb") as f:
            trusted = _GymAsGymnasium(f).load()
        stats = load_vecnormalize(path)
        assert np.array_equal(stats.mean, trusted.obs_rms.mean) and np.array_equal(stats.var, trusted.obs_rms.var)
        assert (stats.epsilon, stats.clip_obs, stats.norm_obs) == (trusted.epsilon, trusted.clip_obs, trusted.norm_obs)
    marker = tmp_path / "ran"
    evil = tmp_path / "vecnormalize.pkl"
    evil.write_bytes(b"cos\nsystem\n(S'touch " + str(marker).encode() + b"'\ntR.")
    with pytest.raises(ValueError, match=r"vecnormalize\.pkl.*refusing to load os\.system"):
        load_vecnormalize(evil)
    assert not marker.exists()
    evil.write_bytes(pickle.dumps({"mean": np.zeros(3)}))
    with pytest.raises(ValueError, match="expected a pickled VecNormalize"):
        load_vecnormalize(evil)


def test_config_reader_matches_and_refuses_code(sb3_zoo_dir, tmp_path):
    for path in sorted(sb3_zoo_dir.glob("*/*/*/*.yml")):
        assert read_rl_zoo_config(path) == dict(yaml.load(path.read_text(), Loader=yaml.UnsafeLoader))
    marker = tmp_path / "ran"
    evil = tmp_path / "config.yml"
    evil.write_text(f"!!python/object/apply:os.system ['touch {marker}']\n")
    with pytest.raises(ValueError, match=r"config\.yml.*not a YAML file RL-Zoo writes"):
        read_rl_zoo_config(evil)
    assert not marker.exists()


# ---------------------------------------------------------------- run folders
def _copy_run(src: Path, dst: Path, config: str | None = None) -> Path:
    """A copy of an RL-Zoo run folder, optionally with another config.yml."""
    zip_path = next(src.glob("*.zip"))
    sub = dst / zip_path.stem
    sub.mkdir(parents=True)
    (dst / zip_path.name).write_bytes(zip_path.read_bytes())
    for f in (src / zip_path.stem).iterdir():
        (sub / f.name).write_bytes(f.read_bytes())
    if config is not None:
        (sub / "config.yml").write_text(config)
    return dst


def test_run_folder_layouts_and_errors(sb3_zoo_dir, tmp_path):
    swimmer = sb3_zoo_dir / "ppo" / "Swimmer-v3_1"
    run = find_rl_zoo_run(swimmer)
    assert run.model == swimmer / "Swimmer-v3.zip" and run.time_feature == 1000 and run.algo == "PPO"
    assert run.vecnormalize == swimmer / "Swimmer-v3" / "vecnormalize.pkl"
    assert find_rl_zoo_run(swimmer / "Swimmer-v3").model == run.model  # the ENV sub-folder works too
    assert find_rl_zoo_run(sb3_zoo_dir / "sac" / "Hopper-v3_1").vecnormalize is None

    wrapped = _copy_run(swimmer, tmp_path / "ppo" / "a_1",
                        "env_wrapper:\n- sb3_contrib.common.wrappers.TimeFeatureWrapper:\n    max_steps: 500\nnormalize: true\n")
    assert load_sb3(wrapped).time_feature == 500
    bad = _copy_run(swimmer, tmp_path / "ppo" / "b_1", "env_wrapper: gymnasium.wrappers.FrameStackObservation\n")
    with pytest.raises(ValueError, match="FrameStackObservation changes what the policy sees"):
        load_sb3(bad)
    missing = _copy_run(swimmer, tmp_path / "ppo" / "c_1", "normalize: true\n")
    (missing / "Swimmer-v3" / "vecnormalize.pkl").unlink()
    with pytest.raises(FileNotFoundError, match="normalize but .*vecnormalize.pkl does not exist"):
        load_sb3(missing)
    two = _copy_run(swimmer, tmp_path / "ppo" / "d_1")
    (two / "best_model.zip").write_bytes((two / "Swimmer-v3.zip").read_bytes())
    (two / "Swimmer-v3" / "config.yml").unlink()
    with pytest.raises(ValueError, match=r"several models \['Swimmer-v3.zip', 'best_model.zip'\]"):
        load_sb3(two)
    with pytest.raises(FileNotFoundError, match="no SB3 .zip"):
        load_sb3(tmp_path / "ppo")


def test_bare_zip_of_a_normalised_run_warns(sb3_zoo_dir):
    with pytest.warns(UserWarning, match="load the folder"):
        plain = load_sb3(sb3_zoo_dir / "ppo" / "Hopper-v3_1" / "Hopper-v3.zip")
    assert plain.in_keys == ["observation"] and plain.name == "Hopper-v3"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_sb3(sb3_zoo_dir / "sac" / "Hopper-v3_1" / "Hopper-v3.zip")  # nothing to apply
        load_sb3(sb3_zoo_dir / "ppo" / "Hopper-v3_1" / "Hopper-v3.zip",
                 sb3_zoo_dir / "ppo" / "Hopper-v3_1" / "Hopper-v3" / "vecnormalize.pkl")


def test_cli_true_value_with_sb3_run(sb3_zoo_dir, tmp_path):
    run = sb3_zoo_dir / "ppo" / "Swimmer-v3_1"
    out = tmp_path / "tv.json"
    cmd = [sys.executable, "-m", "torchrl_pcm.cli", "true-value", "--env", "Swimmer-v5", "--policy",
           f"sb3:{run}@swimmer", "--episodes", "2", "--max-steps", "50", "--quiet", "--json", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=str(REPO))
    assert res.returncode == 0, res.stderr
    got = json.loads(out.read_text())["swimmer"]
    direct = true_value("Swimmer-v5", load_sb3(run), 2, max_steps=50, seed=0)
    assert got["value"] == pytest.approx(direct.value, rel=1e-9)


def test_state_dict_is_plain_tensors(sb3_zoo_dir):
    """What the loader reads from each zip: policy.pth as weights_only tensors."""
    import zipfile

    for path in sorted(sb3_zoo_dir.glob("*/*/*.zip")):
        with zipfile.ZipFile(path) as z:
            sd = torch.load(io.BytesIO(z.read("policy.pth")), map_location="cpu", weights_only=True)
        assert all(isinstance(v, torch.Tensor) for v in sd.values())
