"""Import Stable-Baselines3 / RL-Zoo checkpoints as deterministic TensorDict policies, safely.

The network is rebuilt in plain torch from the checkpoint's plain values (see
:mod:`torchrl_pcm.policies.sb3_zip`: the ``data`` JSON and ``policy.pth`` through
``torch.load(weights_only=True)``); ``vecnormalize.pkl`` is read by a restricted unpickler
(:mod:`torchrl_pcm.policies.sb3_pickle`). Nothing in the files is opened with cloudpickle or
runs, and neither stable-baselines3 nor gym (nor shimmy) is needed or imported.

Supported: Box observations and actions, MLP policies (SB3's flatten feature extractor) of
PPO, A2C, TRPO (actor-critic), SAC, TQC (squashed Gaussian actor), TD3, DDPG (deterministic
actor) and ARS. Actions equal ``model.predict(obs, deterministic=True)``.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_pcm.keys import ACTION, OBSERVATION, STEP_COUNT

from .sb3_pickle import VecNormalizeStats, load_vecnormalize
from .sb3_zip import SB3Checkpoint, read_sb3_zip
from .time_feature import append_time_feature, check_max_steps

__all__ = ["SB3_ALGOS", "SB3PolicyNet", "infer_sb3_algo", "load_sb3"]

#: algorithm name -> the kind of policy network it saves
SB3_ALGOS = {
    "PPO": "actor_critic", "A2C": "actor_critic", "TRPO": "actor_critic",
    "SAC": "squashed_gaussian", "TQC": "squashed_gaussian",
    "TD3": "deterministic", "DDPG": "deterministic",
    "ARS": "ars",
}

#: activations SB3 policies are built with (``policy_kwargs["activation_fn"]``)
_ACTIVATIONS = ("ReLU", "Tanh", "ELU", "LeakyReLU", "SELU", "CELU", "GELU", "SiLU", "Mish",
                "Sigmoid", "Softplus", "Softsign", "Hardswish", "Hardtanh", "Identity")
#: default activation per kind (SB3's own defaults)
_DEFAULT_ACTIVATION = {"actor_critic": "Tanh", "squashed_gaussian": "ReLU", "deterministic": "ReLU", "ars": "ReLU"}


def infer_sb3_algo(checkpoint: str | os.PathLike | SB3Checkpoint) -> str:
    """Guess the algorithm of an SB3 ``.zip`` from its stored policy class and hyper-parameters.

    Args:
        checkpoint: the SB3 ``.zip`` (or an already read :class:`SB3Checkpoint`).

    Returns:
        One of the keys of :data:`SB3_ALGOS`, e.g. ``"PPO"``.

    Examples:
        >>> infer_sb3_algo("../shared/sb3-zoo/sac/Hopper-v3_1/Hopper-v3.zip")  # doctest: +SKIP
        'SAC'
    """
    ckpt = checkpoint if isinstance(checkpoint, SB3Checkpoint) else read_sb3_zip(checkpoint)
    module, data = ckpt.policy_module, ckpt.data
    if "recurrent" in module:
        raise ValueError(f"{ckpt.path}: recurrent SB3 policies ({module}) are not supported")
    if "crossq" in module:
        raise ValueError(f"{ckpt.path}: CrossQ policies (batch renormalisation) are not supported")
    for name in ("tqc", "ars", "sac", "td3"):  # DDPG saves TD3's policy: read as TD3
        if f".{name}." in module:
            return name.upper()
    if "cg_max_steps" in data:
        return "TRPO"
    if "clip_range" in data:
        return "PPO"
    if "n_steps" in data:
        return "A2C"
    raise ValueError(
        f"{ckpt.path}: cannot infer the SB3 algorithm (policy class module {module!r}); pass algo= one of "
        f"{sorted(SB3_ALGOS)}"
    )


def _activation(ckpt: SB3Checkpoint, kind: str) -> str:
    given = ckpt.policy_kwargs.get("activation_fn")
    if given is None:
        return _DEFAULT_ACTIVATION[kind]
    m = re.fullmatch(r"<class 'torch\.nn\.modules\.activation\.(\w+)'>", str(given))
    if not m or m.group(1) not in _ACTIVATIONS:
        raise ValueError(f"{ckpt.path}: unsupported activation_fn {given!r}; expected one of torch.nn's {_ACTIVATIONS}")
    return m.group(1)


def _linears(sd: dict, prefix: str, path: Path, step: int | None = 2) -> list[nn.Linear]:
    """The ``nn.Linear`` layers stored as ``{prefix}{i}.weight`` (an ``nn.Sequential``)."""
    idx = sorted({int(k[len(prefix):].split(".")[0]) for k in sd
                  if k.startswith(prefix) and k[len(prefix):].split(".")[0].isdigit()})
    if step is not None and idx != list(range(0, step * len(idx), step)):
        raise ValueError(f"{path}: unexpected layout of {prefix}* in policy.pth (indices {idx})")
    return [_linear(sd, f"{prefix}{i}", path) for i in idx]


def _linear(sd: dict, name: str, path: Path) -> nn.Linear:
    extra = [k for k in sd if k.startswith(f"{name}.") and k not in (f"{name}.weight", f"{name}.bias")]
    if f"{name}.weight" not in sd or extra or sd[f"{name}.weight"].ndim != 2:
        raise ValueError(f"{path}: {name} in policy.pth is not a linear layer (keys {extra or 'missing'}); "
                         f"only MLP policies are supported")
    w = sd[f"{name}.weight"]
    b = sd.get(f"{name}.bias")
    lin = nn.Linear(w.shape[1], w.shape[0], bias=b is not None)
    with torch.no_grad():
        lin.weight.copy_(w)
        if b is not None:
            lin.bias.copy_(b)
    return lin


def _network(ckpt: SB3Checkpoint, kind: str) -> tuple[nn.Sequential, bool]:
    """``(mlp, squash)``: the deterministic action network and whether its output is unscaled
    from [-1, 1] to the bounds (squashed policies) or clipped to them."""
    sd, path, kw = ckpt.state_dict, ckpt.path, ckpt.policy_kwargs
    act = _activation(ckpt, kind)
    for k in sd:
        if "features_extractor." in k:
            raise ValueError(f"{path}: custom feature extractors ({k}) are not supported; only MLP policies")
    hidden: list[nn.Linear]
    head: list[nn.Module] = []
    if kind == "actor_critic":
        hidden = _linears(sd, "mlp_extractor.shared_net.", path) + _linears(sd, "mlp_extractor.policy_net.", path)
        out = _linear(sd, "action_net", path)
        squash = bool(kw.get("squash_output", False))
        head = [nn.Tanh()] if squash else []
    elif kind == "squashed_gaussian":
        hidden = _linears(sd, "actor.latent_pi.", path)
        if "actor.mu.0.weight" in sd:  # gSDE: mu followed by Hardtanh(-clip_mean, clip_mean)
            out, c = _linear(sd, "actor.mu.0", path), float(kw.get("clip_mean", 2.0))
            head = [nn.Hardtanh(-c, c), nn.Tanh()]
        else:
            out, head = _linear(sd, "actor.mu", path), [nn.Tanh()]
        squash = True
    elif kind in ("deterministic", "ars"):
        prefix = "actor.mu." if kind == "deterministic" else "action_net."
        layers = _linears(sd, prefix, path)
        if not layers:
            raise ValueError(f"{path}: no {prefix}* layers in policy.pth")
        hidden, out = layers[:-1], layers[-1]
        squash = True if kind == "deterministic" else bool(kw.get("squash_output", ckpt.policy_class != "ARSLinearPolicy"))
        head = [nn.Tanh()] if squash else []
    else:
        raise ValueError(f"unknown policy kind {kind!r}")
    modules: list[nn.Module] = []
    for lin in hidden:
        modules += [lin, getattr(nn, act)()]
    modules += [out, *head]
    dims = [m for m in modules if isinstance(m, nn.Linear)]
    for a, b in zip(dims, dims[1:]):
        if a.out_features != b.in_features:
            raise ValueError(f"{path}: layer sizes do not chain ({a} then {b})")
    in_dim = int(np.prod(ckpt.obs_shape))
    if dims[0].in_features != in_dim or dims[-1].out_features != len(ckpt.act_low):
        raise ValueError(f"{path}: the network maps {dims[0].in_features} -> {dims[-1].out_features}, but the "
                         f"spaces are {in_dim} -> {len(ckpt.act_low)}")
    return nn.Sequential(*modules), squash


class SB3PolicyNet(nn.Module):
    """Deterministic action of an SB3 policy as a plain ``nn.Module`` (float32, any batch dims).

    Applies, in order: the time feature (``TimeFeatureWrapper``, read from ``step_count``), the
    VecNormalize observation normalisation (in float64, as VecNormalize does), the network, and
    the rescaling ``model.predict`` does (unscale from [-1, 1] for squashed policies, clip to the
    bounds otherwise).

    Args:
        mlp: the action network (input: the flattened, normalised observation).
        low, high: the Box action bounds.
        squash: unscale from [-1, 1] (``True``) or clip to the bounds (``False``).
        obs_shape: the observation shape the network was trained on (time feature included).
        stats: VecNormalize statistics, or ``None``.
        time_feature: ``max_steps`` of a time feature, or ``None``; with one, ``forward`` takes
            ``(observation, step_count)``.

    Examples:
        >>> net = SB3PolicyNet(nn.Sequential(nn.Linear(3, 1), nn.Tanh()), [-2.0], [2.0], True, (3,))
        >>> net(torch.zeros(5, 3)).shape
        torch.Size([5, 1])
    """

    def __init__(self, mlp: nn.Module, low, high, squash: bool, obs_shape,
                 stats: VecNormalizeStats | None = None, time_feature: int | None = None):
        super().__init__()
        self.mlp = mlp
        self.squash = bool(squash)
        self.register_buffer("low", torch.as_tensor(np.asarray(low), dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(np.asarray(high), dtype=torch.float32))
        self.obs_shape = tuple(int(s) for s in obs_shape)
        self.time_feature = None if time_feature is None else check_max_steps(time_feature)
        if self.time_feature is not None and len(self.obs_shape) != 1:
            raise ValueError(f"a time feature needs 1-D observations, got shape {self.obs_shape}")
        self.obs_norm = stats is not None and stats.norm_obs
        if self.obs_norm:
            if tuple(stats.mean.shape) != self.obs_shape:
                raise ValueError(f"VecNormalize statistics have shape {stats.mean.shape}, the policy "
                                 f"expects observations of shape {self.obs_shape}")
            self.register_buffer("obs_mean", torch.as_tensor(stats.mean, dtype=torch.float64))
            self.register_buffer("obs_var", torch.as_tensor(stats.var, dtype=torch.float64))
            self.epsilon, self.clip_obs = stats.epsilon, stats.clip_obs

    def forward(self, observation: torch.Tensor, step_count: torch.Tensor | None = None) -> torch.Tensor:
        x = observation
        if not x.is_floating_point():
            x = x.to(torch.float32)
        if self.time_feature is not None:
            x = append_time_feature(x, step_count, self.time_feature)
        nd = len(self.obs_shape)
        if tuple(x.shape[x.ndim - nd:]) != self.obs_shape:
            extra = " (time feature included)" if self.time_feature else ""
            raise ValueError(f"observation has shape {tuple(x.shape)}, the policy expects [..., "
                             f"{', '.join(map(str, self.obs_shape))}]{extra}")
        if self.obs_norm:
            x = ((x.to(torch.float64) - self.obs_mean) / torch.sqrt(self.obs_var + self.epsilon)).clamp(
                -self.clip_obs, self.clip_obs)
        x = x.to(torch.float32).flatten(x.ndim - nd) if nd > 1 else x.to(torch.float32)
        a = self.mlp(x)
        if self.squash:
            return self.low + 0.5 * (a + 1.0) * (self.high - self.low)
        return torch.maximum(torch.minimum(a, self.high), self.low)


def _warn_if_run_folder(path: Path) -> None:
    """Warn when a bare ``.zip`` sits in an RL-Zoo run whose config changes the policy's input."""
    if not (path.parent / path.stem / "config.yml").is_file():
        return
    from .rl_zoo import find_rl_zoo_run

    try:
        run = find_rl_zoo_run(path.parent)
        applies = run.model == path and (run.vecnormalize is not None or run.time_feature is not None)
    except (OSError, ValueError):
        applies = True
    if applies:
        warnings.warn(
            f"{path} belongs to the RL-Zoo run {path.parent}, whose config.yml normalises or wraps "
            f"the observations; load the folder to apply that (load_sb3({str(path.parent)!r}), "
            f"sb3:{path.parent})", stacklevel=3,
        )


