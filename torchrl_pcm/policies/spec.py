"""Command-line policy specifications: ``SOURCE[+PERTURBATION[+...]][@NAME]``."""

from __future__ import annotations

import os
import re
from pathlib import Path

from tensordict.nn import TensorDictModuleBase

from .builtin import builtin_policy_names, load_builtin_policy
from .perturbations import EpsilonRandom, GaussianNoise, ParameterNoise, RandomPolicy, ZeroPolicy
from .zoo import load_policy, resolve_policy_paths

__all__ = ["POLICY_SPEC_HELP", "make_policy", "parse_policy_spec"]

POLICY_SPEC_HELP = """\
Policy spec: SOURCE[+PERTURBATION[+...]][@NAME]
  SOURCE:
    PATH[.json]            an mlp-policy/1 policy (PATH.json + PATH.npz), e.g. ../shared/zoo/Hopper-v5/ppo
    builtin:NAME           a built-in policy, e.g. builtin:hopper_ars_300
    random[,seed=S]        uniform random actions in the action bounds
    zero                   the zero action
    PATH.pt,factory=MODULE:FUNCTION
                           a state_dict file (torch.save(module.state_dict())) loaded into the
                           module FUNCTION builds (called with no arguments, or with env_id);
                           the file is read with weights_only=True; MODULE is imported, so it
                           must be code you trust (--policy-factory sets it for every PATH.pt)
    PATH.pt | PATH.pth     a torch.save(module) file: a TensorDictModuleBase, or an nn.Module
                           mapping observation -> action. Unpickling it runs code from the file
                           (weights_only=False): TRUSTED FILES ONLY
    sb3:PATH.zip[:VECNORMALIZE.pkl]   a Stable-Baselines3 checkpoint
    sb3:DIR                an RL-Zoo run folder ALGO/ENV_N: its config.yml's normalize and
                           TimeFeatureWrapper are applied. SB3 files are read without running
                           code from them (no cloudpickle; stable-baselines3 is not needed)
  PERTURBATION (applied left to right):
    gauss=SIGMA[,seed=S]   Gaussian action noise, clipped to the action bounds
    eps=EPSILON[,seed=S]   with probability EPSILON a uniform random action
    param=STD[,seed=S]     Gaussian noise on the weights (once)
  @NAME                    the policy's name: all of the text after the last '@' (it may hold
                           '+'; default: derived from the spec, e.g. ppo+gauss=0.3)
Examples: builtin:hopper_ars_300+gauss=0.2,seed=1   ../shared/zoo/Hopper-v5/sac+eps=0.5@sac_eps
          sb3:../shared/sb3-zoo/ppo/Swimmer-v3_1   actor.pt,factory=my_pkg.nets:make_actor@actor
"""

_PERTURBATIONS = {"gauss": "sigma", "eps": "epsilon", "param": "std"}
# @NAME is everything after the last '@' when that holds no path separator: a name may contain
# '+' (the derived default, e.g. "ppo+gauss=0.3", is a valid @NAME); an '@' in a directory is not
# a separator ("runs/a@b/ppo")
_NAME_RE = re.compile(r"^[^/\\@]+$")


def _number(text: str, what: str, spec: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"policy spec {spec!r}: {what} must be a number, got {text!r}") from None


def _seed(text: str, spec: str) -> int:
    try:
        seed = int(text)
    except ValueError:
        raise ValueError(f"policy spec {spec!r}: seed must be an integer, got {text!r}") from None
    if seed < 0:
        raise ValueError(f"policy spec {spec!r}: seed must be >= 0, got {seed}")
    return seed


def _options(parts: list[str], spec: str, allowed: set[str]) -> dict[str, str]:
    out = {}
    for part in parts:
        key, sep, value = part.partition("=")
        key = key.strip()
        if not sep or key not in allowed:
            raise ValueError(
                f"policy spec {spec!r}: unknown option {part!r}; expected one of "
                f"{sorted(k + '=...' for k in allowed)}"
            )
        out[key] = value.strip()
    return out


