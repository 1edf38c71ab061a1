"""Distributed off-policy evaluation on Ray (optional: ``pip install torchrl-pcm[ray]``).

:func:`evaluate_distributed` estimates many policies at once over the workers of a Ray cluster
(a local one by default) and returns what :func:`torchrl_pcm.evaluate` returns for the same
policies, in the same order, with the same values:

* the model is read once by the caller and sent once to the cluster's object store; each
  worker (a Ray actor) rebuilds it once and keeps it for every shard it runs;
* the policies travel as spec strings (:func:`torchrl_pcm.policies.make_policy`), are cut into
  shards of consecutive specs, and every free worker takes the next shard and runs the batched
  :func:`~torchrl_pcm.evaluation.evaluate` on it;
* a worker that dies (its process killed, its node lost) loses only its shard in flight: the
  shard goes back to the front of the queue for another worker, a fresh worker replaces the
  dead one, and each shard's result is taken exactly once;
* one progress bar over policies, advanced as shards finish.

Ray is imported only when a function here is called; the rest of the package never needs it.
"""

from __future__ import annotations

import math
import os
import warnings
from collections import deque
from collections.abc import Mapping, Sequence

import torch

from torchrl_pcm.evaluation.results import ValueEstimate
from torchrl_pcm.evaluation.selection import SelectionResult, select
from torchrl_pcm.shards import member_pass, policies_per_shard, rows_per_policy

__all__ = ["evaluate_distributed", "select_distributed"]

INSTALL_HINT = "pip install torchrl-pcm[ray]"

# evaluate's own arguments that evaluate_distributed sets itself
_RESERVED = ("model_or_env", "policies", "progress")


def _import_ray():
    """``ray``, or an ImportError that names the extra to install."""
    # Ray's driver otherwise replaces builtins.print (with its tqdm-safe print) the first time a
    # worker's output reaches it: a library must not change the caller's print
    os.environ.setdefault("RAY_TQDM_PATCH_PRINT", "0")
    try:
        import ray
    except ImportError as err:
        raise ImportError(
            f"distributed evaluation needs Ray, which is not installed ({err}): {INSTALL_HINT}"
        ) from err
    return ray


def _load_model(model):
    from torchrl_pcm.world_model import PolicyConditionedWorldModel

    if isinstance(model, PolicyConditionedWorldModel):
        return model, "the model"
    if isinstance(model, str | os.PathLike):
        return PolicyConditionedWorldModel.load(model), str(model)
    raise TypeError(
        f"model must be a model file (from `torchrl-pcm train` or model.save) or a "
        f"PolicyConditionedWorldModel, got {type(model).__name__}"
    )


def _check_specs(policy_specs) -> list[str]:
    from torchrl_pcm.policies.spec import parse_policy_spec

    if isinstance(policy_specs, str) or not isinstance(policy_specs, Sequence) or not policy_specs:
        raise TypeError(
            "policy_specs must be a non-empty list of policy spec strings (e.g. "
            f"['builtin:hopper_ars_040', 'builtin:hopper_ars_300+gauss=0.1']), got {policy_specs!r}"
        )
    specs = []
    seen: set[str] = set()
    for spec in policy_specs:
        if not isinstance(spec, str):
            raise TypeError(f"policy specs must be strings, got {type(spec).__name__} {spec!r}")
        parse_policy_spec(spec)  # syntax errors here, before any worker starts
        if spec.strip() in seen:
            raise ValueError(f"policy spec {spec!r} is given twice; give one a name with @NAME")
        seen.add(spec.strip())
        specs.append(spec)
    return specs


class _ShardWorker:
    """One Ray actor: the model, rebuilt once, and ``evaluate`` on each shard it is given."""

    def __init__(self, checkpoint: dict, threads: int, device: str | None):
        from torchrl_pcm.world_model import PolicyConditionedWorldModel

        if threads > 0:
            torch.set_num_threads(threads)
        self.model = PolicyConditionedWorldModel.from_checkpoint_dict(checkpoint, source="the model")
        if device is not None:
            self.model = self.model.to(device)

    def pid(self) -> int:
        return os.getpid()

    def evaluate(self, specs: list[str], env_id: str, factory, initial_observations,
                 kwargs: dict) -> list[ValueEstimate]:
        from torchrl_pcm.evaluation.ope import evaluate
        from torchrl_pcm.policies.spec import make_policy

        policies: dict = {}
        for spec in specs:
            name, module = make_policy(spec, env_id, factory=factory)
            if name in policies:
                raise ValueError(f"two policies are named {name!r} ({policies[name][0]!r} and "
                                 f"{spec!r}); give one a name with @NAME")
            policies[name] = (spec, module)
        estimates = evaluate(self.model, {n: m for n, (_, m) in policies.items()}, env_id=env_id,
                             initial_observations=initial_observations, progress=False, **kwargs)
        return list(estimates.values())


