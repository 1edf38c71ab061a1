"""Test helpers: an independent numpy implementation of the mlp-policy/1 format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def numpy_policy(json_path: Path):
    """Return f(obs: np.ndarray[..., obs_dim], t=None) -> np.ndarray[..., act_dim] following the
    README; ``t`` (steps since reset, an int or an array [...]) is needed by time-feature policies."""
    meta = json.loads(Path(json_path).read_text())
    arrays = dict(np.load(Path(json_path).with_suffix(".npz")))

    def f(obs, t=None):
        x = np.asarray(obs, dtype=np.float32)
        if meta.get("time_feature"):
            assert t is not None, "a time-feature policy needs t"
            n = meta["time_feature"]["max_steps"]
            feature = (1.0 - np.broadcast_to(np.asarray(t, np.float64), x.shape[:-1]) / n)
            x = np.concatenate([x, feature.astype(np.float32)[..., None]], axis=-1)
        norm = meta.get("obs_norm")
        if norm:
            mean = arrays[norm["mean"]].astype(np.float32)
            var = arrays[norm["var"]].astype(np.float32)
            x = np.clip((x - mean) / np.sqrt(var + np.float32(norm["epsilon"])), -norm["clip"], norm["clip"])
        for layer in meta["layers"]:
            x = np.einsum("...i,oi->...o", x, arrays[layer["weight"]].astype(np.float32))
            x = (x + arrays[layer["bias"]]).astype(np.float32)
            act = layer["activation"]
            if act == "relu":
                x = np.maximum(x, 0.0)
            elif act == "tanh":
                x = np.tanh(x)
            elif act == "clip":
                x = np.clip(x, -1.0, 1.0)
            else:
                raise AssertionError(act)
        return x

    return f, meta


def write_policy(directory: Path, name: str = "p", obs_dim: int = 4, act_dim: int = 2,
                 hidden: int = 5, activations=("tanh", "clip"), obs_norm: bool = True, seed: int = 0,
                 **overrides) -> Path:
    """Write a small random mlp-policy/1 policy; overrides replace top-level JSON keys."""
    rng = np.random.default_rng(seed)
    dims = [obs_dim] + [hidden] * (len(activations) - 1) + [act_dim]
    arrays, layers = {}, []
    for i, act in enumerate(activations):
        arrays[f"l{i}.w"] = rng.standard_normal((dims[i + 1], dims[i])).astype(np.float32)
        arrays[f"l{i}.b"] = rng.standard_normal(dims[i + 1]).astype(np.float32)
        layers.append({"weight": f"l{i}.w", "bias": f"l{i}.b", "activation": act})
    meta = {"format": "mlp-policy/1", "name": name, "env_id": "Test-v0", "obs_dim": obs_dim,
            "act_dim": act_dim, "layers": layers, "output_range": [-1.0, 1.0], "time_feature": None,
            "obs_norm": None}
    if obs_norm:
        arrays["m"] = rng.standard_normal(obs_dim).astype(np.float32)
        arrays["v"] = rng.uniform(0.5, 2.0, obs_dim).astype(np.float32)
        meta["obs_norm"] = {"mean": "m", "var": "v", "epsilon": 1e-8, "clip": 2.0}
    meta.update(overrides)
    directory.mkdir(parents=True, exist_ok=True)
    np.savez(directory / f"{name}.npz", **arrays)
    (directory / f"{name}.json").write_text(json.dumps(meta))
    return directory / f"{name}.json"


def reference_values(readme: Path) -> dict[tuple[str, str], dict[str, tuple[float, float]]]:
    """The reference tables of a shared README, ``{(first cell, second cell): {"undiscounted":
    (mean, spread), "discounted": (mean, spread)}}``, read from rows ``| a | b | M ± S | M ± S |``.
    A spread is at least half a unit of the mean's last printed digit (``421 ± 0`` is 421 +- 0.5)."""
    import re

    num = r"(-?[\d.]+)\s*±\s*([\d.]+)"
    row = re.compile(rf"^\|\s*`?([^|`]+?)`?\s*\|\s*([^|]+?)\s*\|\s*{num}\s*\|\s*{num}\s*\|\s*$")
    out = {}
    for line in Path(readme).read_text().splitlines():
        m = row.match(line.strip())
        if m:
            a, b, u, us, d, ds = m.groups()
            out[(a, b)] = {"undiscounted": (float(u), _spread(u, us)), "discounted": (float(d), _spread(d, ds))}
    return out


def _spread(mean: str, spread: str) -> float:
    decimals = len(mean.split(".")[1]) if "." in mean else 0
    return max(float(spread), 0.5 * 10.0 ** -decimals)


def assert_agrees(values, reference: tuple[float, float], what: str) -> None:
    """The mean of ``values`` (independent episodes) agrees with a README reference ``(mean, spread)``.

    The READMEs' spreads are standard errors of their 10-episode means (checked: the Swimmer ppo
    episodes with reset seeds 0..9 give 55.01 +- 0.21, the README's 55.0 +- 0.2), so two
    independent estimates agree when they differ by less than 3 combined standard errors.
    """
    values = np.asarray(values, dtype=np.float64)
    mean = values.mean()
    se = values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else 0.0
    ref, ref_se = reference
    tol = 3.0 * float(np.hypot(ref_se, se))
    assert abs(mean - ref) <= tol, f"{what}: {mean:.3f} +- {se:.3f} vs reference {ref} +- {ref_se} (tolerance {tol:.3f})"