def parse_policy_spec(spec: str) -> tuple[str, list[tuple[str, float, int]], str | None]:
    """Split a spec into ``(source, [(perturbation, value, seed), ...], name or None)``.

    Args:
        spec: a policy spec, see :data:`POLICY_SPEC_HELP`.

    Examples:
        >>> parse_policy_spec("builtin:hopper_ars_300+gauss=0.2,seed=1@noisy")
        ('builtin:hopper_ars_300', [('gauss', 0.2, 1)], 'noisy')
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"policy spec must be a non-empty string, got {spec!r}")
    spec = spec.strip()
    body, name = spec, None
    head, sep, tail = spec.rpartition("@")
    if sep and _NAME_RE.match(tail):
        body, name = head, tail.strip()
        if not name:
            raise ValueError(f"policy spec {spec!r}: empty name after '@'")
    parts = body.split("+")
    source = parts[0].strip()
    if not source:
        raise ValueError(f"policy spec {spec!r}: missing SOURCE before '+'")
    perturbations = []
    for part in parts[1:]:
        items = [s for s in part.split(",")]
        kind, eq, value = items[0].partition("=")
        kind = kind.strip()
        if kind not in _PERTURBATIONS or not eq:
            raise ValueError(
                f"policy spec {spec!r}: unknown perturbation {part!r}; expected gauss=SIGMA, "
                f"eps=EPSILON or param=STD (optionally followed by ,seed=S)"
            )
        v = _number(value.strip(), f"{kind} ({_PERTURBATIONS[kind]})", spec)
        opts = _options(items[1:], spec, {"seed"})
        perturbations.append((kind, v, _seed(opts["seed"], spec) if "seed" in opts else 0))
    return source, perturbations, name


def _act_dim(env_id: str) -> int:
    from torchrl_pcm.envs.factory import env_action_bounds

    return len(env_action_bounds(env_id)[0])


def _source(source: str, env_id: str, spec: str, factory=None):
    """``(module, default name stem)`` for a SOURCE."""
    if source == "zero":
        return ZeroPolicy(_act_dim(env_id)), "zero"
    if source == "random" or source.startswith("random,"):
        opts = _options(source.split(",")[1:], spec, {"seed"})
        seed = _seed(opts["seed"], spec) if "seed" in opts else 0
        return ("random", seed), ("random" if "seed" not in opts else f"random_s{seed}")
    if source.startswith("builtin:"):
        name = source[len("builtin:"):]
        if name not in builtin_policy_names(env_id):
            raise KeyError(
                f"policy spec {spec!r}: unknown built-in policy {name!r} for {env_id}; available: "
                f"{builtin_policy_names(env_id)}"
            )
        return load_builtin_policy(env_id, name), name
    if source.startswith("sb3:"):
        from .sb3 import load_sb3

        rest = os.path.expanduser(source[len("sb3:"):])
        zip_part, sep, vec = rest.partition(".zip:")
        module = load_sb3(zip_part + ".zip", vec or None) if sep else load_sb3(rest)
        return module, module.name
    # PATH.pt[,factory=MODULE:FUNCTION]: split on ",factory=" only, so a PATH may hold commas
    head, sep, tail = source.rpartition(",factory=")
    if sep:
        spec_factory, *rest = tail.split(",")
        if rest:
            raise ValueError(f"policy spec {spec!r}: unexpected {','.join(rest)!r} after factory=; "
                             f"expected PATH.pt,factory=MODULE:FUNCTION")
    else:
        head, spec_factory = source, None
    path = Path(os.path.expanduser(head))
    if path.suffix in (".pt", ".pth"):
        return load_policy(path, factory=spec_factory or factory, env_id=env_id), path.stem
    misspelt = re.search(r"\.pth?,([^/\\]*)$", source)
    if misspelt and not Path(os.path.expanduser(source)).exists():
        _options(misspelt.group(1).split(","), spec, {"factory"})  # e.g. ",factroy=": name it
    path = Path(os.path.expanduser(source))
    json_path, _ = resolve_policy_paths(path)
    if not json_path.is_file():
        raise FileNotFoundError(
            f"policy spec {spec!r}: policy file not found: {json_path} (SOURCE must be an "
            f"mlp-policy/1 path, builtin:NAME, random, zero, a .pt/.pth file, sb3:PATH.zip or sb3:DIR)"
        )
    return load_policy(json_path), json_path.stem


def _fmt(v: float) -> str:
    return f"{v:g}"


def make_policy(spec: str, env_id: str, action_low=-1.0, action_high=1.0,
                factory=None) -> tuple[str, TensorDictModuleBase]:
    """Build ``(name, policy module)`` from a command-line spec (see :data:`POLICY_SPEC_HELP`).

    Args:
        spec: ``SOURCE[+PERTURBATION[+...]][@NAME]``.
        env_id: gymnasium id; used for built-in policies, the action dimension of
            ``random``/``zero``, and to check that a policy with a recorded ``env_id`` matches.
        action_low, action_high: action bounds (floats or tensors) for ``random`` and the noise.
        factory: the default factory for ``PATH.pt`` state_dict files without their own
            ``,factory=`` (a callable or ``"package.module:function"``).

    Returns:
        The policy's name (``@NAME`` or derived from the spec) and a TensorDictModuleBase reading
        ``"observation"`` and writing ``"action"``.

    Raises:
        ValueError: unknown perturbation, bad number, or a policy made for another env.
        KeyError: unknown built-in name.
        FileNotFoundError: missing policy file.

    Examples:
        >>> name, policy = make_policy("builtin:hopper_ars_300+gauss=0.1,seed=2", "Hopper-v5")
        >>> name
        'hopper_ars_300+gauss=0.1,seed=2'
    """
    source, perturbations, name = parse_policy_spec(spec)
    module, stem = _source(source, env_id, spec, factory)
    if isinstance(module, tuple):  # random: needs the action dimension
        module = RandomPolicy(_act_dim(env_id), action_low, action_high, seed=module[1])
    policy_env = getattr(module, "env_id", None)
    if policy_env is not None and policy_env != env_id:
        raise ValueError(
            f"policy spec {spec!r}: the policy was made for {policy_env!r}, not for {env_id!r}"
        )
    derived = [stem]
    for kind, value, seed in perturbations:
        try:
            if kind == "gauss":
                module = GaussianNoise(module, value, action_low, action_high, seed=seed)
            elif kind == "eps":
                module = EpsilonRandom(module, value, action_low, action_high, seed=seed)
            else:
                module = ParameterNoise(module, value, seed=seed)
        except (TypeError, ValueError) as err:
            raise ValueError(f"policy spec {spec!r}: {err}") from err
        derived.append(f"{kind}={_fmt(value)}" + (f",seed={seed}" if seed else ""))
    return (name if name is not None else "+".join(derived)), module
