"""Seeded perturbations of deterministic policies, and trivial reference policies.

Every class here is a ``tensordict.nn.TensorDictModuleBase`` that reads ``"observation"`` and
writes ``"action"``. Random draws come from the module's own ``torch.Generator`` (one per
device, created on first use from ``seed``), so two modules built with the same seed produce the
same actions for the same sequence of calls, independently of the global torch RNG. Call
``reset_rng()`` to restart the stream.
"""

from __future__ import annotations

import copy
import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

__all__ = ["GaussianNoise", "EpsilonRandom", "ParameterNoise", "RandomPolicy", "ZeroPolicy", "reset_policy_rng"]


def _check_number(name: str, value, low=None, high=None) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if low is not None and v < low:
        raise ValueError(f"{name} must be >= {low}, got {v}")
    if high is not None and v > high:
        raise ValueError(f"{name} must be <= {high}, got {v}")
    return v


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int):
        try:
            if float(seed) != int(seed):
                raise ValueError
            seed = int(seed)
        except (TypeError, ValueError):
            raise TypeError(f"seed must be an integer, got {seed!r}") from None
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return seed


def _bounds(low, high) -> tuple[torch.Tensor, torch.Tensor]:
    lo = torch.as_tensor(low, dtype=torch.float32).detach().clone()
    hi = torch.as_tensor(high, dtype=torch.float32).detach().clone()
    if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        raise ValueError(f"action bounds must be finite, got low={low!r}, high={high!r}")
    try:
        torch.broadcast_shapes(lo.shape, hi.shape)
    except RuntimeError:
        raise ValueError(
            f"low and high must broadcast together, got shapes {tuple(lo.shape)} and {tuple(hi.shape)}"
        ) from None
    if (lo > hi).any():
        raise ValueError(f"low must be <= high elementwise, got low={low!r}, high={high!r}")
    return lo, hi


class _SeededModule(TensorDictModuleBase):
    """Base class: an own, device-aware generator stream per device."""

    def __init__(self, seed: int):
        super().__init__()
        self.seed = _check_seed(seed)
        self._generators: dict[str, torch.Generator] = {}

    def reset_rng(self, seed: int | None = None) -> None:
        """Restart the random stream (from ``seed`` if given, else the construction seed)."""
        if seed is not None:
            self.seed = _check_seed(seed)
        self._generators = {}

    def _generator(self, device: torch.device) -> torch.Generator:
        key = str(device)
        gen = self._generators.get(key)
        if gen is None:
            gen = torch.Generator(device=device)
            gen.manual_seed(self.seed)
            self._generators[key] = gen
        return gen

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_generators"] = {}
        return state


class _Wrapper(_SeededModule):
    def __init__(self, policy: nn.Module, seed: int):
        super().__init__(seed)
        if not isinstance(policy, TensorDictModuleBase):
            raise TypeError(
                f"policy must be a tensordict.nn.TensorDictModuleBase reading 'observation' and "
                f"writing 'action', got {type(policy).__name__}"
            )
        self.policy = policy
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys) if "action" in policy.out_keys else [*policy.out_keys, "action"]
        for attr in ("env_id", "obs_dim", "act_dim"):
            if hasattr(policy, attr):
                setattr(self, attr, getattr(policy, attr))