def load_sb3(path: str | os.PathLike, vecnormalize_path: str | os.PathLike | None = None,
             algo: str | None = None, time_feature: int | None = None) -> TensorDictModule:
    """Load an SB3 ``.zip`` or an RL-Zoo run folder as a deterministic ``TensorDictModule``.

    Safe for untrusted files: nothing is unpickled with cloudpickle and no code from the files
    runs (see the module docstring); stable-baselines3 is not needed.

    Args:
        path: the SB3 ``.zip`` checkpoint, or an RL-Zoo run folder ``ALGO/ENV_N`` holding
            ``ENV.zip`` and ``ENV/config.yml`` (+ ``vecnormalize.pkl``): then the config's
            ``normalize`` and ``env_wrapper`` (``TimeFeatureWrapper``) are applied as RL-Zoo does.
        vecnormalize_path: a ``vecnormalize.pkl`` whose observation statistics are applied before
            the policy (overrides the run folder's).
        algo: algorithm name (``"PPO"``, ``"A2C"``, ``"SAC"``, ``"TD3"``, ``"TQC"``, ``"TRPO"``,
            ...); from the run folder's name or the checkpoint if ``None``.
        time_feature: ``max_steps`` of a ``TimeFeatureWrapper`` the policy was trained with
            (overrides the run folder's config).

    Returns:
        A ``TensorDictModule`` (in_keys ``["observation"]``, plus ``"step_count"`` with a time
        feature; out_keys ``["action"]``) wrapping an :class:`SB3PolicyNet`, whose actions equal
        ``model.predict(obs, deterministic=True)``; attributes ``name``, ``algo``, ``obs_dim``
        (the env's, without the time feature), ``act_dim``, ``time_feature``, ``path``.

    Raises:
        FileNotFoundError: a file is missing.
        ValueError: unsupported checkpoint (non-Box spaces, recurrent or non-MLP policy, unknown
            algo, wrappers that cannot be reproduced) or a malformed file.

    Examples:
        >>> policy = load_sb3("../shared/sb3-zoo/ppo/Swimmer-v3_1")  # doctest: +SKIP
        >>> policy.in_keys, policy.obs_dim, policy.time_feature  # doctest: +SKIP
        (['observation', 'step_count'], 8, 1000)
    """
    path = Path(os.path.expanduser(str(path)))
    name = path.stem
    if path.is_dir():
        from .rl_zoo import find_rl_zoo_run

        run = find_rl_zoo_run(path)
        path = run.model
        if vecnormalize_path is None:
            vecnormalize_path = run.vecnormalize
        if time_feature is None:
            time_feature = run.time_feature
        if algo is None and run.algo in SB3_ALGOS:
            algo = run.algo
        name = f"{run.algo.lower()}_{run.model.parent.name}"
    elif not path.is_file():
        raise FileNotFoundError(f"SB3 checkpoint not found: {path}")
    elif vecnormalize_path is None and time_feature is None:
        _warn_if_run_folder(path)
    stats = load_vecnormalize(Path(vecnormalize_path)) if vecnormalize_path is not None else None
    ckpt = read_sb3_zip(path)
    algo = (algo or infer_sb3_algo(ckpt)).upper()
    if algo not in SB3_ALGOS:
        raise ValueError(f"unknown SB3 algorithm {algo!r}; expected one of {sorted(SB3_ALGOS)}")
    mlp, squash = _network(ckpt, SB3_ALGOS[algo])
    if time_feature is not None:
        time_feature = check_max_steps(time_feature, f"{path}: time_feature")
        if len(ckpt.obs_shape) != 1:
            raise ValueError(f"{path}: a time feature needs 1-D observations, got {ckpt.obs_shape}")
    try:
        net = SB3PolicyNet(mlp, ckpt.act_low, ckpt.act_high, squash, ckpt.obs_shape, stats, time_feature)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    in_keys = [OBSERVATION] if time_feature is None else [OBSERVATION, STEP_COUNT]
    module = TensorDictModule(net, in_keys=in_keys, out_keys=[ACTION])
    module.name = name
    module.algo = algo
    module.obs_dim = int(np.prod(ckpt.obs_shape)) - (time_feature is not None)
    module.act_dim = len(ckpt.act_low)
    module.time_feature = time_feature
    module.env_id = None
    module.path = str(path)
    return module
