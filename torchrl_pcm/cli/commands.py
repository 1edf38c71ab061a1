"""What each ``torchrl-pcm`` subcommand does, and the checks on its files before any work."""

from __future__ import annotations

import json
import os
import pickle
import sys
import time
import zipfile
from pathlib import Path


class _Interrupted(KeyboardInterrupt):
    """Ctrl-C, with what the command managed to save."""


def _policies(specs: list[str], env_id: str, factory: str | None = None) -> dict:
    from torchrl_pcm.policies import make_policy

    policies = {}
    for spec in specs:
        try:
            name, module = make_policy(spec, env_id, factory=factory)
        except (pickle.UnpicklingError, EOFError, RuntimeError, zipfile.BadZipFile) as err:
            # torch.load of a damaged file; any other RuntimeError is not the user's to fix
            source = _spec_file(spec)
            if source is None or (isinstance(err, RuntimeError) and "zip archive" not in str(err)):
                raise
            raise ValueError(f"policy spec {spec!r}: {source} is corrupt or not a torch.save file "
                             f"({type(err).__name__}: {err})") from err
        if name in policies:
            first = policies[name][0]
            given = f"--policy {spec!r} is given twice" if first == spec else f"{first!r} and {spec!r}"
            raise ValueError(f"two policies are named {name!r} ({given}); give one a name with @NAME")
        policies[name] = (spec, module)
    return {name: module for name, (_, module) in policies.items()}


def _spec_file(spec: str) -> Path | None:
    """The existing file a policy spec loads, if it loads one."""
    from torchrl_pcm.policies.spec import parse_policy_spec

    try:
        source = parse_policy_spec(spec)[0]
    except ValueError:
        return None
    if source.startswith("sb3:"):
        zip_part, sep, _ = source[len("sb3:"):].partition(".zip:")
        source = zip_part + ".zip" if sep else zip_part
    path = Path(os.path.expanduser(source))
    return path if path.is_file() else None


def _write_json(path: str | None, payload) -> None:
    if path is None:
        return
    from torchrl_pcm.reporting import write_json

    print(f"wrote {write_json(path, payload)}")


def _naming(err: OSError, path) -> OSError:
    """``err`` with ``path`` as its file name when it has none (``torch.save`` to an open file)."""
    return err if err.filename is not None else OSError(err.errno, err.strerror or str(err), str(path))


def _check_output_file(path: str, flag: str) -> None:
    """Fail before any work when ``path`` cannot become a file (a directory, a file as parent)."""
    path = Path(path)
    if path.is_dir():
        example = path / ("model.pt" if flag == "--out" else "results.json")
        raise ValueError(f"{flag} {path} is a directory; give the file to write, e.g. {example}")
    _check_parent(path, flag)


def _check_output_dir(path: str, flag: str, overwrite: bool) -> None:
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path} exists and is not a directory")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise ValueError(f"{flag} {path} is not empty; pass --overwrite to replace it")
    _check_parent(path, flag)


def _check_parent(path: Path, flag: str) -> None:
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{flag} {path}: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: no permission to write in {parent}")


