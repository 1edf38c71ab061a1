"""Load deterministic MLP policies stored in the ``mlp-policy/1`` format.

A policy is a pair ``NAME.json`` (how to apply it) + ``NAME.npz`` (float32 arrays)::

    x = observation                                    # [..., obs_dim]
    if obs_norm: x = clip((x - mean) / sqrt(var + epsilon), -clip, clip)
    for layer in layers:
        x = act(x @ weight.T + bias)                   # act: relu | tanh | clip(-1, 1)
    action = x                                         # [..., act_dim]

With ``"time_feature": {"max_steps": N}`` the input is first extended to
``concat(observation, [1 - t / N])``, ``t`` read from the TorchRL key ``"step_count"`` (see
:mod:`torchrl_pcm.policies.time_feature`); the normalisation then covers the extended vector.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_pcm.keys import ACTION, OBSERVATION, STEP_COUNT

from .time_feature import append_time_feature, check_max_steps

FORMAT = "mlp-policy/1"
ACTIVATIONS = ("relu", "tanh", "clip")

__all__ = ["FORMAT", "MLPPolicyNet", "load_policy", "resolve_policy_paths"]


class _Clip(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.clamp(-1.0, 1.0)


def _activation(name: str) -> nn.Module:
    return {"relu": nn.ReLU, "tanh": nn.Tanh, "clip": _Clip}[name]()


class MLPPolicyNet(nn.Module):
    """The network of an ``mlp-policy/1`` policy: observation normalisation + MLP.

    Takes a float tensor ``[..., obs_dim]`` (any leading batch dims, cast to float32) and returns
    float32 actions ``[..., act_dim]``. Weights are ``nn.Linear`` parameters and the normalisation
    statistics are buffers, so ``.to(device)`` moves everything.

    Args:
        linears: the ``nn.Linear`` layers, in order.
        activations: one activation name per layer (``"relu"``, ``"tanh"`` or ``"clip"``).
        obs_mean, obs_var: normalisation statistics ``[obs_dim]`` or ``None`` for no normalisation.
        obs_epsilon, obs_clip: the ``epsilon`` and ``clip`` of the normalisation.
        time_feature: ``max_steps`` of a time feature, or ``None``; with one, ``forward`` takes
            ``(observation, step_count)`` and the first layer sees ``obs_dim + 1`` inputs.

    Examples:
        >>> net = MLPPolicyNet([nn.Linear(4, 2)], ["tanh"])
        >>> net(torch.zeros(5, 3, 4)).shape
        torch.Size([5, 3, 2])
        >>> timed = MLPPolicyNet([nn.Linear(5, 2)], ["tanh"], time_feature=1000)
        >>> timed(torch.zeros(3, 4), torch.zeros(3, 1, dtype=torch.long)).shape
        torch.Size([3, 2])
    """

    def __init__(
        self,
        linears: list[nn.Linear],
        activations: list[str],
        obs_mean: torch.Tensor | None = None,
        obs_var: torch.Tensor | None = None,
        obs_epsilon: float = 1e-8,
        obs_clip: float = 10.0,
        time_feature: int | None = None,
    ):
        super().__init__()
        if len(linears) != len(activations):
            raise ValueError(f"got {len(linears)} layers but {len(activations)} activations")
        for a in activations:
            if a not in ACTIVATIONS:
                raise ValueError(f"unknown activation {a!r}; expected one of {ACTIVATIONS}")
        self.layers = nn.ModuleList(linears)
        self.activation_names = list(activations)
        self.activations = nn.ModuleList(_activation(a) for a in activations)
        self.obs_norm = obs_mean is not None
        if self.obs_norm:
            self.register_buffer("obs_mean", torch.as_tensor(obs_mean, dtype=torch.float32))
            self.register_buffer("obs_var", torch.as_tensor(obs_var, dtype=torch.float32))
        else:
            self.obs_mean = self.obs_var = None
        self.obs_epsilon = float(obs_epsilon)
        self.obs_clip = float(obs_clip)
        self.time_feature = None if time_feature is None else check_max_steps(time_feature)

    def forward(self, observation: torch.Tensor, step_count: torch.Tensor | None = None) -> torch.Tensor:
        x = observation.to(self.layers[0].weight.dtype)
        if self.time_feature is not None:
            x = append_time_feature(x, step_count, self.time_feature)
        if self.obs_norm:
            x = (x - self.obs_mean) / torch.sqrt(self.obs_var + self.obs_epsilon)
            x = x.clamp(-self.obs_clip, self.obs_clip)
        for layer, act in zip(self.layers, self.activations):
            x = act(layer(x))
        return x


def resolve_policy_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """``(json_path, npz_path)`` for a policy given as ``NAME.json``, ``NAME.npz`` or ``NAME``.

    Args:
        path: path to the ``.json`` file, the ``.npz`` file, or their common stem.

    Examples:
        >>> resolve_policy_paths("zoo/Hopper-v5/ppo")
        (PosixPath('zoo/Hopper-v5/ppo.json'), PosixPath('zoo/Hopper-v5/ppo.npz'))
    """
    p = Path(path)
    if p.suffix in (".json", ".npz"):
        stem = p.with_suffix("")
    else:
        stem = p
    return Path(f"{stem}.json"), Path(f"{stem}.npz")


def _require(meta: dict, key: str, where: Path):
    if key not in meta:
        raise ValueError(f"{where}: missing key {key!r} required by the {FORMAT} format")
    return meta[key]


def load_policy(path: str | os.PathLike, factory=None, env_id: str | None = None) -> TensorDictModule:
    """Load an ``mlp-policy/1`` policy as a ``TensorDictModule`` reading ``"observation"``
    (and ``"step_count"`` for a policy with a time feature); ``.pt``/``.pth`` files go to
    :func:`~torchrl_pcm.policies.torch_file.load_torch_policy`.

    Args:
        path: the policy's ``.json`` file (its arrays are in the ``.npz`` file beside it); the
            ``.npz`` path or the common stem are accepted too. A ``.pt``/``.pth`` file is a
            ``torch.save`` checkpoint: a ``state_dict`` (needs ``factory``) or a whole module
            (unpickling runs code from the file: trusted files only).
        factory: for a ``state_dict`` file, the code that builds its module: a callable or
            ``"package.module:make_actor"``, called with no arguments or with ``env_id``.
        env_id: passed to a factory that takes it.

    Returns:
        A ``tensordict.nn.TensorDictModule`` with ``in_keys=["observation"]`` (or
        ``["observation", "step_count"]`` when the JSON has a ``time_feature``: then an input
        without ``"step_count"`` raises a ``KeyError`` saying to add
        ``torchrl.envs.StepCounter()`` to the env) and ``out_keys=["action"]`` wrapping an
        :class:`MLPPolicyNet` (float32, any leading batch dims). The attributes ``name``,
        ``env_id``, ``obs_dim`` (without the time feature), ``act_dim``, ``time_feature``
        (``max_steps`` or ``None``), ``path`` and ``metadata`` (the parsed JSON) describe it.

    Raises:
        FileNotFoundError: the ``.json`` or ``.npz`` file does not exist.
        ValueError: wrong ``format``, missing keys or arrays, shapes that disagree with
            ``obs_dim``/``act_dim``, or an unknown activation (the message names the file).

    Examples:
        >>> policy = load_policy("../shared/zoo/Hopper-v5/ppo.json")  # doctest: +SKIP
        >>> policy(TensorDict(observation=torch.zeros(4, 11), batch_size=[4]))["action"].shape  # doctest: +SKIP
        torch.Size([4, 3])
        >>> actor = load_policy("actor.pt", factory="my_pkg.nets:make_actor")  # doctest: +SKIP
    """
    if Path(path).suffix in (".pt", ".pth"):
        from .torch_file import load_torch_policy

        return load_torch_policy(path, factory=factory, env_id=env_id)
    if factory is not None:
        raise ValueError(f"{path}: factory= applies to .pt/.pth state_dict files only")
    json_path, npz_path = resolve_policy_paths(path)
    if not json_path.is_file():
        raise FileNotFoundError(f"policy file not found: {json_path} (expected an {FORMAT} .json)")
    if not npz_path.is_file():
        raise FileNotFoundError(f"policy arrays not found: {npz_path} (the .npz beside {json_path.name})")
    try:
        meta = json.loads(json_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{json_path}: not valid JSON ({err})") from err
    if not isinstance(meta, dict):
        raise ValueError(f"{json_path}: expected a JSON object, got {type(meta).__name__}")
    fmt = meta.get("format")
    if fmt != FORMAT:
        raise ValueError(f"{json_path}: unsupported format {fmt!r}; expected {FORMAT!r}")
    obs_dim = int(_require(meta, "obs_dim", json_path))
    act_dim = int(_require(meta, "act_dim", json_path))
    layers_meta = _require(meta, "layers", json_path)
    if not isinstance(layers_meta, list) or not layers_meta:
        raise ValueError(f"{json_path}: 'layers' must be a non-empty list")
    time_feature = meta.get("time_feature")
    if time_feature in (None, False):
        time_feature = None
    elif not isinstance(time_feature, dict) or "max_steps" not in time_feature:
        raise ValueError(
            f"{json_path}: 'time_feature' must be null or {{\"max_steps\": N}}, got {time_feature!r}"
        )
    else:
        time_feature = check_max_steps(time_feature["max_steps"], f"{json_path}: time_feature")
    # the network's input: the observation, plus the time feature when there is one
    net_in = obs_dim + (time_feature is not None)

    with np.load(npz_path) as npz:
        arrays = {k: npz[k] for k in npz.files}

    def array(key: str, shape: tuple[int, ...], what: str) -> torch.Tensor:
        if key not in arrays:
            raise ValueError(
                f"{npz_path}: missing array {key!r} ({what}); arrays present: {sorted(arrays)}"
            )
        a = arrays[key]
        if tuple(a.shape) != shape:
            raise ValueError(
                f"{npz_path}: array {key!r} ({what}) has shape {tuple(a.shape)}, expected {shape}"
            )
        return torch.as_tensor(np.asarray(a, dtype=np.float32))

    linears, acts = [], []
    in_dim = net_in
    for i, layer in enumerate(layers_meta):
        act = layer.get("activation")
        if act not in ACTIVATIONS:
            raise ValueError(
                f"{json_path}: layer {i} has unknown activation {act!r}; expected one of {ACTIVATIONS}"
            )
        wkey = layer.get("weight")
        bkey = layer.get("bias")
        if wkey is None or bkey is None:
            raise ValueError(f"{json_path}: layer {i} needs 'weight' and 'bias' array names")
        if wkey not in arrays:
            raise ValueError(f"{npz_path}: missing array {wkey!r} (layer {i} weight); arrays present: {sorted(arrays)}")
        w = arrays[wkey]
        if w.ndim != 2 or w.shape[1] != in_dim:
            raise ValueError(
                f"{npz_path}: array {wkey!r} (layer {i} weight) has shape {tuple(w.shape)}, "
                f"expected [out, {in_dim}] (obs_dim={obs_dim}"
                + (", plus 1 for the time feature)" if time_feature and i == 0 else ")")
            )
        out_dim = int(w.shape[0])
        if i == len(layers_meta) - 1 and out_dim != act_dim:
            raise ValueError(
                f"{npz_path}: array {wkey!r} (last layer weight) has shape {tuple(w.shape)}, "
                f"expected ({act_dim}, {in_dim}) (act_dim={act_dim})"
            )
        lin = nn.Linear(in_dim, out_dim)
        with torch.no_grad():
            lin.weight.copy_(array(wkey, (out_dim, in_dim), f"layer {i} weight"))
            lin.bias.copy_(array(bkey, (out_dim,), f"layer {i} bias"))
        linears.append(lin)
        acts.append(act)
        in_dim = out_dim

    norm = meta.get("obs_norm")
    mean = var = None
    eps, clip = 1e-8, 10.0
    if norm:
        mean = array(_require(norm, "mean", json_path), (net_in,), "obs_norm mean")
        var = array(_require(norm, "var", json_path), (net_in,), "obs_norm var")
        eps = float(norm.get("epsilon", 1e-8))
        clip = float(norm.get("clip", 10.0))
    net = MLPPolicyNet(linears, acts, mean, var, eps, clip, time_feature=time_feature)
    in_keys = [OBSERVATION] if time_feature is None else [OBSERVATION, STEP_COUNT]
    module = TensorDictModule(net, in_keys=in_keys, out_keys=[ACTION])
    module.name = str(meta.get("name", json_path.stem))
    module.env_id = meta.get("env_id")
    module.obs_dim = obs_dim
    module.act_dim = act_dim
    module.time_feature = time_feature
    module.path = str(json_path)
    module.metadata = meta
    return module
