"""Built-in policies shipped with the package (``torchrl_pcm/policies/builtin_data/ENV_ID/``).

They are stored in the ``mlp-policy/1`` format and were produced by
``scripts/train_builtin_policies.py`` (linear policies trained by Augmented Random Search); see
``builtin_data/README.md`` for the returns each one reaches. They form ladders of increasing
quality (the number is the ARS iteration): ``hopper_ars_010`` ... ``hopper_ars_300`` for
``Hopper-v5`` and ``halfcheetah_ars_005`` ... ``halfcheetah_ars_100`` for ``HalfCheetah-v5``.
"""

from __future__ import annotations

from pathlib import Path

from tensordict.nn import TensorDictModule

from .zoo import load_policy

BUILTIN_DIR = Path(__file__).resolve().parent / "builtin_data"

__all__ = ["BUILTIN_DIR", "builtin_env_ids", "builtin_policy_names", "builtin_policy_path", "load_builtin_policy"]


def builtin_env_ids() -> list[str]:
    """Environment ids that have built-in policies.

    Examples:
        >>> "Hopper-v5" in builtin_env_ids()
        True
    """
    if not BUILTIN_DIR.is_dir():
        return []
    return sorted(p.name for p in BUILTIN_DIR.iterdir() if p.is_dir() and any(p.glob("*.json")))


def builtin_policy_names(env_id: str) -> list[str]:
    """Names of the built-in policies for ``env_id``, sorted (worst to best for the ARS ladders).

    Args:
        env_id: gymnasium id, e.g. ``"Hopper-v5"``. Unknown ids give an empty list.

    Examples:
        >>> builtin_policy_names("Hopper-v5")[0]
        'hopper_ars_010'
    """
    d = BUILTIN_DIR / env_id
    if not d.is_dir():
        return []
    return sorted(p.stem for p in d.glob("*.json") if p.with_suffix(".npz").is_file())


def builtin_policy_path(env_id: str, name: str) -> Path:
    """Path of the ``.json`` of a built-in policy; ``KeyError`` listing the choices if unknown.

    Args:
        env_id: gymnasium id, e.g. ``"Hopper-v5"``.
        name: policy name from :func:`builtin_policy_names`.

    Examples:
        >>> builtin_policy_path("Hopper-v5", "hopper_ars_300").name
        'hopper_ars_300.json'
    """
    names = builtin_policy_names(env_id)
    if not names:
        raise KeyError(
            f"no built-in policies for env {env_id!r}; environments with built-in policies: "
            f"{builtin_env_ids()}"
        )
    if name not in names:
        raise KeyError(f"unknown built-in policy {name!r} for {env_id}; available: {names}")
    return BUILTIN_DIR / env_id / f"{name}.json"


def load_builtin_policy(env_id: str, name: str) -> TensorDictModule:
    """Load a built-in policy (see :func:`torchrl_pcm.policies.load_policy` for the module).

    Args:
        env_id: gymnasium id, e.g. ``"Hopper-v5"``.
        name: policy name from :func:`builtin_policy_names`.

    Raises:
        KeyError: unknown env or name; the message lists the available names.

    Examples:
        >>> policy = load_builtin_policy("Hopper-v5", "hopper_ars_300")
        >>> policy.obs_dim, policy.act_dim
        (11, 3)
    """
    return load_policy(builtin_policy_path(env_id, name))