def _read_true_values(path: str) -> dict[str, float]:
    """``{name: value}`` from a ``true-value --json`` file or a plain ``{name: value}`` object."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"true-values file not found: {path}")
    try:
        payload = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from None
    if not isinstance(payload, dict):
        raise ValueError(f"{path} must hold a JSON object {{policy name: value or {{\"value\": value}}}}, "
                         f"got a {type(payload).__name__}")
    out = {}
    for name, entry in payload.items():
        value = entry.get("value") if isinstance(entry, dict) else entry
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{path}: the true value of {name!r} must be a number, got {value!r}")
        out[name] = float(value)
    return out


def _print_values(results) -> None:
    from torchrl_pcm.reporting import value_table

    print(value_table(results))


# ---------------------------------------------------------------------------- subcommands
def cmd_collect(args) -> None:
    import warnings

    from torchrl_pcm.data import TrajectoryDataset, collect
    from torchrl_pcm.data.collect import ClippedActionsWarning

    _check_output_dir(args.out, "--out", args.overwrite)
    policies = _policies(args.policy, args.env, args.policy_factory)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ClippedActionsWarning)
        data = collect(args.env, policies, num_episodes=args.episodes, max_steps=args.max_steps, seed=args.seed,
                       progress=not args.quiet)
    for w in caught:  # clipped actions: one line each; any other warning as Python shows it
        if issubclass(w.category, ClippedActionsWarning):
            print(f"torchrl-pcm collect: warning: {w.message}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    dataset = TrajectoryDataset(data)
    out = dataset.save(args.out, overwrite=args.overwrite)
    print(f"{dataset!r} saved to {out}")


_RUN_FLAGS = {"ars": ("iterations", "directions", "top", "step_size", "noise", "alive_bonus", "record_every"),
              "sac": ("steps", "random_steps", "hidden")}


def cmd_collect_replay(args) -> None:
    from torchrl_pcm.data import TrajectoryDataset
    from torchrl_pcm.data.replay_run import record_training_run

    other = next(a for a in _RUN_FLAGS if a != args.algorithm)
    misplaced = [f"--{k.replace('_', '-')}" for k in _RUN_FLAGS[other] if getattr(args, k) is not None]
    if misplaced:
        raise ValueError(f"{', '.join(misplaced)}: {other.upper()} settings, not used by --algorithm {args.algorithm}")
    _check_output_dir(args.out, "--out", args.overwrite)
    run = {"algorithm": args.algorithm,
           **{k: getattr(args, k) for k in _RUN_FLAGS[args.algorithm] if getattr(args, k) is not None}}
    data = record_training_run(args.env, run, seed=args.seed, max_steps=args.max_steps, progress=not args.quiet)
    dataset = TrajectoryDataset(data)
    out = dataset.save(args.out, overwrite=args.overwrite)
    print(f"{dataset!r} ({len(dataset.policy_names)} policies) saved to {out}")


def cmd_true_value(args) -> None:
    from torchrl_pcm.evaluation.true_value import true_value

    results = {
        name: true_value(args.env, policy, num_episodes=args.episodes, gamma=args.gamma,
                         max_steps=args.max_steps, seed=args.seed, name=name, progress=not args.quiet)
        for name, policy in _policies(args.policy, args.env, args.policy_factory).items()
    }
    _print_values(results)
    _write_json(args.json, {name: r.to_dict() for name, r in results.items()})


def _batch_flags(args) -> dict:
    """The flags of the parser's batch group (``_add_batch_args``): train and benchmark pass them on."""
    return {name: getattr(args, name) for name in ("holdout_split", "holdout_fraction", "batch_episodes", "chunk_len", "batch_composition",
            "lr_schedule", "rollout_steps", "rollout_stride", "rollout_encoder", "action_stride", "encoder_warmup", "input_noise",
            "embedding_dropout")}


def cmd_train(args) -> None:
    import torch

    _check_output_file(args.out, "--out")
    run_dir = Path(args.run_dir) if args.run_dir else Path(args.out).with_suffix("")
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"run directory {run_dir} exists and is not a directory; pass --run-dir")
    if args.distributed_sampling and not args.distributed:
        raise ValueError("--distributed-sampling needs --distributed (and torchrun)")
    ctx, joined = None, False
    if args.distributed:
        from torchrl_pcm.training.distributed import init_distributed

        joined = not torch.distributed.is_initialized()
        ctx = init_distributed()
    try:
        _train(args, run_dir, ctx)
    finally:
        if joined:  # the group this command joined (a caller's own group stays theirs)
            torch.distributed.destroy_process_group()


