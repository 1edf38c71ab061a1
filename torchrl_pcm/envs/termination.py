"""Rule-based termination for the gymnasium MuJoCo tasks, computed from the next observation.

A learned model predicts observations, not simulator states, so each rule here is the
simulator's own ``terminated`` rule (read from gymnasium 1.x ``envs/mujoco/*_v5.py`` and
``*_v4.py``) rewritten as a function of the observation returned *after* the step. Gymnasium
evaluates termination on the state after ``do_simulation``, i.e. on what becomes
``("next", "observation")``; no rule needs the current observation or the action.

Rules assume the default constructor arguments (in particular
``exclude_current_positions_from_observation=True``, so ``obs[..., 0]`` is the torso height
for Hopper, Walker2d, Ant and Humanoid). The observation width is checked, which catches most
non-default layouts.

Per task (``x`` is the next observation; intervals are open where gymnasium's code uses ``<``,
although its docs say "closed interval"):

- ``Hopper``: healthy iff ``0.7 < x[0] < inf``, ``-0.2 < x[1] < 0.2`` and every entry of
  ``x[1:]`` in ``(-100, 100)``. The simulator checks the *unclipped* joint velocities against
  100 while the observation clips them to [-10, 10], so a velocity above 100 terminates the
  real env but cannot be seen from the observation (never happens in practice).
  The lower height bound is kept (the reference code lost it).
- ``Walker2d``: healthy iff ``0.8 < x[0] < 2.0`` and ``-1 < x[1] < 1`` (the docs also mention a
  finiteness check; the code has none, and NaN fails the comparisons anyway).
- ``Ant``: healthy iff all entries finite and ``0.2 <= x[0] <= 1.0`` (closed interval in the
  code). The simulator checks finiteness of ``qpos, qvel``; the observation lacks the x/y
  position and adds contact forces, so finiteness is checked on the observation instead.
- ``Humanoid``: healthy iff ``1.0 < x[0] < 2.0``.
- ``InvertedPendulum``: terminated iff any entry is non-finite or ``|x[1]| > 0.2`` (exact: the
  simulator evaluates the same expression on the same observation).
- ``InvertedDoublePendulum``: the simulator terminates when the tip site's height
  ``y <= 1``; ``y`` is not in the observation but follows from it: both links are 0.6 long
  with the first hinge at height 0, and the observation holds ``sin``/``cos`` of both hinge
  angles, so ``y = 0.6 * (cos t1 + cos(t1 + t2)) = 0.6 * (c1 + c1 * c2 - s1 * s2)``. MuJoCo's
  site position comes from the integrator's last RK4 stage rather than the final ``qpos``, so
  this ``y`` differs from the simulator's by about 1e-4; the flag can differ only when ``y`` is
  that close to 1.
- ``HalfCheetah``, ``Swimmer``: never terminate.

Versions: the v4 and v5 rules are identical (same thresholds, same observation indices), so
both are registered. v2/v3 (mujoco-py) are not installed and their source was not checked, so
they are refused.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import torch

__all__ = [
    "TerminationRule",
    "register_termination_fn",
    "supported_env_ids",
    "termination_fn",
]


@dataclasses.dataclass(frozen=True)
class TerminationRule:
    """A vectorised termination rule for one environment id.

    Calling it with ``next_obs`` of shape ``[..., obs_dim]`` returns a bool tensor of shape
    ``[..., 1]`` on the same device (``True`` = terminated). ``obs`` and ``action`` are
    accepted for interface uniformity; the built-in rules ignore them.

    Attributes:
        env_id: the gymnasium id the rule belongs to.
        obs_dims: accepted observation widths (empty tuple: any width).
        rule: function of ``next_obs`` (already validated) returning a bool tensor ``[...]``.
        description: the rule in words, including what the observation cannot show.

    Examples:
        >>> import torch
        >>> rule = termination_fn("Hopper-v5")
        >>> obs = torch.zeros(2, 11); obs[:, 0] = torch.tensor([1.25, 0.5])
        >>> rule(obs).squeeze(-1).tolist()
        [False, True]
    """

    env_id: str
    obs_dims: tuple[int, ...]
    rule: Callable[[torch.Tensor], torch.Tensor]
    description: str = ""

    def __call__(
        self,
        next_obs: torch.Tensor,
        obs: torch.Tensor | None = None,
        action: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Terminated flags ``[..., 1]`` (bool) for ``next_obs`` ``[..., obs_dim]``."""
        if not isinstance(next_obs, torch.Tensor):
            next_obs = torch.as_tensor(next_obs)
        if next_obs.ndim < 1:
            raise ValueError(
                f"{self.env_id} termination: next_obs must have shape [..., obs_dim], got a scalar"
            )
        if not next_obs.is_floating_point():
            raise TypeError(
                f"{self.env_id} termination: next_obs must be a floating tensor, got {next_obs.dtype}"
            )
        if self.obs_dims and next_obs.shape[-1] not in self.obs_dims:
            raise ValueError(
                f"{self.env_id} termination: next_obs has shape {tuple(next_obs.shape)}, expected "
                f"last dim in {self.obs_dims} (default gymnasium constructor arguments, "
                "exclude_current_positions_from_observation=True)"
            )
        done = self.rule(next_obs)
        return done.to(torch.bool).unsqueeze(-1)


