"""The ``torchrl-pcm`` command line: collect data, train PCM/PAM, evaluate, select, plan.

Run ``torchrl-pcm SUBCOMMAND --help`` for every flag.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from torchrl_pcm.policies.spec import POLICY_SPEC_HELP


def _policies(specs: list[str], env_id: str) -> dict:
    from torchrl_pcm.policies import make_policy

    policies = {}
    for spec in specs:
        name, module = make_policy(spec, env_id)
        if name in policies:
            raise SystemExit(f"error: two policies are named {name!r}; give one a name with @NAME")
        policies[name] = module
    return policies


def _write_json(path: str | None, payload) -> None:
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    tmp.replace(path)
    print(f"wrote {path}")


def _print_values(results) -> None:
    from torchrl_pcm.reporting import value_table

    print(value_table(results))


# ---------------------------------------------------------------------------- subcommands
def cmd_collect(args) -> None:
    from torchrl_pcm.data import TrajectoryDataset, collect

    data = collect(args.env, _policies(args.policy, args.env), num_episodes=args.episodes,
                   max_steps=args.max_steps, seed=args.seed, progress=not args.quiet)
    dataset = TrajectoryDataset(data)
    out = dataset.save(args.out, overwrite=args.overwrite)
    print(f"{dataset!r} saved to {out}")


def cmd_true_value(args) -> None:
    from torchrl_pcm.evaluation.true_value import true_value

    results = {
        name: true_value(args.env, policy, num_episodes=args.episodes, gamma=args.gamma,
                         max_steps=args.max_steps, seed=args.seed, name=name, progress=not args.quiet)
        for name, policy in _policies(args.policy, args.env).items()
    }
    _print_values(results)
    _write_json(args.json, {name: r.to_dict() for name, r in results.items()})


def cmd_train(args) -> None:
    import torch

    from torchrl_pcm.data import TrajectoryDataset
    from torchrl_pcm.training import TrainingConfig, WorldModelTrainer, build_model

    dataset = TrajectoryDataset.load(args.data)
    logger = None if args.logger == "none" else args.logger
    overrides = {k: v for k, v in dict(
        max_updates=args.max_updates, seed=args.seed, lr=args.lr, batch_episodes=args.batch_episodes,
        chunk_len=args.chunk_len, max_time_s=args.max_time, eval_every=args.eval_every,
        patience=args.patience, action_weight=args.action_weight,
    ).items() if v is not None}
    run_dir = Path(args.run_dir) if args.run_dir else Path(args.out).with_suffix("")
    if args.resume:
        trainer = WorldModelTrainer.resume(args.resume, dataset, out_dir=run_dir, logger=logger,
                                 progress=not args.quiet, **overrides)
    else:
        config = TrainingConfig(logger=logger, progress=not args.quiet, **overrides)
        torch.manual_seed(config.seed)
        model_overrides = {k: v for k, v in dict(embedding_size=args.embedding_size).items() if v is not None}
        model = build_model(dataset, policy_conditioned=not args.pam, **model_overrides)
        trainer = WorldModelTrainer(model, dataset, config, out_dir=run_dir)
    model = trainer.fit()
    model.save(args.out)
    kind = "PCM" if model.policy_conditioned else "PAM"
    print(f"{kind} trained for {trainer.updates} updates, best holdout dynamics MSE "
          f"{trainer.best_score:.5f}; saved to {args.out} (checkpoints and logs in {run_dir})")


def _model_and_policies(args):
    from torchrl_pcm.world_model import PolicyConditionedWorldModel

    model = PolicyConditionedWorldModel.load(args.model)
    env_id = args.env or model.env_id
    if env_id is None:
        raise ValueError(f"{args.model} does not record its task; pass --env ENV")
    return model, env_id, _policies(args.policy, env_id)


def _ope_kwargs(args, model, env_id) -> dict:
    kwargs = dict(num_rollouts=args.rollouts, horizon=args.horizon, gamma=args.gamma, seed=args.seed,
                  progress=not args.quiet, env_id=env_id, sample=args.sample)
    if args.data:
        from torchrl_pcm.data import TrajectoryDataset

        kwargs["initial_observations"] = TrajectoryDataset.load(args.data)
    elif args.real_starts:
        from torchrl_pcm.envs import observations_from_env
        from torchrl_pcm.envs.factory import make_env

        kwargs["initial_observations"] = observations_from_env(make_env(env_id), args.rollouts, seed=args.seed)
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

    model, env_id, policies = _model_and_policies(args)
    true_values = None
    if args.true_values:
        path = Path(args.true_values)
        if not path.is_file():
            raise FileNotFoundError(f"true-values file not found: {path}")
        payload = json.loads(path.read_text())
        true_values = {name: entry["value"] if isinstance(entry, dict) else float(entry)
                       for name, entry in payload.items()}
        missing = sorted(set(policies) - set(true_values))
        if missing:
            raise ValueError(f"{path} has no true value for {missing}")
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
    from torchrl_pcm.pipeline import QuickstartConfig, run_quickstart

    overrides = {k: v for k, v in dict(
        out_dir=args.out, seed=args.seed, max_updates=args.max_updates,
        episodes_per_policy=args.episodes, horizon=args.horizon,
    ).items() if v is not None}
    run_quickstart(QuickstartConfig(progress=not args.quiet, **overrides))


# ---------------------------------------------------------------------------- parser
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
    parser = argparse.ArgumentParser(
        prog="torchrl-pcm", formatter_class=_Formatter,
        description="Policy-conditioned environment models for TorchRL: judge, pick and plan with "
                    "policies without touching the real system.",
        epilog=POLICY_SPEC_HELP,
    )
    # One thread by default: the networks are small, and on a busy machine torch's thread pool
    # made training updates 10-20x slower (measured on the 2-core development machine).
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads; 0 keeps torch's own choice")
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
    p.add_argument("--horizon", type=int, default=None, help="OPE horizon (default 1000)")

    p = add("collect", cmd_collect, "Collect a multi-policy offline dataset from a real env.")
    p.add_argument("--env", required=True, help="gymnasium id, e.g. Hopper-v5")
    p.add_argument("--policy", action="append", required=True, metavar="SPEC",
                   help="a behaviour policy (repeat for several; syntax below)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per policy")
    p.add_argument("--max-steps", type=int, default=1000, help="step limit per episode")
    p.add_argument("--seed", type=int, default=0, help="base reset seed")
    p.add_argument("--out", required=True, help="dataset directory to create")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset directory")

    p = add("true-value", cmd_true_value, "Monte-Carlo value of policies in the real env.")
    p.add_argument("--env", required=True, help="gymnasium id, e.g. Hopper-v5")
    p.add_argument("--policy", action="append", required=True, metavar="SPEC", help="policy (repeatable)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per policy")
    p.add_argument("--gamma", type=float, default=0.995, help="discount")
    p.add_argument("--max-steps", type=int, default=1000, help="step limit per episode")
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
    p.add_argument("--resume", default=None, metavar="CKPT", help="continue from a trainer checkpoint (last.pt)")
    def add_ope(p):
        p.add_argument("--model", required=True, help="a model file from `train`")
        p.add_argument("--policy", action="append", required=True, metavar="SPEC",
                       help="a target policy (repeatable; syntax below)")
        p.add_argument("--env", default=None, help="gymnasium id (default: the one the model was trained on)")
        p.add_argument("--rollouts", type=int, default=10, help="imagined rollouts per policy")
        p.add_argument("--horizon", type=int, default=1000, help="rollout length")
        p.add_argument("--gamma", type=float, default=0.995, help="discount")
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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.threads < 0:
        parser.error(f"--threads must be >= 0, got {args.threads}")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    try:
        args.func(args)
    except (ValueError, KeyError, FileNotFoundError, FileExistsError, ImportError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"torchrl-pcm {args.command}: error: {message}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