class GaussianNoise(_Wrapper):
    """Gaussian action noise: ``action = clip(policy(obs) + sigma * N(0, I), low, high)``.

    Args:
        policy: the base policy (TensorDictModuleBase writing ``"action"``).
        sigma: noise standard deviation (>= 0; 0 gives the base policy's actions, clipped).
        low, high: action bounds, floats or tensors broadcastable to the action.
        seed: seed of this module's own random stream.

    Examples:
        >>> noisy = GaussianNoise(ZeroPolicy(3), sigma=0.5, low=-1.0, high=1.0, seed=0)
        >>> td = noisy(TensorDict(observation=torch.zeros(4, 11), batch_size=[4]))
        >>> bool(td["action"].abs().max() <= 1.0)
        True
    """

    def __init__(self, policy, sigma: float, low, high, seed: int = 0):
        super().__init__(policy, seed)
        self.sigma = _check_number("sigma", sigma, low=0.0)
        lo, hi = _bounds(low, high)
        self.register_buffer("low", lo)
        self.register_buffer("high", hi)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        action = tensordict.get("action")
        noise = torch.randn(
            action.shape, generator=self._generator(action.device), device=action.device, dtype=action.dtype
        )
        action = torch.clamp(action + self.sigma * noise, self.low.to(action), self.high.to(action))
        tensordict.set("action", action)
        return tensordict

    def extra_repr(self) -> str:
        return f"sigma={self.sigma}, seed={self.seed}"


class EpsilonRandom(_Wrapper):
    """Epsilon-random actions: each row independently, with probability ``epsilon``, gets a uniform
    random action in ``[low, high]`` instead of the policy's action.

    Args:
        policy: the base policy (TensorDictModuleBase writing ``"action"``).
        epsilon: probability of a random action, in [0, 1].
        low, high: action bounds, floats or tensors broadcastable to the action.
        seed: seed of this module's own random stream.

    Examples:
        >>> explore = EpsilonRandom(ZeroPolicy(3), epsilon=0.5, low=-1.0, high=1.0, seed=1)
        >>> explore(TensorDict(observation=torch.zeros(8, 11), batch_size=[8]))["action"].shape
        torch.Size([8, 3])
    """

    def __init__(self, policy, epsilon: float, low, high, seed: int = 0):
        super().__init__(policy, seed)
        self.epsilon = _check_number("epsilon", epsilon, low=0.0, high=1.0)
        lo, hi = _bounds(low, high)
        self.register_buffer("low", lo)
        self.register_buffer("high", hi)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        action = tensordict.get("action")
        gen = self._generator(action.device)
        kw = {"generator": gen, "device": action.device, "dtype": action.dtype}
        u = torch.rand(action.shape[:-1], **kw)
        rand = torch.rand(action.shape, **kw)
        low, high = self.low.to(action), self.high.to(action)
        random_action = low + (high - low) * rand
        mask = (u < self.epsilon).unsqueeze(-1)
        tensordict.set("action", torch.where(mask, random_action, action))
        return tensordict

    def extra_repr(self) -> str:
        return f"epsilon={self.epsilon}, seed={self.seed}"


class ParameterNoise(_Wrapper):
    """Parameter-space noise: a deep copy of ``policy`` whose floating-point parameters get
    ``std * N(0, 1)`` added once, at construction. The original policy is left untouched and
    actions are deterministic afterwards. Buffers (e.g. observation statistics) are not perturbed.

    Args:
        policy: the base policy (TensorDictModuleBase writing ``"action"``).
        std: standard deviation of the weight noise (>= 0).
        seed: seed of the noise (drawn on CPU, so the perturbed weights do not depend on the device).

    Examples:
        >>> base = load_policy("../shared/zoo/Hopper-v5/ppo.json")  # doctest: +SKIP
        >>> perturbed = ParameterNoise(base, std=0.05, seed=0)  # doctest: +SKIP
    """

    def __init__(self, policy, std: float, seed: int = 0):
        super().__init__(policy, seed)
        self.std = _check_number("std", std, low=0.0)
        self.policy = copy.deepcopy(policy)
        gen = torch.Generator(device="cpu")
        gen.manual_seed(self.seed)
        with torch.no_grad():
            for p in self.policy.parameters():
                if p.is_floating_point():
                    noise = torch.randn(p.shape, generator=gen, dtype=p.dtype)
                    p.add_(self.std * noise.to(p.device))
        for p in self.policy.parameters():
            p.requires_grad_(False)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.policy(tensordict)

    def extra_repr(self) -> str:
        return f"std={self.std}, seed={self.seed}"


