"""MPC with several planning models on the real env, plus their plans' regret in the true simulator.

Regret (paper Fig. 5b), measured at real step ``t`` of an episode driven by model ``m``'s
controller, from the real state ``s_t``:

    regret_t = R*(s_t, a*_{t:t+H}) - R*(s_t, â_{t:t+H})

- ``â`` is the plan model ``m``'s CEM chose at ``s_t`` (its final mean; its first action was
  executed);
- ``a*`` is the plan a CEM with the *true* dynamics chooses at the same ``s_t``, with the same
  settings and starting from the same initial mean ``m``'s CEM started from (its warm start),
  so the two searches differ only in the model that scores candidates;
- ``R*`` is the undiscounted ``H``-step return in the simulator (``MujocoDynamics``), rewards
  after a termination are 0.

CEM is a stochastic search, so a single regret can be negative (the model-guided search found a
plan the true-dynamics search missed); averages over steps are what to compare.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Mapping

import torch

from torchrl_pcm.keys import PLAN, PLAN_INIT
from torchrl_pcm.planning.cem import CEMController
from torchrl_pcm.planning.models import MujocoDynamics, as_dynamics

__all__ = ["MPCComparison", "MPCRun", "run_mpc_comparison"]

#: Offset added to the controller seed of the true-dynamics reference search used for regrets.
REGRET_SEED_OFFSET = 100_000


@dataclasses.dataclass
class MPCRun:
    """Results of MPC with one planning model.

    Attributes:
        name: the model's name.
        episode_returns: real undiscounted return of each episode.
        rewards: real reward per step, one list per episode (cumulative sums give Fig. 5a).
        regrets: regret per evaluated step (module docstring), one list per episode; empty for
            the true dynamics or when regrets were not computed.
        seconds_per_action: mean wall time of one controller call.

    Examples:
        >>> run = MPCRun("pcm", episode_returns=[10.0, 20.0], regrets=[[1.0, 3.0]])
        >>> run.mean_return, run.mean_regret
        (15.0, 2.0)
    """

    name: str
    episode_returns: list[float] = dataclasses.field(default_factory=list)
    rewards: list[list[float]] = dataclasses.field(default_factory=list)
    regrets: list[list[float]] = dataclasses.field(default_factory=list)
    seconds_per_action: float = float("nan")

    @property
    def mean_return(self) -> float:
        return float(torch.tensor(self.episode_returns).mean()) if self.episode_returns else float("nan")

    @property
    def mean_regret(self) -> float:
        flat = [r for ep in self.regrets for r in ep]
        return float(torch.tensor(flat).mean()) if flat else float("nan")


@dataclasses.dataclass
class MPCComparison:
    """What :func:`run_mpc_comparison` returns: settings plus one :class:`MPCRun` per model.

    Examples:
        >>> res = MPCComparison("HalfCheetah-v5", {"steps": 2}, {"pcm": MPCRun("pcm", [1.5])})
        >>> res.to_dict()["runs"]["pcm"]["mean_return"]
        1.5
    """

    env_id: str
    settings: dict
    runs: dict[str, MPCRun]

    def to_dict(self) -> dict:
        return {
            "env_id": self.env_id,
            "settings": self.settings,
            "runs": {
                k: {**dataclasses.asdict(v), "mean_return": v.mean_return, "mean_regret": v.mean_regret}
                for k, v in self.runs.items()
            },
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def table(self) -> str:
        """A plain-text table: mean return, per-episode returns, mean regret, seconds per action."""
        lines = [f"{'model':<12} {'mean return':>12} {'mean regret':>12} {'s/action':>9}  episode returns"]
        for run in self.runs.values():
            eps = ", ".join(f"{r:.1f}" for r in run.episode_returns)
            reg = "-" if not run.regrets or not any(run.regrets) else f"{run.mean_regret:.2f}"
            lines.append(
                f"{run.name:<12} {run.mean_return:>12.2f} {reg:>12} {run.seconds_per_action:>9.3f}  [{eps}]"
            )
        return "\n".join(lines)


def run_mpc_comparison(
    env_id: str,
    models: Mapping[str, object],
    episodes: int = 1,
    steps: int = 1000,
    planning_horizon: int = 30,
    num_candidates: int = 500,
    top_k: int = 50,
    optim_steps: int = 25,
    alpha: float = 0.1,
    particles: int = 1,
    warm_start: bool = True,
    include_true: bool = True,
    regret: bool = True,
    regret_every: int = 1,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
) -> MPCComparison:
    """Run CEM-MPC on the real env with each model and (optionally) the true dynamics; measure regrets.

    Every model gets the same reset seeds (episode ``e`` starts from ``env.set_seed(seed + e)``)
    and the same controller seed (``seed + e``). Episodes run with ``env.rollout(steps,
    controller)`` on :func:`torchrl_pcm.data.make_env` and stop at a real termination.

    Args:
        env_id: gymnasium id (regrets and ``"true"`` need a MuJoCo task whose state
            :class:`MujocoDynamics` can rebuild, e.g. ``"HalfCheetah-v5"``).
        models: ``{name: model}``; a model is a
            :class:`~torchrl_pcm.PolicyConditionedWorldModel`, a checkpoint path, ``"true"``, or a
            planning dynamics (see :mod:`torchrl_pcm.planning.models`).
        episodes, steps: episodes per model and real steps per episode.
        planning_horizon, num_candidates, top_k, optim_steps, alpha, particles, warm_start: CEM
            settings as in :class:`CEMController` (paper: 30, 500, 50, 25, 0.1, 1, warm start not
            specified).
        include_true: add a run named ``"true"`` planning in the simulator itself.
        regret: compute regrets (module docstring) for every non-true model.
        regret_every: compute the regret every this many real steps (each costs one true-dynamics
            CEM search: ``optim_steps * num_candidates * planning_horizon`` simulator steps).
        seed: base seed.
        log: called with progress lines (e.g. ``print``).

    Returns:
        An :class:`MPCComparison` (``.table()``, ``.to_dict()``, ``.runs[name].episode_returns``).

    Examples:
        >>> res = run_mpc_comparison("HalfCheetah-v5", {}, episodes=1, steps=2, planning_horizon=2,
        ...                          num_candidates=4, top_k=2, optim_steps=1)
        >>> len(res.runs["true"].rewards[0])
        2
    """
    from torchrl_pcm.envs.factory import make_env

    if episodes < 1 or steps < 1 or regret_every < 1:
        raise ValueError(
            f"episodes, steps and regret_every must be >= 1, got {episodes}, {steps}, {regret_every}"
        )
    log = log or (lambda _msg: None)
    entries = dict(models)
    if include_true:
        if "true" in entries and entries["true"] != "true":
            raise ValueError("models already has an entry named 'true'; rename it or pass include_true=False")
        entries["true"] = "true"
    if not entries:
        raise ValueError("run_mpc_comparison: no models to run (empty models and include_true=False)")
    dynamics = {name: as_dynamics(m, env_id, sample=particles > 1) for name, m in entries.items()}
    cem_kwargs = dict(
        planning_horizon=planning_horizon, num_candidates=num_candidates, top_k=top_k,
        optim_steps=optim_steps, alpha=alpha, warm_start=warm_start,
    )
    settings = dict(episodes=episodes, steps=steps, **cem_kwargs, particles=particles,
                    regret=regret, regret_every=regret_every, seed=seed)
    true_dyn = None
    if regret and any(not isinstance(d, MujocoDynamics) for d in dynamics.values()):
        true_dyn = next((d for d in dynamics.values() if isinstance(d, MujocoDynamics)), None)
        true_dyn = true_dyn or MujocoDynamics(env_id)
    env = make_env(env_id)
    runs = {name: MPCRun(name) for name in dynamics}
    for ep in range(episodes):
        for name, dyn in dynamics.items():
            ctrl = CEMController(dyn, num_particles=particles, seed=seed + ep, write_plan=True, **cem_kwargs)
            env.set_seed(seed + ep)
            t0 = time.perf_counter()
            td = env.rollout(steps, ctrl, break_when_any_done=True)
            elapsed = time.perf_counter() - t0
            rewards = td.get(("next", "reward")).reshape(-1).tolist()
            run = runs[name]
            run.rewards.append(rewards)
            run.episode_returns.append(float(sum(rewards)))
            prev = 0.0 if ep == 0 else run.seconds_per_action * sum(len(r) for r in run.rewards[:-1])
            run.seconds_per_action = (prev + elapsed) / sum(len(r) for r in run.rewards)
            msg = f"[{name}] episode {ep}: return {run.episode_returns[-1]:.2f} over {len(rewards)} steps"
            if true_dyn is not None and not isinstance(dyn, MujocoDynamics):
                regrets = _regrets(td, true_dyn, cem_kwargs, seed + ep + REGRET_SEED_OFFSET, regret_every)
                run.regrets.append(regrets)
                msg += f", mean regret {sum(regrets) / max(len(regrets), 1):.2f}"
            log(msg)
    return MPCComparison(env_id, settings, runs)


def _regrets(td, true_dyn: MujocoDynamics, cem_kwargs: dict, seed: int, every: int) -> list[float]:
    """Regret at every ``every``-th step of a rollout written with ``write_plan=True``."""
    reference = CEMController(true_dyn, seed=seed, **cem_kwargs)
    out = []
    for t in range(0, td.shape[0], every):
        obs = td.get("observation")[t].reshape(1, -1)
        model_plan = td.get(PLAN)[t].reshape(1, 1, *td.get(PLAN).shape[-2:])
        init = td.get(PLAN_INIT)[t].reshape(1, *td.get(PLAN).shape[-2:])
        best, _ = reference.plan(obs, None, init)
        returns = true_dyn.true_returns(obs, torch.cat([best[:, None], model_plan], dim=1))[0]
        out.append(float(returns[0] - returns[1]))
    return out
