"""The ``evaluate`` and ``select`` subcommands: the model file(s), the policies and OPE's settings."""

from __future__ import annotations

from torchrl_pcm.cli.commands import _policies, _print_values, _read_true_values, _write_json


def _model_and_env(args):
    from torchrl_pcm.envs.factory import check_model_matches_env
    from torchrl_pcm.world_model import PolicyConditionedWorldModel

    if args.workers is not None and not args.ray:
        raise ValueError("--workers needs --ray local|ADDRESS (the policies run on Ray workers)")
    models, files = [PolicyConditionedWorldModel.load(path) for path in args.model], " ".join(args.model)
    try:  # several files: one ensemble of their members; an error's "model i" is the i-th file
        model = models[0] if len(models) == 1 else PolicyConditionedWorldModel.from_members(models)
    except ValueError as e:
        raise ValueError(f"--model {files}: {e}") from None
    env_id = args.env or model.env_id
    if env_id is None:
        raise ValueError(f"{files} does not record its task; pass --env ENV")
    check_model_matches_env(model, env_id, f"model {files}")
    return model, env_id


def _model_and_policies(args):
    """The model, its task and the policies (``None`` with ``--ray``: the workers build them)."""
    model, env_id = _model_and_env(args)
    return model, env_id, None if args.ray else _policies(args.policy, env_id, args.policy_factory)


def _evaluate_on_ray(args, model, env_id, kwargs) -> dict:
    """``--ray``: the workers build the policies from the specs; the caller never loads them."""
    from torchrl_pcm.distributed import evaluate_distributed

    kwargs = {k: v for k, v in kwargs.items() if k != "env_id"}
    return evaluate_distributed(model, args.policy, env_id=env_id, workers=args.workers or 2,
                                address=args.ray, policy_factory=args.policy_factory, **kwargs)


def _ope_kwargs(args, model, env_id) -> dict:
    kwargs = dict(num_rollouts=args.num_rollouts, max_steps=args.max_steps, gamma=args.gamma, seed=args.seed,
                  progress=not args.quiet, env_id=env_id, sample=args.sample, member_sampling=args.member_sampling)
    if getattr(args, "support", False) and not args.data:
        raise ValueError("--support measures against the training data: pass --data DIR")
    if args.data:
        from torchrl_pcm.data import TrajectoryDataset
        from torchrl_pcm.evaluation import StateSupport

        kwargs["initial_observations"] = TrajectoryDataset.load(args.data)
        if getattr(args, "support", False):
            kwargs["support"] = StateSupport.from_dataset(kwargs["initial_observations"])
    elif args.real_starts:
        from torchrl_pcm.envs import observations_from_env
        from torchrl_pcm.envs.factory import make_env

        kwargs["initial_observations"] = observations_from_env(make_env(env_id), args.num_rollouts, seed=args.seed)
    elif model.initial_observations is None:
        raise ValueError(f"{' '.join(args.model)} holds no initial states; pass --data DIR or --real-starts")
    return kwargs


def cmd_evaluate(args) -> None:
    from torchrl_pcm.evaluation import evaluate, policy_yardstick

    model, env_id, policies = _model_and_policies(args)
    kwargs = _ope_kwargs(args, model, env_id)
    results = _evaluate_on_ray(args, model, env_id, kwargs) if args.ray else evaluate(model, policies, **kwargs)
    _print_values(results)
    if "support" in kwargs:
        support = kwargs["support"]
        by_policy = support.heldout_policy_distances() if support.policy_count > 1 else {}
        policies = (f", each of {len(by_policy)} behaviour policies' states (median) "
                    f"{policy_yardstick(by_policy):.2f} from the other policies'" if by_policy else "")
        print(f"support: median distance of the imagined states to the nearest state of {args.data}, in its "
              f"standard deviations; its own held-out episodes lie {support.heldout_distance():.2f} "
              f"from the rest{policies}")
    _write_json(args.json, {name: r.to_dict() for name, r in results.items()})


def _check_true_values(args, true_values, names) -> None:
    if true_values is not None:
        missing = sorted(set(names) - set(true_values))
        if missing:
            raise ValueError(f"{args.true_values} has no true value for {missing}")


def cmd_select(args) -> None:
    from torchrl_pcm.evaluation import select

    true_values = _read_true_values(args.true_values) if args.true_values else None
    model, env_id, policies = _model_and_policies(args)
    if args.ray:  # the policies' names are known once the workers have built them
        estimates = _evaluate_on_ray(args, model, env_id, _ope_kwargs(args, model, env_id))
        _check_true_values(args, true_values, estimates)
        result = select(estimates, true_values=true_values, rank_by=args.rank_by)
    else:
        _check_true_values(args, true_values, policies)
        result = select(model, policies, true_values=true_values, rank_by=args.rank_by,
                        **_ope_kwargs(args, model, env_id))
    print(result.table())
    print(f"selected: {result.best}")
    _write_json(args.json, result.to_dict())