def _batch_shape_and_device(tensordict: TensorDictBase, key) -> tuple[torch.Size, torch.device]:
    obs = tensordict.get(key, None)
    if obs is not None:
        return obs.shape[:-1], obs.device
    device = tensordict.device if tensordict.device is not None else torch.device("cpu")
    return tensordict.batch_size, device


def _check_act_dim(act_dim) -> int:
    if isinstance(act_dim, bool) or not isinstance(act_dim, int) or act_dim <= 0:
        raise ValueError(f"act_dim must be a positive integer, got {act_dim!r}")
    return act_dim


class RandomPolicy(_SeededModule):
    """Uniform random actions in ``[low, high]``, shaped like the observation's batch dims.

    Args:
        act_dim: action dimension.
        low, high: action bounds, floats or tensors broadcastable to ``[act_dim]``.
        seed: seed of this module's own random stream.

    Examples:
        >>> policy = RandomPolicy(3, seed=0)
        >>> policy(TensorDict(observation=torch.zeros(2, 5, 11), batch_size=[2, 5]))["action"].shape
        torch.Size([2, 5, 3])
    """

    def __init__(self, act_dim: int, low=-1.0, high=1.0, seed: int = 0):
        super().__init__(seed)
        self.act_dim = _check_act_dim(act_dim)
        lo, hi = _bounds(low, high)
        try:
            ok = torch.broadcast_shapes(lo.shape, hi.shape, (act_dim,)) == (act_dim,)
        except RuntimeError:
            ok = False
        if not ok:
            raise ValueError(
                f"low/high of shapes {tuple(lo.shape)}, {tuple(hi.shape)} do not fit act_dim={act_dim}"
            )
        self.register_buffer("low", lo)
        self.register_buffer("high", hi)
        self.in_keys = ["observation"]
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch, device = _batch_shape_and_device(tensordict, "observation")
        u = torch.rand((*batch, self.act_dim), generator=self._generator(device), device=device)
        low, high = self.low.to(u), self.high.to(u)
        tensordict.set("action", low + (high - low) * u)
        return tensordict

    def extra_repr(self) -> str:
        return f"act_dim={self.act_dim}, seed={self.seed}"


class ZeroPolicy(TensorDictModuleBase):
    """Always the zero action, shaped like the observation's batch dims.

    Args:
        act_dim: action dimension.

    Examples:
        >>> ZeroPolicy(3)(TensorDict(observation=torch.zeros(4, 11), batch_size=[4]))["action"].sum()
        tensor(0.)
    """

    def __init__(self, act_dim: int):
        super().__init__()
        self.act_dim = _check_act_dim(act_dim)
        self.in_keys = ["observation"]
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch, device = _batch_shape_and_device(tensordict, "observation")
        tensordict.set("action", torch.zeros((*batch, self.act_dim), device=device))
        return tensordict

    def extra_repr(self) -> str:
        return f"act_dim={self.act_dim}"


def reset_policy_rng(policy) -> None:
    """Rewind every seeded random part of ``policy`` (modules with ``reset_rng()``, e.g. the
    perturbations here) to its own seed, so that the same call gives the same result.

    ``collect``, ``true_value`` and ``evaluate`` call it before using a policy.

    Examples:
        >>> from torchrl_pcm.policies import RandomPolicy
        >>> pol = RandomPolicy(2, seed=0)
        >>> td = TensorDict({"observation": torch.zeros(3, 4)}, [3])
        >>> a = pol(td.clone())["action"]; reset_policy_rng(pol)
        >>> torch.equal(a, pol(td.clone())["action"])
        True
    """
    mods = policy.modules() if isinstance(policy, torch.nn.Module) else [policy]
    for m in mods:
        if callable(getattr(m, "reset_rng", None)):
            m.reset_rng()