def _train(args, run_dir: Path, ctx) -> None:
    import torch

    from torchrl_pcm.data import TrajectoryDataset
    from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model

    main = ctx is None or ctx.is_main  # rank 0 alone prints and writes the model
    started = time.time()
    dataset = TrajectoryDataset.load(args.data, mmap=args.mmap)
    logger = None if args.logger == "none" else args.logger
    overrides = {k: v for k, v in dict(
        max_updates=args.max_updates, seed=args.seed, lr=args.lr, max_time_s=args.max_time,
        eval_every=args.eval_every, patience=args.patience, action_weight=args.action_weight,
        checkpoint_every=args.checkpoint_every, num_elites=args.num_elites, bootstrap=args.bootstrap or None,
        selection_metric=args.selection_metric, distributed_sampling=args.distributed_sampling, **_batch_flags(args),
    ).items() if v is not None}
    progress = not args.quiet and main
    if args.resume:
        trainer = WorldModelTrainer.resume(args.resume, dataset, out_dir=run_dir, distributed=ctx,
                                           logger=logger, progress=progress, **overrides)
    else:
        config = TrainingConfig(logger=logger, progress=progress, **overrides)
        torch.manual_seed(config.seed)
        model_overrides = {k: v for k, v in dict(embedding_size=args.embedding_size,
                                                 ensemble_size=args.ensemble_size).items() if v is not None}
        model = build_model(dataset, policy_conditioned=not args.pam, **model_overrides)
        if ctx is not None:
            model.to(ctx.device)
        trainer = WorldModelTrainer(model, dataset, config, out_dir=run_dir, distributed=ctx)
    try:
        model = trainer.fit()
    except KeyboardInterrupt:
        last = run_dir / "last.pt"
        if last.is_file() and last.stat().st_mtime >= started:
            raise _Interrupted(f"interrupted; the run's last checkpoint is {last} "
                               f"(continue with --resume {last})") from None
        raise _Interrupted("interrupted before the first checkpoint; nothing was saved") from None
    if not main:
        return
    try:
        model.save(args.out)
    except OSError as err:
        raise _naming(err, args.out) from err
    kind = "PCM" if model.policy_conditioned else "PAM"
    if trainer.member_scores.numel() > 1:
        scores = ", ".join(f"{x:.5f}" for x in trainer.member_scores.tolist())
        kept = "" if trainer.elites is None else f"; kept the elites {trainer.elites}"
        kind = f"{kind} ensemble of {trainer.member_scores.numel()} (member holdout MSE {scores}{kept})"
    print(f"{kind} trained for {trainer.updates} updates, best holdout dynamics MSE "
          f"{trainer.best_score:.5f}; saved to {args.out} (checkpoints and logs in {run_dir})")


def cmd_mpc(args) -> None:
    from torchrl_pcm.planning import run_mpc_comparison

    models = {}
    for spec in args.model or []:
        name, sep, path = spec.partition("=")
        if not sep:
            name, path = Path(spec).stem, spec
        models[name] = path
    result = run_mpc_comparison(
        args.env, models, episodes=args.episodes, steps=args.steps,
        planning_horizon=args.planning_horizon, num_candidates=args.num_candidates,
        top_k=args.top_k, optim_steps=args.optim_steps,
        particles=args.particles, include_true=not args.no_true, regret=not args.no_regret,
        regret_every=args.regret_every, seed=args.seed, log=None if args.quiet else print,
    )
    print(result.table())
    _write_json(args.json, result.to_dict())


def cmd_quickstart(args) -> None:
    """``torchrl-pcm benchmark --preset quickstart`` with the quickstart's few flags."""
    from torchrl_pcm.benchmark import preset, run_benchmark

    overrides = {k: v for k, v in dict(
        out_dir=args.out, max_updates=args.max_updates, episodes_per_policy=args.episodes,
        eval_max_steps=args.max_steps,
    ).items() if v is not None}
    if args.seed is not None:  # one seed for everything: the data, the training, the rollouts
        overrides.update(data_seed=args.seed, seeds=(args.seed,))
    run_benchmark(preset("quickstart", progress=not args.quiet, **overrides))


def cmd_benchmark(args) -> None:
    from torchrl_pcm.benchmark import CPU_MODEL, BenchmarkConfig, preset, run_benchmark

    fields = dict(
        env_id=args.env, policy_dir=args.policy_dir, behaviour=args.behaviour, targets=args.targets,
        episodes_per_policy=args.episodes_per_policy, max_steps=args.max_steps, data_seed=args.data_seed,
        true_value_episodes=args.true_value_episodes, seeds=args.seeds, methods=args.methods,
        max_updates=args.max_updates, max_time_s=args.max_time_s, action_weight=args.action_weight,
        num_rollouts=args.num_rollouts, eval_max_steps=args.eval_max_steps, gamma=args.gamma,
        fqe_steps=args.fqe_steps, fqe_grid=args.fqe_grid, ensemble_size=args.ensemble_size, bootstrap=args.bootstrap,
        member_sampling=args.member_sampling, selection_metric=args.selection_metric, out_dir=args.out,
        reuse_dir=args.reuse, **_batch_flags(args),
    )
    # None: not given (0 and 0.0 are values, e.g. --action-weight 0)
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items() if v is not None}
    if args.preset is None and not (args.behaviour and args.targets):
        raise ValueError("give --preset NAME, or --behaviour SPEC... and --targets SPEC...")
    model = {} if args.paper_size else dict(preset(args.preset).model if args.preset else CPU_MODEL)
    if args.embedding_size is not None:
        model["embedding_size"] = args.embedding_size
    overrides.update(model=model, progress=not args.quiet)
    run_benchmark(preset(args.preset, **overrides) if args.preset else BenchmarkConfig(**overrides))


# ---------------------------------------------------------------------------- parser