def _connect(ray, address: str | None, cpus_needed: float) -> bool:
    """Join or start Ray; True when this call started it (and must shut it down)."""
    if ray.is_initialized():
        return False
    import logging

    quiet = dict(logging_level=logging.WARNING, include_dashboard=False)
    if address is None or address == "local":
        # a private local instance sized for the workers (Ray would otherwise queue actors
        # beyond the machine's core count forever)
        ray.init(address="local", num_cpus=max(math.ceil(cpus_needed), os.cpu_count() or 1), **quiet)
    else:
        ray.init(address=address, **quiet)
    return True


def _kill(ray, actor) -> None:
    try:
        ray.kill(actor, no_restart=True)
    except Exception:  # noqa: BLE001 - an actor already gone
        pass


def evaluate_distributed(
    model,
    policy_specs: Sequence[str],
    *,
    env_id: str | None = None,
    workers: int = 2,
    address: str | None = None,
    shard_size: int | None = None,
    policy_factory=None,
    max_retries: int = 3,
    worker_options: Mapping | None = None,
    progress: bool = True,
    **evaluate_kwargs,
) -> dict[str, ValueEstimate]:
    """:func:`torchrl_pcm.evaluate` over the workers of a Ray cluster, one shard of policies each.

    Each shard is one batched rollout of ``evaluate``: ``shard_size`` consecutive policies,
    ``shard_size * rows`` rows (``rows = num_rollouts``, times the ensemble size for an
    ensemble with ``member_sampling="trajectory"``). An ensemble stepped with ``"step"`` or
    ``"mean"`` (the default) also rolls every member out alone for its interval (evaluate's
    ``member_intervals``): ensemble-size times the rows, in batches of the same size, so such a
    shard costs about ``1 + ensemble_size`` batches. The estimates are then bit for bit those of
    a single-process ``evaluate(model, policies, max_batch_size=shard_size * rows,
    **evaluate_kwargs)`` (the same batches; for those intervals, when ``shard_size`` is at most
    the ensemble size or a multiple of it, as the default is), whatever the number of workers,
    the order the shards finish in or a retry.
    Against a single-process call that batches differently (e.g. every policy in one batch, the
    default) they agree up to float rounding: every policy starts from the same seeded starts,
    its perturbations from their own seed, and with mean predictions (the default) its rollouts
    do not depend on the other policies in its batch, but the CPU's matrix kernels round a row
    slightly differently at different batch sizes (relative differences around ``1e-7``).
    Sampled predictions (``sample=True``, or ``member_sampling="step"`` with an ensemble) draw
    one noise stream per batch, so they match ``evaluate`` with the same ``max_batch_size``
    only. Policies from a ``PATH.pt`` module that draws from torch's global RNG depend on their
    batch as well.

    Each worker is a Ray actor that rebuilds the model once (the caller reads it and puts it
    in the object store once) and evaluates whole shards of consecutive specs. A worker that
    dies mid-shard is replaced and its shard is run again by the next free worker; a shard that
    loses ``max_retries + 1`` workers raises. An error inside a shard (a bad spec, a policy that
    fails) is raised here as the error the worker raised.

    Args:
        model: a model file (``torchrl-pcm train``, :meth:`PolicyConditionedWorldModel.save
            <torchrl_pcm.world_model.PolicyConditionedWorldModel.save>`) or a model.
        policy_specs: policy spec strings (``SOURCE[+PERTURBATION...][@NAME]``, see
            :data:`~torchrl_pcm.policies.spec.POLICY_SPEC_HELP`); each worker builds its
            shard's policies. Paths in specs must exist on the workers' machines.
        env_id: gymnasium id for the specs and the termination rule (default: the model's).
        workers: number of Ray actors.
        address: ``None`` (Ray already running in this process, else a new local instance
            sized for ``workers``), ``"local"`` (the same), ``"auto"`` (the cluster on this
            machine) or a cluster address (``"HOST:PORT"``, ``"ray://HOST:10001"``). A Ray
            instance this call starts is shut down at its end; one already running is kept.
        shard_size: policies per shard (default: enough for 16 shards, at most
            ``1024 // rows`` policies, or ``max_batch_size // rows`` when given; it never
            depends on ``workers``; for an ensemble's member intervals, a multiple of the
            ensemble size when larger than it, so the members' own rollouts fall into the same
            batches as in a single-process ``evaluate``). With ``max_batch_size`` given, a shard
            is cut into batches of that many rows as ``evaluate`` would.
        policy_factory: default factory of ``PATH.pt`` state_dict specs (``"module:function"``,
            importable on the workers).
        max_retries: how many times one shard is rerun after losing its worker.
        worker_options: Ray actor options (default ``{"num_cpus": 1}``); with ``num_gpus > 0``
            the workers put the model on their GPU. Each worker runs torch with ``num_cpus``
            threads.
        progress: one tqdm bar over policies across the workers.
        **evaluate_kwargs: passed to :func:`~torchrl_pcm.evaluation.evaluate` (``num_rollouts``,
            ``max_steps``, ``gamma``, ``seed``, ``initial_observations`` (a tensor or a
            TrajectoryDataset, sent once), ``sample``, ``termination``, ...).

    Returns:
        ``{name: ValueEstimate}`` in the order of ``policy_specs``.

    Raises:
        ImportError: Ray is not installed (``pip install torchrl-pcm[ray]``).
        ValueError, TypeError, KeyError, FileNotFoundError: bad arguments or specs, or the
            error a worker's ``evaluate`` raised.
        RuntimeError: a shard lost its worker more than ``max_retries`` times.

    Examples:
        >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
        >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=11, act_dim=3, hidden_size=16,
        ...     encoder_hidden_size=8, embedding_size=4, decoder_hidden_size=16))
        >>> specs = ["builtin:hopper_ars_040", "builtin:hopper_ars_040+gauss=0.1,seed=1", "zero"]
        >>> kwargs = dict(env_id="Hopper-v5", num_rollouts=2, max_steps=5, termination="none",
        ...               initial_observations=torch.zeros(4, 11))
        >>> est = evaluate_distributed(model, specs, workers=2, progress=False, **kwargs)
        >>> list(est)
        ['hopper_ars_040', 'hopper_ars_040+gauss=0.1,seed=1', 'zero']
        >>> from torchrl_pcm import evaluate
        >>> from torchrl_pcm.policies import make_policy
        >>> local = evaluate(model, dict(make_policy(s, "Hopper-v5") for s in specs), progress=False,
        ...                  **kwargs)
        >>> [abs(est[n].value - local[n].value) < 1e-5 for n in est]
        [True, True, True]
    """
    from tqdm.auto import tqdm

    from torchrl_pcm.envs.starts import as_initial_observations

    ray = _import_ray()
    reserved = sorted(k for k in evaluate_kwargs if k in _RESERVED)
    if reserved:
        raise TypeError(f"evaluate_distributed sets {reserved} itself; pass model and policy_specs")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
        raise ValueError(f"max_retries must be an int >= 0, got {max_retries!r}")
    specs = _check_specs(policy_specs)
    model, source = _load_model(model)
    env_id = env_id or model.env_id
    if env_id is None:
        raise ValueError(f"{source} does not record its task; pass env_id= (e.g. 'Hopper-v5')")
    kwargs = dict(evaluate_kwargs)
    starts, _ = as_initial_observations(kwargs.pop("initial_observations", None), model.config.obs_dim)
    if starts is None and model.initial_observations is None:
        raise ValueError(f"{source} holds no initial states; pass initial_observations= "
                         "(tensor [E, obs_dim] or a TrajectoryDataset)")
    rows = rows_per_policy(model, kwargs)
    size = policies_per_shard(len(specs), rows, kwargs, shard_size, member_pass(model, kwargs))
    kwargs.setdefault("max_batch_size", size * rows)  # a shard is one batch
    shards = [specs[i:i + size] for i in range(0, len(specs), size)]
    workers = min(workers, len(shards))
    options = {"num_cpus": 1, **dict(worker_options or {})}
    cpus = float(options["num_cpus"] or 0)
    device = "cuda" if float(options.get("num_gpus", 0) or 0) > 0 else None
    threads = max(1, int(cpus))  # torch threads per worker: its share of the CPUs

    from ray.exceptions import RayActorError, RayTaskError, WorkerCrashedError

    results: dict[int, list[ValueEstimate]] = {}
    losses = [0] * len(shards)
    queue = deque(range(len(shards)))
    running: dict = {}  # ObjectRef -> (actor, shard index)
    actors: list = []
    started = False
    bar = tqdm(total=len(specs), disable=not progress, desc="evaluate", unit="policy")
    try:
        started = _connect(ray, address, workers * cpus)
        actor_class = ray.remote(_ShardWorker).options(max_restarts=0, **options)
        checkpoint = ray.put(model.checkpoint_dict())  # once, whatever the number of workers
        starts_ref = ray.put(starts)
        kwargs_ref = ray.put(kwargs)  # once too: a support= holds the data's states

        def new_actor():
            actor = actor_class.remote(checkpoint, threads, device)
            actors.append(actor)
            return actor

        idle = [new_actor() for _ in range(workers)]
        while queue or running:
            while idle and queue:
                actor, i = idle.pop(), queue.popleft()
                ref = actor.evaluate.remote(shards[i], env_id, policy_factory, starts_ref, kwargs_ref)
                running[ref] = (actor, i)
            (ref,), _ = ray.wait(list(running), num_returns=1)
            actor, i = running.pop(ref)
            try:
                out = ray.get(ref)
            except RayTaskError as err:  # the worker's own error: raise it as it was raised
                cause = getattr(err, "cause", None)
                if isinstance(cause, BaseException):
                    raise cause from None
                raise
            except (RayActorError, WorkerCrashedError) as err:
                losses[i] += 1
                what = (f"shard {i + 1}/{len(shards)} ({len(shards[i])} policies from "
                        f"{shards[i][0]!r})")
                if losses[i] > max_retries:
                    first = str(err).strip().splitlines()[0] if str(err).strip() else repr(err)
                    raise RuntimeError(f"{what} lost its Ray worker {losses[i]} times "
                                       f"(max_retries={max_retries}); last error: {first}") from err
                warnings.warn(f"a Ray worker died while evaluating {what}; the shard runs again "
                              f"on another worker (retry {losses[i]} of {max_retries})",
                              RuntimeWarning, stacklevel=2)
                queue.appendleft(i)  # the result of a lost shard never arrived: nothing to undo
                _kill(ray, actor)
                idle.append(new_actor())
                continue
            results[i] = out
            bar.update(len(out))
            idle.append(actor)
    finally:
        bar.close()
        for actor in actors:
            _kill(ray, actor)
        if started:
            ray.shutdown()
    merged: dict[str, ValueEstimate] = {}
    where: dict[str, str] = {}
    for i, shard in enumerate(shards):
        for spec, est in zip(shard, results[i]):
            if est.name in merged:
                raise ValueError(f"two policies are named {est.name!r} ({where[est.name]!r} and "
                                 f"{spec!r}); give one a name with @NAME")
            merged[est.name], where[est.name] = est, spec
    return merged