def _between_open(x: torch.Tensor, low: float, high: float) -> torch.Tensor:
    # NaN fails both comparisons, so NaN counts as outside (as in gymnasium).
    return (x > low) & (x < high)


def _hopper(x: torch.Tensor) -> torch.Tensor:
    z, angle = x[..., 0], x[..., 1]
    healthy_state = _between_open(x[..., 1:], -100.0, 100.0).all(dim=-1)
    healthy = _between_open(z, 0.7, math.inf) & _between_open(angle, -0.2, 0.2) & healthy_state
    return ~healthy


def _walker2d(x: torch.Tensor) -> torch.Tensor:
    healthy = _between_open(x[..., 0], 0.8, 2.0) & _between_open(x[..., 1], -1.0, 1.0)
    return ~healthy


def _ant(x: torch.Tensor) -> torch.Tensor:
    z = x[..., 0]
    healthy = torch.isfinite(x).all(dim=-1) & (z >= 0.2) & (z <= 1.0)
    return ~healthy


def _humanoid(x: torch.Tensor) -> torch.Tensor:
    return ~_between_open(x[..., 0], 1.0, 2.0)


def _inverted_pendulum(x: torch.Tensor) -> torch.Tensor:
    return ~torch.isfinite(x).all(dim=-1) | (x[..., 1].abs() > 0.2)


def _inverted_double_pendulum(x: torch.Tensor) -> torch.Tensor:
    s1, s2, c1, c2 = x[..., 1], x[..., 2], x[..., 3], x[..., 4]
    tip_height = 0.6 * (c1 + c1 * c2 - s1 * s2)
    return tip_height <= 1.0


def _never(x: torch.Tensor) -> torch.Tensor:
    return torch.zeros(x.shape[:-1], dtype=torch.bool, device=x.device)


_HOPPER = "healthy iff 0.7 < z=obs[0], -0.2 < obs[1] < 0.2, all obs[1:] in (-100, 100)"
_WALKER = "healthy iff 0.8 < z=obs[0] < 2.0 and -1 < obs[1] < 1"
_ANT = "healthy iff obs all finite and 0.2 <= z=obs[0] <= 1.0"
_HUMANOID = "healthy iff 1.0 < z=obs[0] < 2.0"
_IP = "terminated iff obs not all finite or |obs[1]| > 0.2"
_IDP = "terminated iff tip height 0.6*(c1 + c1*c2 - s1*s2) <= 1 (obs[1:5] = s1, s2, c1, c2)"
_NEVER = "never terminates"

_RULES: dict[str, TerminationRule] = {}


