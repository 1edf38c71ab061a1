import sys

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_pcm.policies import ParameterNoise, load_sb3, make_policy

sb3 = pytest.importorskip("stable_baselines3")
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize  # noqa: E402


def _obs(n, dim, scale=3.0, seed=0):
    return (np.random.default_rng(seed).standard_normal((n, dim)) * scale).astype(np.float32)


def _act(policy, obs):
    td = TensorDict(observation=torch.from_numpy(obs), batch_size=obs.shape[:-1])
    return policy(td)["action"].detach().numpy()


def _train(algo_cls, env, **kw):
    model = algo_cls("MlpPolicy", env, seed=0, device="cpu", policy_kwargs={"net_arch": [16, 16]}, **kw)
    model.learn(64)
    return model


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    d = tmp_path_factory.mktemp("sb3")
    with pytest.MonkeyPatch.context() as mp:
        # learn() opens a logger folder, by default a new /tmp/SB3-<time> per model left behind
        mp.setenv("SB3_LOGDIR", str(d / "logs"))
        return _train_and_save(d)


def _train_and_save(d):
    from sb3_contrib import ARS, TQC, TRPO
    from stable_baselines3 import A2C, DDPG, PPO, SAC, TD3

    out = {}
    out["PPO"] = _train(PPO, "Pendulum-v1", n_steps=64, batch_size=32, n_epochs=1)
    out["SAC"] = _train(SAC, "Pendulum-v1", learning_starts=16, batch_size=16)
    out["TD3"] = _train(TD3, "Pendulum-v1", learning_starts=16, batch_size=16)
    out["A2C"] = _train(A2C, "Pendulum-v1", n_steps=8)
    out["DDPG"] = _train(DDPG, "Pendulum-v1", learning_starts=16, batch_size=16)
    out["TQC"] = _train(TQC, "Pendulum-v1", learning_starts=16, batch_size=16)
    out["TRPO"] = _train(TRPO, "Pendulum-v1", n_steps=64, batch_size=32)
    out["ARS"] = _train(ARS, "Pendulum-v1", n_delta=2)
    # gSDE variants: SAC's mean goes through Hardtanh(clip_mean); PPO with a squashed output
    out["SAC_sde"] = SAC("MlpPolicy", "Pendulum-v1", seed=0, device="cpu", use_sde=True, learning_starts=16,
                         batch_size=16, policy_kwargs={"net_arch": [16], "clip_mean": 0.5})
    out["SAC_sde"].learn(64)
    out["PPO_squash"] = PPO("MlpPolicy", "Pendulum-v1", seed=0, device="cpu", use_sde=True, n_steps=64,
                            batch_size=32, n_epochs=1, policy_kwargs={"net_arch": [16], "squash_output": True,
                                                                       "activation_fn": torch.nn.ELU})
    out["PPO_squash"].learn(64)
    paths = {}
    for k, m in out.items():
        paths[k] = d / f"{k.lower()}_pendulum.zip"
        m.save(paths[k])
    venv = VecNormalize(DummyVecEnv([lambda: __import__("gymnasium").make("Pendulum-v1")]), clip_obs=2.0)
    model = _train(PPO, venv, n_steps=64, batch_size=32, n_epochs=1)
    paths["PPO_vn"] = d / "ppo_vn.zip"
    model.save(paths["PPO_vn"])
    venv.save(d / "vecnormalize.pkl")
    out["PPO_vn"] = model
    return out, paths, venv, d


@pytest.mark.parametrize("algo", ["PPO", "SAC", "TD3", "A2C", "DDPG", "TQC", "TRPO", "ARS", "SAC_sde", "PPO_squash"])
def test_actions_match_predict(saved, algo):
    models, paths, _, _ = saved
    policy = load_sb3(paths[algo])
    # inferred from the file (DDPG saves TD3's policy and is read as TD3: the same network)
    assert policy.algo == {"DDPG": "TD3"}.get(algo, algo.split("_")[0])
    assert policy.in_keys == ["observation"] and policy.out_keys == ["action"]
    model = type(models[algo]).load(paths[algo], device="cpu")
    obs = _obs(256, 3)
    expected, _ = model.predict(obs, deterministic=True)
    got = _act(policy, obs)
    assert got.dtype == np.float32 and got.shape == (256, 1)
    assert np.abs(got - expected).max() < 1e-5
    # Pendulum's action bounds are [-2, 2]: outputs use the whole range, never beyond
    assert np.abs(got).max() <= 2.0 + 1e-6
    # batch dims
    got3 = _act(policy, obs.reshape(4, 8, 8, 3))
    assert np.abs(got3.reshape(256, 1) - expected).max() < 1e-5