def select_distributed(
    model,
    policy_specs: Sequence[str],
    true_values: Mapping | None = None,
    k: int | Sequence[int] = 1,
    n_resamples: int = 1000,
    rank_by: str = "value",
    **kwargs,
) -> SelectionResult:
    """:func:`torchrl_pcm.select` on estimates from :func:`evaluate_distributed`.

    The same as ``select(evaluate_distributed(model, policy_specs, **kwargs), ...)``:
    :func:`~torchrl_pcm.evaluation.select` also takes already computed estimates.

    Args:
        model, policy_specs: as for :func:`evaluate_distributed`.
        true_values, k, n_resamples, rank_by: as for :func:`~torchrl_pcm.evaluation.select`.
        **kwargs: passed to :func:`evaluate_distributed` (``workers``, ``address``, ``env_id``,
            and :func:`~torchrl_pcm.evaluation.evaluate`'s arguments).

    Examples:
        >>> from torchrl_pcm.world_model import PolicyConditionedWorldModel, WorldModelConfig
        >>> model = PolicyConditionedWorldModel(WorldModelConfig(obs_dim=11, act_dim=3, hidden_size=16,
        ...     encoder_hidden_size=8, embedding_size=4, decoder_hidden_size=16))
        >>> result = select_distributed(model, ["builtin:hopper_ars_040", "zero"], workers=2,
        ...     env_id="Hopper-v5", num_rollouts=2, max_steps=5, termination="none",
        ...     initial_observations=torch.zeros(4, 11), progress=False)
        >>> sorted(result.names)
        ['hopper_ars_040', 'zero']
    """
    estimates = evaluate_distributed(model, policy_specs, **kwargs)
    return select(estimates, true_values=true_values, k=k, n_resamples=n_resamples, rank_by=rank_by)