def register_termination_fn(
    env_id: str,
    rule: Callable[[torch.Tensor], torch.Tensor],
    obs_dims: tuple[int, ...] = (),
    description: str = "",
    overwrite: bool = False,
) -> TerminationRule:
    """Register a termination rule for ``env_id`` (e.g. a custom task).

    Args:
        env_id: the id :func:`termination_fn` will accept.
        rule: maps ``next_obs`` ``[..., obs_dim]`` to a bool tensor ``[...]`` (no trailing 1).
        obs_dims: accepted observation widths; empty accepts any.
        description: the rule in words.
        overwrite: replace an existing registration instead of raising.

    Returns:
        The registered :class:`TerminationRule`.

    Examples:
        >>> import torch
        >>> r = register_termination_fn("MyTask-v0", lambda x: x[..., 0] < 0, (3,), overwrite=True)
        >>> r(torch.tensor([[-1.0, 0.0, 0.0]])).tolist()
        [[True]]
    """
    if env_id in _RULES and not overwrite:
        raise ValueError(
            f"termination rule for {env_id!r} already registered; pass overwrite=True to replace it"
        )
    entry = TerminationRule(env_id, tuple(obs_dims), rule, description)
    _RULES[env_id] = entry
    return entry


for _version, _dims in (
    ("v5", {"Ant": (105, 27), "Humanoid": (348,), "InvertedDoublePendulum": (9,)}),
    ("v4", {"Ant": (27, 111), "Humanoid": (376,), "InvertedDoublePendulum": (11,)}),
):
    register_termination_fn(f"Hopper-{_version}", _hopper, (11,), _HOPPER)
    register_termination_fn(f"Walker2d-{_version}", _walker2d, (17,), _WALKER)
    register_termination_fn(f"Ant-{_version}", _ant, _dims["Ant"], _ANT)
    register_termination_fn(f"Humanoid-{_version}", _humanoid, _dims["Humanoid"], _HUMANOID)
    register_termination_fn(f"InvertedPendulum-{_version}", _inverted_pendulum, (4,), _IP)
    register_termination_fn(
        f"InvertedDoublePendulum-{_version}",
        _inverted_double_pendulum,
        _dims["InvertedDoublePendulum"],
        _IDP,
    )
    register_termination_fn(f"HalfCheetah-{_version}", _never, (17,), _NEVER)
    register_termination_fn(f"Swimmer-{_version}", _never, (8,), _NEVER)


def supported_env_ids() -> list[str]:
    """Sorted list of env ids with a registered termination rule.

    Examples:
        >>> "Hopper-v5" in supported_env_ids()
        True
    """
    return sorted(_RULES)


def termination_fn(env_id: str) -> TerminationRule:
    """The termination rule of ``env_id``: ``rule(next_obs[, obs, action]) -> bool [..., 1]``.

    Args:
        env_id: a gymnasium id such as ``"Hopper-v5"`` (see :func:`supported_env_ids`).

    Returns:
        A :class:`TerminationRule`; works on any leading batch dims and any device.

    Raises:
        ValueError: for an unknown id or an unchecked version (e.g. ``"Hopper-v3"``); the message
            lists the supported ids.

    Examples:
        >>> import torch
        >>> termination_fn("HalfCheetah-v5")(torch.zeros(4, 7, 17)).shape
        torch.Size([4, 7, 1])
    """
    try:
        return _RULES[env_id]
    except KeyError:
        pass
    base = env_id.rsplit("-v", 1)[0]
    same_task = [k for k in supported_env_ids() if k.rsplit("-v", 1)[0] == base]
    hint = (
        f" Only versions {', '.join(same_task)} of this task were checked against gymnasium's "
        "source (v2/v3 need mujoco-py and were not verified)."
        if same_task
        else ""
    )
    raise ValueError(
        f"no termination rule for env id {env_id!r}.{hint} Supported ids: "
        f"{', '.join(supported_env_ids())}"
    )
