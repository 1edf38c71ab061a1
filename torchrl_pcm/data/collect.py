"""Collect transitions from a real gymnasium env via TorchRL, one batch of episodes per policy.

Episodes run batched in one vectorised TorchRL env (a gymnasium ``SyncVectorEnv`` with
auto-reset disabled, wrapped by :class:`torchrl.envs.GymWrapper`). A slot whose episode ends is
reset at once, with that next episode's own seed, so every episode is exactly the one a plain
``gymnasium.make(env_id)`` gives after ``reset(seed=s)``: no auto-reset garbage, no transition
after an episode's end.

Reset seeds (documented so that independent checks can reproduce them): the episode with global
index ``k`` (``k = policy_id * num_episodes + j``) is reset with ``seed + k``
(:func:`collect_seeds`). Ground-truth values
(:func:`torchrl_pcm.evaluation.true_value.true_value`) use disjoint seeds.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from torchrl_pcm._deprecation import renamed_kwargs
from torchrl_pcm.data.info import DatasetInfo
from torchrl_pcm.keys import STEP_COUNT
from torchrl_pcm.policies.perturbations import reset_policy_rng

__all__ = ["ClippedActionsWarning", "collect", "collect_seeds"]


class ClippedActionsWarning(UserWarning):
    """A policy emitted actions outside the env's action bounds during :func:`collect` (they were
    clipped to the bounds, executed and stored clipped)."""

_DEFAULT_MAX_ENVS = 32

def collect_seeds(seed: int, num_episodes: int) -> list[int]:
    """Reset seeds :func:`collect` uses for global episode indices ``0 .. num_episodes - 1``.

    Examples:
        >>> collect_seeds(5, 3)
        [5, 6, 7]
    """
    return [int(seed) + k for k in range(num_episodes)]


def _check_policies(policies) -> list[tuple[str, object]]:
    if not isinstance(policies, Mapping) or not policies:
        raise TypeError(
            f"policies must be a non-empty mapping name -> policy module, got {type(policies).__name__}"
        )
    return [(str(k), v) for k, v in policies.items()]


def _action_bounds(env) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(low, high)`` of a batched env's bounded action spec, ``[B, act_dim]``; ``None`` when
    the actions are not bounded (then nothing is clipped)."""
    space = getattr(env.action_spec, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if not isinstance(low, torch.Tensor) or not isinstance(high, torch.Tensor):
        return None
    return low, high


def _clipping_report(env_id: str, clipped: dict[str, tuple[int, int]]) -> dict:
    """``{policy: {"entries", "of", "fraction"}}`` of clipped action entries, and one warning line
    per policy that had any clipped."""
    report = {}
    for name, (count, total) in clipped.items():
        fraction = count / total if total else 0.0
        report[name] = {"entries": int(count), "of": int(total), "fraction": fraction}
        if count:
            warnings.warn(
                f"collect {env_id}: policy {name!r} emitted actions outside the action bounds; "
                f"{100 * fraction:.3g}% of its action entries ({count} of {total}) were clipped to "
                f"the bounds, as the simulator executes them (the data stores the clipped actions)",
                ClippedActionsWarning, stacklevel=4,  # _clipping_report, collect, renamed_kwargs
            )
    return report


def _run_episodes(
    env,
    policy,
    seeds: Sequence[int],
    max_steps: int,
    record_obs: bool,
    pbar=None,
):
    """Run ``len(seeds)`` episodes of ``policy`` in the batched ``env``, refilling finished slots.

    Returns a dict of per-step arrays flattened over kept rows (only real transitions), with
    ``"slot_episode"`` (index into ``seeds``) and ``"t"`` (step within the episode).

    Actions are clipped to the env's action bounds before the step, as the simulator applies
    them (MuJoCo clamps controls to their range, Pendulum clips its torque): the env executes,
    and ``"action"`` records, the clipped action; ``"clipped"`` counts each row's clipped entries.
    """
    B = env.batch_size[0]
    n = len(seeds)
    reset_policy_rng(policy)
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    # Rows with nothing left to run still step (the vector env steps all rows); they get these
    # seeds and their transitions are dropped.
    spare_seed = 2**31 - 1
    slot_ep = torch.full((B,), -1, dtype=torch.long)
    slot_t = torch.zeros(B, dtype=torch.long)
    first = min(B, n)
    slot_ep[:first] = torch.arange(first)
    next_job = first
    reset_seeds = [int(seeds[i]) if i < first else spare_seed - i for i in range(B)]
    td = env.reset(seed=reset_seeds)
    bounds = _action_bounds(env)

    rec: dict[str, list[torch.Tensor]] = {k: [] for k in ("ep", "t", "reward", "terminated", "truncated",
                                                          "clipped")}
    if record_obs:
        rec.update(observation=[], action=[], next_observation=[])
    remaining = n
    while remaining > 0:
        # steps since reset, as torchrl.envs.StepCounter writes it: time-feature policies read it
        td.set(STEP_COUNT, slot_t.unsqueeze(-1).clone())
        with torch.no_grad():
            td = policy(td)
        action = td.get("action")
        if bounds is not None:
            low, high = (b.to(action.device, action.dtype) for b in bounds)
            rec["clipped"].append(((action < low) | (action > high)).reshape(B, -1).sum(-1))
            td.set("action", torch.minimum(torch.maximum(action, low), high))
        else:
            rec["clipped"].append(torch.zeros(B, dtype=torch.long))
        td = env.step(td)
        nxt = td.get("next")
        terminated = nxt.get("terminated").reshape(B)
        truncated = nxt.get("truncated").reshape(B)
        env_done = terminated | truncated
        active = slot_ep >= 0
        slot_t += 1
        # the step limit is ours, not the env's: flag it as a truncation in the data
        truncated_rec = truncated | (slot_t >= max_steps)
        finished = active & (env_done | truncated_rec)

        rec["ep"].append(slot_ep.clone())
        rec["t"].append(slot_t - 1)
        rec["reward"].append(nxt.get("reward").reshape(B, -1))
        rec["terminated"].append(terminated.clone())
        rec["truncated"].append(truncated_rec)
        if record_obs:
            rec["observation"].append(td.get("observation"))
            rec["action"].append(td.get("action"))
            rec["next_observation"].append(nxt.get("observation"))

        reset_mask = env_done.clone()
        new_seeds = [spare_seed] * B
        if finished.any():
            for b in finished.nonzero().flatten().tolist():
                remaining -= 1
                if pbar is not None:
                    pbar.update(1)
                if next_job < n:
                    slot_ep[b] = next_job
                    new_seeds[b] = int(seeds[next_job])
                    next_job += 1
                else:
                    slot_ep[b] = -1
                slot_t[b] = 0
                reset_mask[b] = True
        td = TensorDict({"observation": nxt.get("observation")}, batch_size=env.batch_size, device=env.device)
        if remaining > 0 and reset_mask.any():
            td.set("_reset", reset_mask.unsqueeze(-1))
            for b in reset_mask.nonzero().flatten().tolist():
                if new_seeds[b] == spare_seed:
                    new_seeds[b] = spare_seed - B - b
            td = env.reset(td, seed=new_seeds)
            td = TensorDict({"observation": td.get("observation")}, batch_size=env.batch_size, device=env.device)

    out = {k: torch.stack(v, 0).flatten(0, 1) for k, v in rec.items()}
    keep = out["ep"] >= 0
    out = {k: v[keep] for k, v in out.items()}
    # rows of one episode are in step order already; a stable sort groups the episodes
    order = torch.sort(out["ep"], stable=True).indices
    return {k: v[order] for k, v in out.items()}


@renamed_kwargs(episodes_per_policy="num_episodes")
def collect(
    env_id: str,
    policies: Mapping[str, object],
    num_episodes: int,
    max_steps: int = 1000,
    seed: int = 0,
    progress: bool = True,
    num_envs: int | None = None,
    device: str | torch.device = "cpu",
) -> TensorDict:
    """Roll out each policy in the real env and return all transitions as a flat TensorDict.

    Episode ``k`` (global index, ``k = policy_id * num_episodes + j``) is reset with seed
    ``seed + k``. An episode stops at termination, at the env's own time limit or after
    ``max_steps`` steps (then ``truncated = done = True``). Seeded random policies (modules
    with a ``reset_rng()`` method, such as :class:`~torchrl_pcm.policies.GaussianNoise`) are
    rewound to their own seed first, so the same call gives the same data.

    Actions outside the env's action bounds are clipped to them before the step, as the
    simulator applies them, so the data holds the executed actions (the ones a model rolled out
    by :func:`~torchrl_pcm.evaluate` sees, which clamps to the same bounds). The clipped entries
    are counted per policy, in the info's ``extra["clipped_actions"]``
    (``{name: {"entries", "of", "fraction"}}``), and a policy with any clipped gets one
    :class:`ClippedActionsWarning` naming it and the fraction.

    Args:
        env_id: gymnasium id, e.g. ``"Hopper-v5"``.
        policies: ``{name: module}``; each module reads ``"observation"`` from a TensorDict of
            batch ``[B]`` and writes ``"action"``. ``policy_id`` follows the mapping's order.
        num_episodes: episodes per policy (``episodes_per_policy=`` is a deprecated alias).
        max_steps: step limit per episode.
        seed: base reset seed.
        progress: show a tqdm bar (one tick per finished episode).
        num_envs: envs stepped together (default ``min(num_episodes, 32)``).
        device: device of the env tensors (the result is on CPU).

    Returns:
        TensorDict ``[N]`` with ``observation``, ``action``, ``("next", "observation")``,
        ``("next", "reward")`` ``[N, 1]``, ``("next", "terminated"|"truncated"|"done")`` bool
        ``[N, 1]``, ``episode`` and ``policy_id`` (int64), and a :class:`DatasetInfo` under
        ``("pcm", "info")`` (read it with ``DatasetInfo.from_tensordict``). Pass it to
        :class:`~torchrl_pcm.data.TrajectoryDataset`.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> pi = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 1), torch.nn.Tanh()),
        ...                       in_keys=["observation"], out_keys=["action"])
        >>> td = collect("Pendulum-v1", {"lin": pi}, num_episodes=2, max_steps=10, progress=False)
        >>> td.batch_size, td["episode"].unique().tolist()
        (torch.Size([20]), [0, 1])
    """
    named = _check_policies(policies)
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    # imported here: envs/__init__ imports the model env, which data must not need at import
    from torchrl_pcm.envs.factory import _vector_env

    B = int(num_envs or min(num_episodes, _DEFAULT_MAX_ENVS))
    env = _vector_env(env_id, B, device)
    total = len(named) * num_episodes
    all_seeds = collect_seeds(seed, total)
    parts = []
    clipped = {}
    pbar = tqdm(total=total, desc=f"collect {env_id}", unit="ep", disable=not progress)
    try:
        for pid, (name, pol) in enumerate(named):
            lo = pid * num_episodes
            r = _run_episodes(env, pol, all_seeds[lo : lo + num_episodes], max_steps, True, pbar)
            n = r["ep"].shape[0]
            clipped[name] = (int(r["clipped"].sum()), r["action"][0].numel() * n if n else 0)
            term = r["terminated"].unsqueeze(-1)
            trunc = r["truncated"].unsqueeze(-1) & ~term
            parts.append(
                TensorDict(
                    {
                        "observation": r["observation"],
                        "action": r["action"],
                        "next": {
                            "observation": r["next_observation"],
                            "reward": r["reward"],
                            "terminated": term,
                            "truncated": trunc,
                            "done": term | trunc,
                        },
                        "episode": r["ep"] + lo,
                        "policy_id": torch.full((n,), pid, dtype=torch.long),
                    },
                    batch_size=[n],
                ).to("cpu")
            )
    finally:
        pbar.close()
        env.close()
    td = torch.cat(parts, 0)
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        if td.get(key).dtype.is_floating_point:
            td.set(key, td.get(key).float())
    DatasetInfo(
        env_id=env_id,
        policy_names=[n for n, _ in named],
        episodes_per_policy=int(num_episodes),
        max_steps=int(max_steps),
        seed=int(seed),
        source="collect",
        extra={"clipped_actions": _clipping_report(env_id, clipped)},
    ).attach(td)
    return td