def test_vecnormalize_statistics_applied(saved):
    models, paths, venv, d = saved
    vn = VecNormalize.load(d / "vecnormalize.pkl", DummyVecEnv([lambda: __import__("gymnasium").make("Pendulum-v1")]))
    assert vn.obs_rms.count > 1  # statistics were really collected
    policy = load_sb3(paths["PPO_vn"], d / "vecnormalize.pkl", algo="ppo")
    obs = _obs(256, 3, scale=5.0)
    expected, _ = models["PPO_vn"].predict(vn.normalize_obs(obs), deterministic=True)
    assert np.abs(_act(policy, obs) - expected).max() < 1e-5
    plain = load_sb3(paths["PPO_vn"])
    assert np.abs(_act(plain, obs) - expected).max() > 1e-4  # normalisation matters


def test_sb3_spec_and_perturbation(saved):
    _, paths, _, d = saved
    name, policy = make_policy(f"sb3:{paths['PPO_vn']}:{d / 'vecnormalize.pkl'}", "Pendulum-v1",
                               action_low=-2.0, action_high=2.0)
    assert name == "ppo_vn"
    direct = load_sb3(paths["PPO_vn"], d / "vecnormalize.pkl")
    obs = _obs(32, 3)
    assert np.abs(_act(policy, obs) - _act(direct, obs)).max() < 1e-6
    name, noisy = make_policy(f"sb3:{paths['SAC']}+param=0.1", "Pendulum-v1")
    assert name == "sac_pendulum+param=0.1"
    assert isinstance(noisy, ParameterNoise)
    assert np.abs(_act(noisy, obs) - _act(load_sb3(paths["SAC"]), obs)).max() > 1e-4


def test_errors(saved, tmp_path, monkeypatch):
    _, paths, _, _ = saved
    with pytest.raises(FileNotFoundError, match="missing.zip"):
        load_sb3(tmp_path / "missing.zip")
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        load_sb3(paths["PPO"], tmp_path / "nope.pkl")
    bad = tmp_path / "bad.zip"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.zip.*not an SB3 checkpoint"):
        load_sb3(bad)
    with pytest.raises(ValueError, match="unknown SB3 algorithm 'XYZ'"):
        load_sb3(paths["PPO"], algo="xyz")
    with pytest.raises(ValueError, match="unsupported activation_fn"):
        load_sb3(_edit_data(paths["PPO"], tmp_path, policy_kwargs={
            ":type:": "<class 'dict'>", ":serialized:": "", "activation_fn": "<class 'my.Custom'>"}))
    with pytest.raises(ValueError, match="only Box spaces are supported"):
        load_sb3(_edit_data(paths["PPO"], tmp_path, action_space={":type:": "<class 'gymnasium.spaces.discrete.Discrete'>"}))
    # SB3 is not needed to load (nor imported)
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    monkeypatch.setitem(sys.modules, "sb3_contrib", None)
    assert load_sb3(paths["PPO"]).act_dim == 1


def _edit_data(path, tmp_path, **entries):
    """A copy of an SB3 zip whose 'data' JSON has some entries replaced."""
    import json
    import zipfile

    out = tmp_path / f"edited_{len(list(tmp_path.iterdir()))}.zip"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.namelist():
            raw = src.read(item)
            if item == "data":
                data = json.loads(raw)
                data.update(entries)
                raw = json.dumps(data).encode()
            dst.writestr(item, raw)
    return out


def test_sb3_not_imported_by_package():
    import subprocess

    code = "import sys, torchrl_pcm.policies; assert 'stable_baselines3' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=str(__import__("pathlib").Path(__file__).parents[2]))


class _RunsCode:
    """Unpickling this runs ``touch MARKER`` (what a malicious checkpoint would do)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


def test_a_policy_pth_that_runs_code_is_refused_unrun(tmp_path):
    """policy.pth is read with torch.load(weights_only=True): a pickled callable is refused, not run."""
    import io
    import zipfile

    marker = tmp_path / "ran"
    buf = io.BytesIO()
    torch.save({"w": _RunsCode(marker)}, buf)
    evil = tmp_path / "evil.zip"
    with zipfile.ZipFile(evil, "w") as z:
        z.writestr("data", "{}")
        z.writestr("policy.pth", buf.getvalue())
    with pytest.raises(ValueError, match=r"evil\.zip: cannot load policy\.pth as plain tensors"):
        load_sb3(evil)
    assert not marker.exists()
