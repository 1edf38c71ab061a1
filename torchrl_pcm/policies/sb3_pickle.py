"""Read a Stable-Baselines3 ``vecnormalize.pkl`` without running the code it names.

``VecNormalize.save`` pickles the whole wrapper: its statistics, and also the (gym or gymnasium)
observation and action spaces. A plain ``pickle.load`` imports and runs whatever the file names,
and needs ``gym`` for RL-Zoo's older files. :class:`RestrictedUnpickler` allows only numpy
arrays, dtypes and scalars; the SB3 classes ``VecNormalize`` and ``RunningMeanStd`` and the
gym/gymnasium spaces (with the numpy random generators they hold) are replaced by inert stand-ins
that only keep their pickled attributes. Anything else is refused.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np

__all__ = ["RestrictedUnpickler", "VecNormalizeStats", "load_vecnormalize"]


class _Inert:
    """Stand-in for a pickled object: keeps the attributes it is given, runs nothing."""

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[1], dict):
            state = {**(state[0] or {}), **state[1]}  # (dict, slots) form
        if isinstance(state, dict):
            self.__dict__.update(state)
        else:
            self.__dict__["_state"] = state


class _VecNormalize(_Inert):
    pass


class _RunningMeanStd(_Inert):
    pass


class _Space(_Inert):
    pass


class _RandomState(_Inert):
    pass


# numpy's own reconstructors, whichever module this numpy version keeps them in
_RECONSTRUCT = np.zeros(1).__reduce__()[0]
_SCALAR = np.float64(0).__reduce__()[0]

_ALLOWED = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("numpy.core.multiarray", "_reconstruct"): _RECONSTRUCT,
    ("numpy._core.multiarray", "_reconstruct"): _RECONSTRUCT,
    ("numpy.core.multiarray", "scalar"): _SCALAR,
    ("numpy._core.multiarray", "scalar"): _SCALAR,
    ("stable_baselines3.common.vec_env.vec_normalize", "VecNormalize"): _VecNormalize,
    ("stable_baselines3.common.running_mean_std", "RunningMeanStd"): _RunningMeanStd,
}
_SPACE_MODULES = ("gym.spaces.", "gymnasium.spaces.")
#: what a space's seeded numpy RNG pickles to (all read as an inert stand-in)
_RNG_NAMES = ("__randomstate_ctor", "__generator_ctor", "__bit_generator_ctor", "__pyx_unpickle_SeedSequence",
              "MT19937", "PCG64", "PCG64DXSM", "Philox", "SFC64", "SeedSequence", "Generator", "RandomState")


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler for VecNormalize files that imports nothing beyond numpy's array types.

    Examples:
        >>> import io, pickle
        >>> RestrictedUnpickler(io.BytesIO(pickle.dumps(np.arange(3.0)))).load()
        array([0., 1., 2.])
        >>> RestrictedUnpickler(io.BytesIO(pickle.dumps(print))).load()
        Traceback (most recent call last):
        ...
        _pickle.UnpicklingError: refusing to load builtins.print: a VecNormalize file holds only numpy arrays, SB3 statistics and spaces
    """

    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if module.startswith(_SPACE_MODULES) and name.isidentifier():
            return _Space
        if module.startswith("numpy.random.") and name in _RNG_NAMES:  # a space's seeded RNG
            return _RandomState
        return self._refuse(module, name)

    @staticmethod
    def _refuse(module: str, name: str):
        raise pickle.UnpicklingError(
            f"refusing to load {module}.{name}: a VecNormalize file holds only numpy arrays, SB3 "
            f"statistics and spaces"
        )


class VecNormalizeStats:
    """The observation statistics of a VecNormalize file.

    Attributes:
        mean, var: ``obs_rms`` mean and variance (float64 arrays, the observation's shape).
        epsilon, clip_obs: VecNormalize's ``epsilon`` and ``clip_obs``.
        norm_obs: whether the file normalises observations at all.
    """

    def __init__(self, mean, var, epsilon: float, clip_obs: float, norm_obs: bool = True):
        self.mean = np.asarray(mean, dtype=np.float64)
        self.var = np.asarray(var, dtype=np.float64)
        self.epsilon = float(epsilon)
        self.clip_obs = float(clip_obs)
        self.norm_obs = bool(norm_obs)

    def __repr__(self) -> str:
        return (f"VecNormalizeStats(shape={self.mean.shape}, epsilon={self.epsilon}, "
                f"clip_obs={self.clip_obs}, norm_obs={self.norm_obs})")


def load_vecnormalize(path: str | os.PathLike) -> VecNormalizeStats:
    """Observation statistics from a ``vecnormalize.pkl`` (``VecNormalize.save``), read with
    :class:`RestrictedUnpickler`: no SB3, gym or other code is imported or run.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a VecNormalize file, dict observations, or the file names code other
            than numpy arrays, SB3 statistics and spaces.

    Examples:
        >>> stats = load_vecnormalize("../shared/sb3-zoo/ppo/Hopper-v3_1/Hopper-v3/vecnormalize.pkl")  # doctest: +SKIP
        >>> stats.mean.shape, stats.clip_obs  # doctest: +SKIP
        ((11,), 10.0)
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"VecNormalize file not found: {path}")
    try:
        with path.open("rb") as f:
            obj = RestrictedUnpickler(f).load()
    except (pickle.UnpicklingError, EOFError, AttributeError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: cannot read VecNormalize statistics: {err}") from err
    if not isinstance(obj, _VecNormalize):
        raise ValueError(f"{path}: expected a pickled VecNormalize, got {type(obj).__name__}")
    rms = getattr(obj, "obs_rms", None)
    if isinstance(rms, dict):
        raise ValueError(f"{path}: dict observation spaces are not supported")
    if not isinstance(rms, _RunningMeanStd) or not hasattr(rms, "mean") or not hasattr(rms, "var"):
        raise ValueError(f"{path}: no obs_rms (mean/var) found; is this a VecNormalize .pkl?")
    try:
        return VecNormalizeStats(rms.mean, rms.var, getattr(obj, "epsilon", 1e-8),
                                 getattr(obj, "clip_obs", 10.0), getattr(obj, "norm_obs", True))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: malformed VecNormalize statistics: {err}") from err
