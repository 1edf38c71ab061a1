"""Import Stable-Baselines3 / RL-Zoo checkpoints as deterministic TensorDict policies.

Needs the optional extra ``sb3`` (``pip install torchrl-pcm[sb3]``); nothing here imports SB3
until :func:`load_sb3` is called.
"""

from __future__ import annotations

import json
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn

__all__ = ["SB3_ALGOS", "SB3PolicyNet", "infer_sb3_algo", "load_sb3"]

#: algorithm name -> (module, class name)
SB3_ALGOS = {
    "PPO": ("stable_baselines3", "PPO"),
    "A2C": ("stable_baselines3", "A2C"),
    "SAC": ("stable_baselines3", "SAC"),
    "TD3": ("stable_baselines3", "TD3"),
    "DDPG": ("stable_baselines3", "DDPG"),
    "TQC": ("sb3_contrib", "TQC"),
    "TRPO": ("sb3_contrib", "TRPO"),
    "ARS": ("sb3_contrib", "ARS"),
    "CROSSQ": ("sb3_contrib", "CrossQ"),
}

_INSTALL = "pip install torchrl-pcm[sb3]"


def _import_algo(algo: str):
    key = algo.upper()
    if key not in SB3_ALGOS:
        raise ValueError(f"unknown SB3 algorithm {algo!r}; expected one of {sorted(SB3_ALGOS)}")
    mod_name, cls_name = SB3_ALGOS[key]
    try:
        mod = __import__(mod_name, fromlist=[cls_name])
    except ImportError as err:
        raise ImportError(f"loading {key} checkpoints needs {mod_name}: {_INSTALL}") from err
    return getattr(mod, cls_name)


def infer_sb3_algo(path: str | os.PathLike) -> str:
    """Guess the algorithm of an SB3 ``.zip`` from its stored policy class and hyper-parameters.

    Args:
        path: the SB3 checkpoint (``.zip``).

    Returns:
        One of the keys of :data:`SB3_ALGOS`, e.g. ``"PPO"``.

    Examples:
        >>> infer_sb3_algo("ppo_Pendulum.zip")  # doctest: +SKIP
        'PPO'
    """
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not an SB3 checkpoint (zip with a 'data' entry): {err}") from err
    module = str(data.get("policy_class", {}).get("__module__", ""))
    for name, key in (
        ("tqc", "TQC"), ("crossq", "CROSSQ"), ("ars", "ARS"), ("sac", "SAC"), ("td3", "TD3"),
    ):
        if f".{name}." in module:
            return key
    if "recurrent" in module:
        raise ValueError(f"{path}: recurrent SB3 policies ({module}) are not supported")
    if "cg_max_steps" in data:
        return "TRPO"
    if "clip_range" in data:
        return "PPO"
    if "n_steps" in data:
        return "A2C"
    raise ValueError(
        f"{path}: cannot infer the SB3 algorithm (policy class module {module!r}); pass algo= one of "
        f"{sorted(SB3_ALGOS)}"
    )


