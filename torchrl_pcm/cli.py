"""The ``torchrl-pcm`` command line: collect data, train PCM/PAM, evaluate, select, plan.

Run ``torchrl-pcm SUBCOMMAND --help`` for every flag.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import time
import zipfile
from pathlib import Path

from torchrl_pcm.keys import DEFAULT_GAMMA
from torchrl_pcm.policies.spec import POLICY_SPEC_HELP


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


def cmd_true_value(args) -> None:
    from torchrl_pcm.evaluation.true_value import true_value

    results = {
        name: true_value(args.env, policy, num_episodes=args.episodes, gamma=args.gamma,
                         max_steps=args.max_steps, seed=args.seed, name=name, progress=not args.quiet)
        for name, policy in _policies(args.policy, args.env, args.policy_factory).items()
    }
    _print_values(results)
    _write_json(args.json, {name: r.to_dict() for name, r in results.items()})


def cmd_train(args) -> None:
    import torch

    from torchrl_pcm.data import TrajectoryDataset
    from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model

    _check_output_file(args.out, "--out")
    run_dir = Path(args.run_dir) if args.run_dir else Path(args.out).with_suffix("")
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"run directory {run_dir} exists and is not a directory; pass --run-dir")
    started = time.time()
    dataset = TrajectoryDataset.load(args.data)
    logger = None if args.logger == "none" else args.logger
    overrides = {k: v for k, v in dict(
        max_updates=args.max_updates, seed=args.seed, lr=args.lr, batch_episodes=args.batch_episodes,
        chunk_len=args.chunk_len, max_time_s=args.max_time, eval_every=args.eval_every,
        patience=args.patience, action_weight=args.action_weight, checkpoint_every=args.checkpoint_every,
    ).items() if v is not None}
    if args.resume:
        trainer = WorldModelTrainer.resume(args.resume, dataset, out_dir=run_dir, logger=logger,
                                 progress=not args.quiet, **overrides)
    else:
        config = TrainingConfig(logger=logger, progress=not args.quiet, **overrides)
        torch.manual_seed(config.seed)
        model_overrides = {k: v for k, v in dict(embedding_size=args.embedding_size).items() if v is not None}
        model = build_model(dataset, policy_conditioned=not args.pam, **model_overrides)
        trainer = WorldModelTrainer(model, dataset, config, out_dir=run_dir)
    try:
        model = trainer.fit()
    except KeyboardInterrupt:
        last = run_dir / "last.pt"
        if last.is_file() and last.stat().st_mtime >= started:
            raise _Interrupted(f"interrupted; the run's last checkpoint is {last} "
                               f"(continue with --resume {last})") from None
        raise _Interrupted("interrupted before the first checkpoint; nothing was saved") from None
    try:
        model.save(args.out)
    except OSError as err:
        raise _naming(err, args.out) from err
    kind = "PCM" if model.policy_conditioned else "PAM"
    print(f"{kind} trained for {trainer.updates} updates, best holdout dynamics MSE "
          f"{trainer.best_score:.5f}; saved to {args.out} (checkpoints and logs in {run_dir})")


def _model_and_policies(args):
    from torchrl_pcm.envs.factory import check_model_matches_env
    from torchrl_pcm.world_model import PolicyConditionedWorldModel

    model = PolicyConditionedWorldModel.load(args.model)
    env_id = args.env or model.env_id
    if env_id is None:
        raise ValueError(f"{args.model} does not record its task; pass --env ENV")
    check_model_matches_env(model, env_id, f"model {args.model}")
    return model, env_id, _policies(args.policy, env_id, args.policy_factory)


def _ope_kwargs(args, model, env_id) -> dict:
    kwargs = dict(num_rollouts=args.num_rollouts, max_steps=args.max_steps, gamma=args.gamma, seed=args.seed,
                  progress=not args.quiet, env_id=env_id, sample=args.sample)
    if args.data:
        from torchrl_pcm.data import TrajectoryDataset

        kwargs["initial_observations"] = TrajectoryDataset.load(args.data)
    elif args.real_starts:
        from torchrl_pcm.envs import observations_from_env
        from torchrl_pcm.envs.factory import make_env

        kwargs["initial_observations"] = observations_from_env(make_env(env_id), args.num_rollouts, seed=args.seed)
    elif model.initial_observations is None:
        raise ValueError(f"{args.model} holds no initial states; pass --data DIR or --real-starts")
    return kwargs


def cmd_evaluate(args) -> None:
    from torchrl_pcm.evaluation import evaluate

    model, env_id, policies = _model_and_policies(args)
    results = evaluate(model, policies, **_ope_kwargs(args, model, env_id))
    _print_values(results)
    _write_json(args.json, {name: r.to_dict() for name, r in results.items()})


def cmd_select(args) -> None:
    from torchrl_pcm.evaluation import select

    true_values = _read_true_values(args.true_values) if args.true_values else None
    model, env_id, policies = _model_and_policies(args)
    if true_values is not None:
        missing = sorted(set(policies) - set(true_values))
        if missing:
            raise ValueError(f"{args.true_values} has no true value for {missing}")
    result = select(model, policies, true_values=true_values, **_ope_kwargs(args, model, env_id))
    print(result.table())
    print(f"selected: {result.best}")
    _write_json(args.json, result.to_dict())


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
        fqe_steps=args.fqe_steps,
        out_dir=args.out, reuse_dir=args.reuse,
    )
    # None: not given (0 and 0.0 are values, e.g. --action-weight 0)
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items() if v is not None}
    if args.preset is None and not (args.behaviour and args.targets):
        raise ValueError("give --preset NAME, or --behaviour SPEC... and --targets SPEC...")
    model = preset(args.preset).model if args.preset else dict(CPU_MODEL)
    model = {} if args.paper_size else dict(model)
    if args.embedding_size is not None:
        model["embedding_size"] = args.embedding_size
    overrides.update(model=model, progress=not args.quiet)
    run_benchmark(preset(args.preset, **overrides) if args.preset else BenchmarkConfig(**overrides))


# ---------------------------------------------------------------------------- parser
class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``torchrl-pcm train: error: ... (see --help)``, status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _discount(text: str) -> float:
    try:
        gamma = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"gamma must be a number in [0, 1], got {text!r}") from None
    if not 0.0 <= gamma <= 1.0:  # also rejects nan
        raise argparse.ArgumentTypeError(f"gamma must be in [0, 1], got {text}")
    return gamma


def _positive_int(text: str, least: int = 1) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"must be >= {least}, got {value}")
    return value


def _count(text: str) -> int:
    return _positive_int(text, least=0)


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the policy-spec epilog's layout and shows each real default (not None/False)."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        shown = default is not None and default is not False and default is not argparse.SUPPRESS
        if shown and "(default" not in text:
            text += " (default: %(default)s)"
        return text


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="torchrl-pcm", formatter_class=_Formatter,
        description="Policy-conditioned environment models for TorchRL: judge, pick and plan with "
                    "policies without touching the real system.",
        epilog=POLICY_SPEC_HELP,
    )
    # One thread by default: the networks are small, and on a busy machine torch's thread pool
    # made training updates 10-20x slower (measured on the 2-core development machine).
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads; 0 keeps torch's own choice")
    parser.add_argument("--debug", action="store_true",
                        help="show the full traceback of an error (also: TORCHRL_PCM_DEBUG=1)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name, func, help_text):
        p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=_Formatter,
                           epilog=POLICY_SPEC_HELP)
        p.set_defaults(func=func)
        p.add_argument("--quiet", action="store_true", help="no progress bars")
        return p

    p = add("quickstart", cmd_quickstart,
            "The whole job on built-in defaults (Hopper-v5): collect, train PCM and PAM, estimate "
            "held-out policies, compare with the simulator's true values; table, JSON and plot.")
    p.add_argument("--out", default=None, help="output directory (default quickstart-out)")
    p.add_argument("--seed", type=int, default=None, help="seed (default 0)")
    p.add_argument("--max-updates", type=int, default=None, help="training budget per model (default 3000)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per behaviour policy (default 10)")
    p.add_argument("--max-steps", "--horizon", type=_positive_int, default=None,
                   help="steps per imagined rollout and per true-value episode (default 1000)")

    from torchrl_pcm.benchmark import METHODS, PRESETS

    p = add("benchmark", cmd_benchmark,
            "OPE accuracy on held-out target policies: PCM vs PAM vs FQE, metrics over seeds; "
            "results.json, table.md and estimates.png (`quickstart` is the preset of that name).")
    p.add_argument("--preset", choices=sorted(PRESETS), default=None,
                   help="a ready configuration; the flags below override it")
    p.add_argument("--env", default=None, help="gymnasium id (default Hopper-v5)")
    p.add_argument("--policy-dir", default=None, help="where bare spec sources (ppo) are looked up as NAME.json")
    p.add_argument("--behaviour", nargs="+", default=None, metavar="SPEC", help="policies that collect the data")
    p.add_argument("--targets", nargs="+", default=None, metavar="SPEC", help="held-out policies to evaluate (>= 3)")
    p.add_argument("--episodes-per-policy", type=_positive_int, default=None, help="dataset episodes per behaviour policy")
    p.add_argument("--max-steps", type=_positive_int, default=None, help="step limit per episode")
    p.add_argument("--data-seed", type=int, default=None, help="seed of the collection and the true values")
    p.add_argument("--true-value-episodes", type=_positive_int, default=None, help="simulator episodes per target")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="training/evaluation seeds")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=None, help="methods to compare")
    p.add_argument("--max-updates", type=_positive_int, default=None, help="training budget per model")
    p.add_argument("--max-time-s", type=float, default=None, help="wall-clock training budget per model")
    p.add_argument("--action-weight", type=float, default=None, help="PCM's lambda (0 disables the decoder loss)")
    p.add_argument("--embedding-size", type=_positive_int, default=None, help="size of z")
    p.add_argument("--paper-size", action="store_true", help="the paper's model sizes instead of the preset's")
    p.add_argument("--num-rollouts", "--rollouts", type=_positive_int, default=None, help="imagined rollouts per target")
    p.add_argument("--eval-max-steps", "--horizon", type=_positive_int, default=None,
                   help="steps per imagined rollout and per true-value episode (default: --max-steps)")
    p.add_argument("--gamma", type=_discount, default=None, help=f"discount (default {DEFAULT_GAMMA})")
    p.add_argument("--fqe-steps", type=_positive_int, default=None, help="FQE gradient steps per target")
    p.add_argument("--out", default=None, help="output directory")
    p.add_argument("--reuse", default=None, metavar="DIR", help="reuse the dataset and true values of this run")

    p = add("collect", cmd_collect, "Collect a multi-policy offline dataset from a real env.")
    p.add_argument("--env", required=True, help="gymnasium id, e.g. Hopper-v5")
    p.add_argument("--policy", action="append", required=True, metavar="SPEC",
                   help="a behaviour policy (repeat for several; syntax below)")
    p.add_argument("--policy-factory", default=None, metavar="MODULE:FUNCTION",
                   help="builds the module of every PATH.pt policy that holds a state_dict "
                        "(spec syntax below; MODULE is imported: your own code)")
    p.add_argument("--episodes", type=_positive_int, default=10, help="episodes per policy")
    p.add_argument("--max-steps", type=_positive_int, default=1000, help="step limit per episode")
    p.add_argument("--seed", type=int, default=0, help="base reset seed")
    p.add_argument("--out", required=True, help="dataset directory to create")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset directory")

    p = add("true-value", cmd_true_value, "Monte-Carlo value of policies in the real env.")
    p.add_argument("--env", required=True, help="gymnasium id, e.g. Hopper-v5")
    p.add_argument("--policy", action="append", required=True, metavar="SPEC", help="policy (repeatable)")
    p.add_argument("--policy-factory", default=None, metavar="MODULE:FUNCTION",
                   help="builds the module of every PATH.pt policy that holds a state_dict "
                        "(spec syntax below; MODULE is imported: your own code)")
    p.add_argument("--episodes", type=_positive_int, default=10, help="episodes per policy")
    p.add_argument("--gamma", type=_discount, default=DEFAULT_GAMMA, help="discount")
    p.add_argument("--max-steps", type=_positive_int, default=1000, help="step limit per episode")
    p.add_argument("--seed", type=int, default=0, help="base seed (disjoint from collect's seeds)")
    p.add_argument("--json", default=None, help="write the results to this JSON file")

    p = add("train", cmd_train, "Train a PCM (or PAM with --pam) on a collected dataset.")
    p.add_argument("--data", required=True, help="dataset directory (from `collect`)")
    p.add_argument("--out", required=True, help="model file to write")
    p.add_argument("--pam", action="store_true", help="train the policy-agnostic ablation (no encoder)")
    p.add_argument("--max-updates", type=int, default=None, help="optimizer steps (default 4500)")
    p.add_argument("--max-time", type=float, default=None, help="wall-clock budget in seconds")
    p.add_argument("--seed", type=int, default=None, help="seed (default 0)")
    p.add_argument("--lr", type=float, default=None, help="Adam learning rate (default 1e-3)")
    p.add_argument("--batch-episodes", type=int, default=None, help="episodes per batch (default 32)")
    p.add_argument("--chunk-len", type=int, default=None, help="truncated-BPTT chunk (default 50)")
    p.add_argument("--eval-every", type=int, default=None, help="updates between holdout checks (default 200)")
    p.add_argument("--patience", type=int, default=None, help="holdout checks without gain before stopping (default 8)")
    p.add_argument("--action-weight", type=float, default=None, help="lambda of the action loss (default 0.01)")
    p.add_argument("--embedding-size", type=int, default=None, help="size of z (default 128)")
    p.add_argument("--logger", choices=["csv", "wandb", "tensorboard", "none"], default="csv",
                   help="metrics logger; wandb runs offline unless WANDB_MODE says otherwise")
    p.add_argument("--run-dir", default=None, help="checkpoints and logs (default: OUT without suffix)")
    p.add_argument("--checkpoint-every", type=_count, default=None, metavar="N",
                   help="updates between trainer checkpoints (RUN_DIR/last.pt; default 1000; 0: only at "
                        "the end and at Ctrl-C)")
    p.add_argument("--resume", default=None, metavar="CKPT", help="continue from a trainer checkpoint (last.pt)")
    def add_ope(p):
        p.add_argument("--model", required=True, help="a model file from `train`")
        p.add_argument("--policy", action="append", required=True, metavar="SPEC",
                       help="a target policy (repeatable; syntax below)")
        p.add_argument("--policy-factory", default=None, metavar="MODULE:FUNCTION",
                       help="builds the module of every PATH.pt policy that holds a state_dict "
                            "(spec syntax below; MODULE is imported: your own code)")
        p.add_argument("--env", default=None, help="gymnasium id (default: the one the model was trained on)")
        p.add_argument("--num-rollouts", "--rollouts", type=_positive_int, default=10, help="imagined rollouts per policy")
        p.add_argument("--max-steps", "--horizon", type=_positive_int, default=1000, help="steps per imagined rollout")
        p.add_argument("--gamma", type=_discount, default=DEFAULT_GAMMA, help="discount")
        p.add_argument("--seed", type=int, default=0, help="seed of start states and stochastic policies")
        p.add_argument("--sample", action="store_true", help="sample model predictions instead of the mean")
        p.add_argument("--data", default=None,
                       help="dataset whose episode starts seed the rollouts (default: the model's own)")
        p.add_argument("--real-starts", action="store_true",
                       help="start from the real env's reset states instead (needs the simulator)")
        p.add_argument("--json", default=None, help="write the results to this JSON file")

    p = add("evaluate", cmd_evaluate, "Off-policy evaluation: each policy's value inside the model.")
    add_ope(p)
    p = add("select", cmd_select, "Offline policy selection: rank policies by model value, pick the best.")
    add_ope(p)
    p.add_argument("--true-values", default=None,
                   help="JSON from `true-value` to report regret@1, rank correlation and error")

    p = add("mpc", cmd_mpc, "Model predictive control (CEM) on a real env with learned models and the "
                            "true simulator; returns and regrets.")
    p.add_argument("--model", action="append", default=None, metavar="[NAME=]FILE",
                   help="a model file to plan with (repeatable, e.g. PCM=pcm.pt --model PAM=pam.pt)")
    p.add_argument("--env", required=True, help="gymnasium id, e.g. HalfCheetah-v5")
    p.add_argument("--episodes", type=int, default=1, help="episodes per model")
    p.add_argument("--steps", type=int, default=100, help="real steps per episode")
    # names as in torchrl.modules.CEMPlanner; the old short names stay as aliases
    p.add_argument("--planning-horizon", "--horizon", type=int, default=30,
                   help="planning horizon (paper: 30)")
    p.add_argument("--num-candidates", "--candidates", type=int, default=500,
                   help="CEM candidates per iteration (paper: 500)")
    p.add_argument("--top-k", "--elites", type=int, default=50, help="CEM elites (paper: 50)")
    p.add_argument("--optim-steps", "--iterations", type=int, default=25,
                   help="CEM iterations (paper: 25)")
    p.add_argument("--particles", type=int, default=1, help="sampled predictions per candidate")
    p.add_argument("--no-true", action="store_true", help="skip planning with the true simulator")
    p.add_argument("--no-regret", action="store_true", help="skip the regret measurement")
    p.add_argument("--regret-every", type=int, default=1, help="measure the regret every N real steps")
    p.add_argument("--seed", type=int, default=0, help="seed")
    p.add_argument("--json", default=None, help="write the results to this JSON file")
    return parser


class _Interrupted(KeyboardInterrupt):
    """Ctrl-C, with what the command managed to save."""


# Errors that bad input raises (a missing or damaged file, a wrong value, a full disk): one line
# and status 2. Anything else is a bug and keeps its traceback; --debug shows it for these too.
USER_ERRORS = (ValueError, KeyError, TypeError, OSError, ImportError, EOFError, pickle.UnpicklingError)


def _one_line(err: BaseException) -> str:
    if isinstance(err, OSError) and err.filename is not None:
        message = f"{err.filename}: {err.strerror or err}"
    elif isinstance(err, KeyError) and err.args:
        message = str(err.args[0])
    else:
        message = str(err) or type(err).__name__
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    message = lines[0] if lines else type(err).__name__
    if len(lines) > 1:
        message += " [...] (--debug shows all)"
    if isinstance(err, KeyError | TypeError):
        message += f" ({type(err).__name__}; --debug shows the traceback)"
    return message


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0, 2 for a user error, 130 for Ctrl-C)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.threads < 0:
            parser.error(f"--threads must be >= 0, got {args.threads}")
    except SystemExit as done:  # --help, or a one-line usage error (_Parser.error)
        return done.code if isinstance(done.code, int) else 0
    debug = args.debug or os.environ.get("TORCHRL_PCM_DEBUG", "") not in ("", "0")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    try:
        if getattr(args, "json", None):
            _check_output_file(args.json, "--json")
        args.func(args)
    except KeyboardInterrupt as err:
        if debug:
            raise
        print(f"torchrl-pcm {args.command}: {err or 'interrupted'}", file=sys.stderr)
        return 130
    except USER_ERRORS as err:
        if debug:
            raise
        print(f"torchrl-pcm {args.command}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
