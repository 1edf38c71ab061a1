import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_pcm.policies import load_policy

from ._helpers import numpy_policy, write_policy


def _act(policy, obs, step_count=None):
    td = TensorDict(observation=obs, batch_size=obs.shape[:-1])
    if step_count is not None:
        td["step_count"] = torch.as_tensor(step_count, dtype=torch.int64).expand(*obs.shape[:-1], 1)
    return policy(td)["action"]


def zoo_files(zoo_dir):
    files = sorted(zoo_dir.glob("*/*.json"))
    assert files, f"no policies in {zoo_dir}"
    return files


def test_zoo_policies_match_numpy_reference(zoo_dir):
    rng = np.random.default_rng(0)
    for path in zoo_files(zoo_dir):
        ref, meta = numpy_policy(path)
        policy = load_policy(path)
        assert isinstance(policy, TensorDictModule)
        timed = bool(meta["time_feature"])
        assert policy.in_keys == (["observation", "step_count"] if timed else ["observation"])
        assert policy.out_keys == ["action"]
        assert policy.time_feature == (meta["time_feature"]["max_steps"] if timed else None)
        assert policy.env_id == meta["env_id"] == path.parent.name
        assert policy.name == meta["name"]
        assert (policy.obs_dim, policy.act_dim) == (meta["obs_dim"], meta["act_dim"])
        # random observations with two batch dims; for normalised policies some are far enough
        # out to hit the normalisation clip
        scale = 5.0 if meta["obs_norm"] else 1.0
        obs = (rng.standard_normal((3, 7, meta["obs_dim"])) * scale).astype(np.float32)
        # time-feature policies: several step counts per batch, from the reset to past max_steps
        steps = rng.integers(0, 1200, size=(3, 7)) if timed else None
        if timed:
            steps[0, :4] = [0, 1, 999, 1000]
        got = _act(policy, torch.from_numpy(obs), None if steps is None else torch.from_numpy(steps)[..., None])
        assert got.dtype == torch.float32 and got.shape == (3, 7, meta["act_dim"])
        diff = np.abs(got.detach().numpy() - ref(obs, steps)).max()
        assert diff < 1e-5, f"{path}: max abs diff {diff}"
        # unbatched observation
        single = _act(policy, torch.from_numpy(obs[0, 0]), None if steps is None else [int(steps[0, 0])])
        assert single.shape == (meta["act_dim"],)
        assert torch.allclose(single, got[0, 0], atol=1e-6)


def test_time_feature_policy(zoo_dir, tmp_path):
    path = zoo_dir / "Swimmer-v5" / "ppo.json"
    if not path.is_file():
        pytest.skip(f"{path} not in this zoo")
    ref, meta = numpy_policy(path)
    policy = load_policy(path)
    obs = np.random.default_rng(1).standard_normal((5, meta["obs_dim"])).astype(np.float32)
    actions = []
    for t in (0, 1, 10, 500, 999):
        got = _act(policy, torch.from_numpy(obs), t).detach().numpy()
        assert np.abs(got - ref(obs, t)).max() < 1e-5, t
        actions.append(got)
    assert np.abs(actions[0] - actions[-1]).max() > 1e-3  # the feature matters
    with pytest.raises(KeyError, match=r"time feature.*'step_count'.*StepCounter\(\)"):
        _act(policy, torch.from_numpy(obs))
    # a synthetic one: normalisation covers obs_dim + 1 values, and a wrong size is named
    synth = write_policy(tmp_path, time_feature={"max_steps": 50})
    with pytest.raises(ValueError, match=r"'l0\.w'.*plus 1 for the time feature"):
        load_policy(synth)
    for bad in ({"max_steps": 0}, {"steps": 5}, 7):
        with pytest.raises(ValueError, match="time_feature"):
            load_policy(write_policy(tmp_path, name="bad", time_feature=bad))


def test_path_forms_and_stem(zoo_dir):
    path = zoo_files(zoo_dir)[0]
    obs = torch.randn(5, load_policy(path).obs_dim)
    a = _act(load_policy(path), obs)
    for form in (path.with_suffix(".npz"), path.with_suffix(""), str(path.with_suffix(""))):
        assert torch.equal(_act(load_policy(form), obs), a)


