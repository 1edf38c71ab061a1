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

    data = collect(args.env, _policies(args.policy, args.env), episodes_per_policy=args.episodes,
                   max_steps=args.max_steps, seed=args.seed, progress=not args.quiet)
    dataset = TrajectoryDataset(data)
    out = dataset.save(args.out, overwrite=args.overwrite)
    print(f"{dataset!r} saved to {out}")


def cmd_true_value(args) -> None:
    from torchrl_pcm.data import true_value

    results = {
        name: true_value(args.env, policy, episodes=args.episodes, gamma=args.gamma,
                         max_steps=args.max_steps, seed=args.seed, name=name, progress=not args.quiet)
        for name, policy in _policies(args.policy, args.env).items()
    }
    _print_values(results)
    _write_json(args.json, {name: r.to_dict() for name, r in results.items()})


def cmd_train(args) -> None:
    import torch

    from torchrl_pcm.data import TrajectoryDataset
    from torchrl_pcm.training import Trainer, TrainerConfig, build_model

    dataset = TrajectoryDataset.load(args.data)
    logger = None if args.logger == "none" else args.logger
    overrides = {k: v for k, v in dict(
        max_updates=args.max_updates, seed=args.seed, lr=args.lr, batch_episodes=args.batch_episodes,
        chunk_len=args.chunk_len, max_time_s=args.max_time, eval_every=args.eval_every,
        patience=args.patience, action_weight=args.action_weight,
    ).items() if v is not None}
    run_dir = Path(args.run_dir) if args.run_dir else Path(args.out).with_suffix("")
    if args.resume:
        trainer = Trainer.resume(args.resume, dataset, out_dir=run_dir, logger=logger,
                                 progress=not args.quiet, **overrides)
    else:
        config = TrainerConfig(logger=logger, progress=not args.quiet, **overrides)
        torch.manual_seed(config.seed)
        model_overrides = {k: v for k, v in dict(embedding_size=args.embedding_size).items() if v is not None}
        model = build_model(dataset, policy_conditioned=not args.pam, **model_overrides)
        trainer = Trainer(model, dataset, config, out_dir=run_dir)
    model = trainer.fit()
    model.save(args.out)
    kind = "PCM" if model.policy_conditioned else "PAM"
    print(f"{kind} trained for {trainer.updates} updates, best holdout dynamics MSE "
          f"{trainer.best_score:.5f}; saved to {args.out} (checkpoints and logs in {run_dir})")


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
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default: torch's own choice)")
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
    p.add_argument("--max-updates", type=int, default=None, help="training budget per model (default 1500)")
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
    p.add_argument("--max-updates", type=int, default=None, help="optimizer steps (default 6000)")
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
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    try:
        args.func(args)
    except (ValueError, KeyError, FileNotFoundError, FileExistsError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"torchrl-pcm {args.command}: error: {message}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