class SB3PolicyNet(nn.Module):
    """Deterministic action of an SB3 policy as a plain ``nn.Module`` (float32, any batch dims).

    Applies, in order: the VecNormalize observation normalisation (if statistics were given), the
    SB3 policy's deterministic ``_predict``, and the rescaling that ``model.predict`` does (unscale
    from [-1, 1] for squashed policies such as SAC/TD3/TQC, clip to the bounds otherwise).

    Args:
        policy: an SB3 ``BasePolicy`` (nn.Module).
        low, high: the Box action bounds.
        obs_mean, obs_var: VecNormalize ``obs_rms`` statistics or ``None``.
        epsilon, clip_obs: VecNormalize ``epsilon`` and ``clip_obs``.

    Examples:
        >>> net = load_sb3("sac.zip").module  # doctest: +SKIP
    """

    def __init__(self, policy: nn.Module, low, high, obs_mean=None, obs_var=None,
                 epsilon: float = 1e-8, clip_obs: float = 10.0):
        super().__init__()
        self.policy = policy
        self.squash = bool(getattr(policy, "squash_output", False))
        self.register_buffer("low", torch.as_tensor(np.asarray(low), dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(np.asarray(high), dtype=torch.float32))
        self.obs_norm = obs_mean is not None
        if self.obs_norm:
            self.register_buffer("obs_mean", torch.as_tensor(np.asarray(obs_mean), dtype=torch.float32))
            self.register_buffer("obs_var", torch.as_tensor(np.asarray(obs_var), dtype=torch.float32))
        self.epsilon = float(epsilon)
        self.clip_obs = float(clip_obs)
        self.obs_dim = int(np.prod(policy.observation_space.shape))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        batch = observation.shape[:-1]
        x = observation.to(torch.float32).reshape(-1, self.obs_dim)
        if self.obs_norm:
            x = ((x - self.obs_mean) / torch.sqrt(self.obs_var + self.epsilon)).clamp(
                -self.clip_obs, self.clip_obs
            )
        with torch.no_grad():  # a loaded policy is evaluated, never trained through
            a = self.policy._predict(x, deterministic=True).to(torch.float32)
        if self.squash:
            a = self.low + 0.5 * (a + 1.0) * (self.high - self.low)
        else:
            a = torch.maximum(torch.minimum(a, self.high), self.low)
        return a.reshape(*batch, a.shape[-1])


def _load_vecnormalize(path: Path):
    if not path.is_file():
        raise FileNotFoundError(f"VecNormalize file not found: {path}")
    try:
        with path.open("rb") as f:
            vn = pickle.load(f)
    except Exception as err:  # noqa: BLE001 - report any unpickling problem with the file name
        raise ValueError(f"{path}: cannot unpickle VecNormalize statistics: {err}") from err
    rms = getattr(vn, "obs_rms", None)
    if rms is None or not hasattr(rms, "mean"):
        raise ValueError(f"{path}: no obs_rms (mean/var) found; is this a VecNormalize .pkl?")
    if isinstance(rms, dict):
        raise ValueError(f"{path}: dict observation spaces are not supported")
    if not getattr(vn, "norm_obs", True):
        return None
    return rms.mean, rms.var, float(vn.epsilon), float(vn.clip_obs)


def load_sb3(path: str | os.PathLike, vecnormalize_path: str | os.PathLike | None = None,
             algo: str | None = None) -> TensorDictModule:
    """Load an SB3 / RL-Zoo checkpoint as a deterministic ``TensorDictModule``.

    Args:
        path: the SB3 ``.zip`` checkpoint (Box observation and action spaces, non-recurrent).
        vecnormalize_path: optional ``vecnormalize.pkl`` saved by ``VecNormalize.save`` (RL-Zoo
            ships one beside the model); its observation statistics are applied before the policy.
        algo: algorithm name (``"PPO"``, ``"A2C"``, ``"SAC"``, ``"TD3"``, ``"TQC"``, ``"TRPO"``,
            ...); inferred from the checkpoint if ``None``.

    Returns:
        A ``TensorDictModule`` (in_keys ``["observation"]``, out_keys ``["action"]``) wrapping an
        :class:`SB3PolicyNet`, whose actions equal ``model.predict(obs, deterministic=True)``; it
        has attributes ``name``, ``algo``, ``obs_dim``, ``act_dim``, ``path``.

    Raises:
        ImportError: stable-baselines3 (or sb3-contrib) is missing; install ``torchrl-pcm[sb3]``.
        FileNotFoundError: a file is missing.
        ValueError: unsupported checkpoint (non-Box spaces, recurrent policy, unknown algo).

    Examples:
        >>> policy = load_sb3("rl-trained-agents/sac/Hopper-v3_1/Hopper-v3.zip")  # doctest: +SKIP
    """
    try:
        import stable_baselines3  # noqa: F401
        from gymnasium import spaces
    except ImportError as err:
        raise ImportError(f"load_sb3 needs stable-baselines3: {_INSTALL}") from err
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"SB3 checkpoint not found: {path}")
    algo = (algo or infer_sb3_algo(path)).upper()
    cls = _import_algo(algo)
    custom = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0, "clip_range": lambda _: 0.0}
    try:
        model = cls.load(str(path), device="cpu", custom_objects=custom)
    except Exception as err:  # noqa: BLE001 - add the file and algo to any SB3 load error
        raise ValueError(f"{path}: could not load as an SB3 {algo} checkpoint: {err}") from err
    obs_space, act_space = model.observation_space, model.action_space
    if not isinstance(obs_space, spaces.Box) or not isinstance(act_space, spaces.Box):
        raise ValueError(
            f"{path}: only Box observation and action spaces are supported, got "
            f"{type(obs_space).__name__} / {type(act_space).__name__}"
        )
    norm = None
    if vecnormalize_path is not None:
        norm = _load_vecnormalize(Path(vecnormalize_path))
    policy = model.policy
    policy.set_training_mode(False)
    if norm is None:
        net = SB3PolicyNet(policy, act_space.low, act_space.high)
    else:
        mean, var, eps, clip = norm
        net = SB3PolicyNet(policy, act_space.low, act_space.high, mean, var, eps, clip)
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["action"])
    module.name = path.stem
    module.algo = algo
    module.obs_dim = int(np.prod(obs_space.shape))
    module.act_dim = int(np.prod(act_space.shape))
    module.env_id = None
    module.path = str(path)
    return module