def test_to_device_and_dtype(tmp_path):
    policy = load_policy(write_policy(tmp_path))
    policy = policy.to("cpu")
    tensors = list(policy.parameters()) + list(policy.buffers())
    assert len(list(policy.buffers())) == 2  # obs mean / var are buffers
    assert all(t.dtype == torch.float32 and t.device.type == "cpu" for t in tensors)
    obs64 = torch.randn(4, 4, dtype=torch.float64)
    out = _act(policy, obs64)
    assert out.dtype == torch.float32
    ref, _ = numpy_policy(tmp_path / "p.json")
    assert np.abs(out.detach().numpy() - ref(obs64.numpy())).max() < 1e-5


def test_synthetic_policy_without_norm_relu(tmp_path):
    path = write_policy(tmp_path, activations=("relu", "relu", "tanh"), obs_norm=False, obs_dim=6, act_dim=3)
    ref, _ = numpy_policy(path)
    obs = torch.randn(2, 3, 4, 6)
    out = _act(load_policy(path), obs)
    assert out.shape == (2, 3, 4, 3)
    assert np.abs(out.detach().numpy() - ref(obs.numpy())).max() < 1e-5


def test_error_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.json"):
        load_policy(tmp_path / "nothere.json")
    path = write_policy(tmp_path)
    path.with_suffix(".npz").unlink()
    with pytest.raises(FileNotFoundError, match=r"p\.npz"):
        load_policy(path)


def test_error_wrong_format(tmp_path):
    path = write_policy(tmp_path, format="mlp-policy/2")
    with pytest.raises(ValueError, match=r"p\.json.*mlp-policy/2.*expected 'mlp-policy/1'"):
        load_policy(path)


def test_error_unknown_activation(tmp_path):
    path = write_policy(tmp_path, activations=("tanh", "softsign"))
    with pytest.raises(ValueError, match=r"p\.json.*layer 1.*'softsign'"):
        load_policy(path)


def test_error_missing_array(tmp_path):
    path = write_policy(tmp_path)
    arrays = dict(np.load(path.with_suffix(".npz")))
    del arrays["l1.b"]
    np.savez(path.with_suffix(".npz"), **arrays)
    with pytest.raises(ValueError, match=r"p\.npz.*missing array 'l1\.b'"):
        load_policy(path)
    path = write_policy(tmp_path, name="q")
    arrays = dict(np.load(path.with_suffix(".npz")))
    del arrays["v"]
    np.savez(path.with_suffix(".npz"), **arrays)
    with pytest.raises(ValueError, match=r"q\.npz.*missing array 'v'"):
        load_policy(path)


@pytest.mark.parametrize("key,value,pattern", [
    ("obs_dim", 5, r"p\.npz.*'l0\.w'.*\(5, 4\).*obs_dim=5"),
    ("act_dim", 3, r"p\.npz.*'l1\.w'.*act_dim=3"),
])
def test_error_shape_mismatch(tmp_path, key, value, pattern):
    path = write_policy(tmp_path)
    meta = json.loads(path.read_text())
    meta[key] = value
    path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=pattern):
        load_policy(path)


def test_error_bias_and_norm_shape(tmp_path):
    path = write_policy(tmp_path)
    arrays = dict(np.load(path.with_suffix(".npz")))
    arrays["m"] = np.zeros(7, np.float32)
    np.savez(path.with_suffix(".npz"), **arrays)
    with pytest.raises(ValueError, match=r"'m'.*\(7,\).*expected \(4,\)"):
        load_policy(path)


def test_error_not_json(tmp_path):
    path = write_policy(tmp_path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match=r"p\.json.*not valid JSON"):
        load_policy(path)
    path.write_text(json.dumps({"format": "mlp-policy/1", "act_dim": 2, "layers": []}))
    with pytest.raises(ValueError, match=r"missing key 'obs_dim'"):
        load_policy(path)
