"""The ``torchrl-pcm`` argument parser: every subcommand, flag and help text."""

from __future__ import annotations

import argparse

from torchrl_pcm.cli.commands import (
    cmd_benchmark,
    cmd_collect,
    cmd_collect_replay,
    cmd_mpc,
    cmd_quickstart,
    cmd_train,
    cmd_true_value,
)
from torchrl_pcm.cli.ope_commands import cmd_evaluate, cmd_select
from torchrl_pcm.keys import DEFAULT_GAMMA, OPE_MEMBER_SAMPLING
from torchrl_pcm.policies.spec import POLICY_SPEC_HELP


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


def _fqe_candidate(text: str) -> tuple[float, int]:
    lr, sep, interval = text.partition(":")
    try:
        candidate = float(lr), int(interval)
    except ValueError:
        candidate = None
    if not sep or candidate is None or not candidate[0] > 0 or candidate[1] < 1:
        raise argparse.ArgumentTypeError(f"expected LEARNING_RATE:TARGET_UPDATE_INTERVAL such as 3e-4:5, got {text!r}")
    return candidate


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


def _add_policy_args(p, help_: str) -> None:
    """``--policy SPEC`` (repeatable) and ``--policy-factory``: every command that takes policies."""
    p.add_argument("--policy", action="append", required=True, metavar="SPEC", help=help_)
    p.add_argument("--policy-factory", default=None, metavar="MODULE:FUNCTION",
                   help="builds the module of every PATH.pt policy that holds a state_dict "
                        "(spec syntax below; MODULE is imported: your own code)")


def _add_batch_args(p) -> None:
    """Which episodes train, how batches are made and their shape, the learning-rate schedule and
    the loss's horizon: ``train`` and ``benchmark``."""
    from torchrl_pcm.data.splits import HOLDOUT_SPLITS
    from torchrl_pcm.objectives import ROLLOUT_ENCODERS
    from torchrl_pcm.training.config import BATCH_COMPOSITIONS, LR_SCHEDULES, TrainingConfig

    p.add_argument("--holdout-split", choices=HOLDOUT_SPLITS, default=None,
                   help="the holdout episodes that score the model: random episodes, every episode of random "
                        "behaviour policies (policies the model does not train on, as in OPE) or the data's last "
                        f"episodes (a training run's latest policies) (default {TrainingConfig.holdout_split})")
    p.add_argument("--holdout-fraction", type=float, default=None,
                   help=f"the share of episodes held out, in (0, 1) (default {TrainingConfig.holdout_fraction})")
    p.add_argument("--batch-episodes", type=int, default=None,
                   help=f"episode streams per batch (default {TrainingConfig.batch_episodes})")
    p.add_argument("--chunk-len", type=int, default=None,
                   help=f"truncated-BPTT chunk length (default {TrainingConfig.chunk_len})")
    p.add_argument("--batch-composition", choices=BATCH_COMPOSITIONS, default=None,
                   help="whole random episodes read together, or independent episode streams that move "
                        f"to a fresh episode when theirs ends (default {TrainingConfig.batch_composition})")
    p.add_argument("--lr-schedule", choices=LR_SCHEDULES, default=None,
                   help=f"constant, or a half cosine down to lr/10 at --max-updates "
                        f"(default {TrainingConfig.lr_schedule})")
    p.add_argument("--rollout-steps", type=int, default=None, metavar="K",
                   help="also train on the model's own open-loop predictions up to K steps ahead "
                        f"(default {TrainingConfig.rollout_steps}: the one-step loss only)")
    p.add_argument("--rollout-stride", type=int, default=None, metavar="S",
                   help="start those open-loop chains at every S-th step of a chunk only "
                        f"(default {TrainingConfig.rollout_stride}: from every step)")
    p.add_argument("--rollout-encoder", choices=ROLLOUT_ENCODERS, default=None,
                   help="PCM: the embedding those chains read: teacher-forced from the data, or the encoder "
                        "reading the chain's predicted states (predicted_fixed: as constants, so only the dynamics "
                        f"learn from them) (default {TrainingConfig.rollout_encoder})")
    p.add_argument("--action-stride", type=int, default=None, metavar="S",
                   help="score the decoder's action reconstruction at every S-th step of a chunk only "
                        f"(default {TrainingConfig.action_stride}; 1: every step, as the paper)")
    p.add_argument("--encoder-warmup", type=_count_or_fraction, default=None, metavar="W",
                   help="PCM: train the dynamics alone, on the encoder's start embedding, for the first "
                        "updates, at about a PAM update's cost: a fraction of --max-updates (e.g. 0.6) or a "
                        f"count (e.g. 600; 0: none; default {TrainingConfig.encoder_warmup}, "
                        "a benchmark preset's where it sets one: the zoo presets' 0.6)")
    p.add_argument("--input-noise", type=float, default=None, metavar="SIGMA",
                   help="train the dynamics on observations perturbed by Gaussian noise of SIGMA data stds, "
                        "scored against the real next observation, against compounding error "
                        f"(default {TrainingConfig.input_noise}: none)")
    p.add_argument("--embedding-dropout", type=float, default=None, metavar="P",
                   help="PCM: while training, each step's dynamics read the encoder's start embedding in place "
                        "of their own with probability P, so they cannot lean on the details of one episode's "
                        f"embedding (default {TrainingConfig.embedding_dropout}: none)")


def _count_or_fraction(text: str) -> int | float:
    """``"600"`` -> 600 (updates), ``"0.6"`` -> 0.6 (a fraction)."""
    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a count or a fraction, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    from torchrl_pcm.training.config import SELECTION_METRICS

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
    from torchrl_pcm.envs.step import MEMBER_SAMPLING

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
    p.add_argument("--max-updates", type=_positive_int, default=None, help="training budget per model (default: the preset's; 600 without one)")
    p.add_argument("--max-time-s", type=float, default=None, help="wall-clock training budget per model")
    p.add_argument("--action-weight", type=float, default=None, help="PCM's lambda (0 disables the decoder loss)")
    p.add_argument("--embedding-size", type=_positive_int, default=None, help="size of z")
    p.add_argument("--paper-size", action="store_true", help="the paper's model sizes instead of the preset's")
    p.add_argument("--num-rollouts", "--rollouts", type=_positive_int, default=None, help="imagined rollouts per target")
    p.add_argument("--eval-max-steps", "--horizon", type=_positive_int, default=None,
                   help="steps per imagined rollout and per true-value episode (default: --max-steps)")
    p.add_argument("--gamma", type=_discount, default=None, help=f"discount (default {DEFAULT_GAMMA})")
    p.add_argument("--fqe-steps", type=_positive_int, default=None, help="FQE gradient steps per target")
    p.add_argument("--fqe-grid", type=_fqe_candidate, nargs="+", default=None, metavar="LR:INTERVAL",
                   help="FQE settings (learning rate:target update interval) to choose from per seed, by "
                        "the error on the behaviour policies' values in the data, e.g. 3e-4:5 1e-4:5 3e-4:20")
    p.add_argument("--ensemble-size", type=_positive_int, default=None,
                   help="PCM and PAM as ensembles of this many members (adds interval coverage to the report)")
    p.add_argument("--bootstrap", action="store_true", default=None,
                   help="ensembles: each member trains on its own bootstrap resample of episodes")
    p.add_argument("--member-sampling", choices=MEMBER_SAMPLING, default=None,
                   help="ensembles in OPE: the members' mean prediction (mean, default), a random member "
                        "each step (step) or one member per rollout (trajectory)")
    p.add_argument("--selection-metric", choices=SELECTION_METRICS, default=None,
                   help="holdout score that picks each model's kept weights (default dynamics_mse)")
    _add_batch_args(p)
    p.add_argument("--out", default=None, help="output directory")
    p.add_argument("--reuse", default=None, metavar="DIR", help="reuse the dataset and true values of this run")

    p = add("collect", cmd_collect, "Collect a multi-policy offline dataset from a real env.")
    p.add_argument("--env", required=True, help="gymnasium id, e.g. Hopper-v5")
    _add_policy_args(p, "a behaviour policy (repeat for several; syntax below)")
    p.add_argument("--episodes", type=_positive_int, default=10, help="episodes per policy")
    p.add_argument("--max-steps", type=_positive_int, default=1000, help="step limit per episode")
    p.add_argument("--seed", type=int, default=0, help="base reset seed")
    p.add_argument("--out", required=True, help="dataset directory to create")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset directory")

    p = add("collect-replay", cmd_collect_replay,
            "Record a policy-training run on the real env as a dataset (many policies of rising quality, "
            "like D4RL's medium-replay sets): every rollout of an ARS run, or every step of a SAC run.")
    p.add_argument("--env", required=True, help="gymnasium id, e.g. Hopper-v5")
    p.add_argument("--algorithm", choices=("ars", "sac"), default="ars",
                   help="ars: linear policies, one per episode (default); sac: TorchRL's SAC, its replay buffer")
    ars = p.add_argument_group("ARS (--algorithm ars)")
    ars.add_argument("--iterations", type=_positive_int, default=None,
                     help="ARS iterations (2 x --directions episodes each; default 40)")
    ars.add_argument("--directions", type=_positive_int, default=None, help="ARS directions per iteration (default 8)")
    ars.add_argument("--top", type=_positive_int, default=None,
                     help="best directions per update (default half of --directions)")
    ars.add_argument("--step-size", type=float, default=None, help="ARS step size (default: the task's)")
    ars.add_argument("--noise", type=float, default=None, help="exploration noise (default: the task's)")
    ars.add_argument("--alive-bonus", type=float, default=None,
                     help="subtracted from each training reward, not from the data's (default: the task's)")
    ars.add_argument("--record-every", type=_positive_int, default=None,
                     help="record the rollouts of every K-th iteration (default 1)")
    sac = p.add_argument_group("SAC (--algorithm sac)")
    sac.add_argument("--steps", type=_positive_int, default=None, help="env steps of the run (default 100000)")
    sac.add_argument("--random-steps", type=_count, default=None,
                     help="leading uniform-random steps (default 5000)")
    sac.add_argument("--hidden", type=_positive_int, default=None, help="hidden width of SAC's networks (default 128)")
    p.add_argument("--max-steps", type=_positive_int, default=1000, help="step limit per episode")
    p.add_argument("--seed", type=int, default=0, help="seed of the run")
    p.add_argument("--out", required=True, help="dataset directory to create")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset directory")

    p = add("true-value", cmd_true_value, "Monte-Carlo value of policies in the real env.")
    p.add_argument("--env", required=True, help="gymnasium id, e.g. Hopper-v5")
    _add_policy_args(p, "policy (repeatable)")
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
    p.add_argument("--eval-every", type=int, default=None, help="updates between holdout checks (default 200)")
    p.add_argument("--patience", type=int, default=None, help="holdout checks without gain before stopping (default 8)")
    p.add_argument("--action-weight", type=float, default=None, help="lambda of the action loss (default 0.01)")
    p.add_argument("--embedding-size", type=int, default=None, help="size of z (default 128)")
    p.add_argument("--ensemble-size", type=_positive_int, default=1,
                   help="train an ensemble of this many members in one batched model (default 1)")
    p.add_argument("--bootstrap", action="store_true",
                   help="ensembles: each member trains on its own bootstrap resample of episodes")
    p.add_argument("--num-elites", type=_positive_int, default=None,
                   help="ensembles: keep the best N members by holdout error (default: all)")
    p.add_argument("--selection-metric", choices=SELECTION_METRICS, default=None,
                   help="holdout score for early stopping and the kept weights (default dynamics_mse)")
    _add_batch_args(p)
    p.add_argument("--logger", choices=["csv", "wandb", "tensorboard", "none"], default="csv",
                   help="metrics logger; wandb runs offline unless WANDB_MODE says otherwise")
    p.add_argument("--run-dir", default=None, help="checkpoints and logs (default: OUT without suffix)")
    p.add_argument("--checkpoint-every", type=_count, default=None, metavar="N",
                   help="updates between trainer checkpoints (RUN_DIR/last.pt; default 1000; 0: only at "
                        "the end and at Ctrl-C)")
    p.add_argument("--resume", default=None, metavar="CKPT", help="continue from a trainer checkpoint (last.pt)")
    p.add_argument("--mmap", action="store_true",
                   help="read the dataset through memory maps, episode by episode, instead of loading it "
                        "(datasets larger than RAM; the same weights)")
    p.add_argument("--distributed", action="store_true",
                   help="train across the processes torchrun starts (torchrun --nproc_per_node N -m "
                        "torchrl_pcm.cli train ... --distributed): DDP, gloo on CPU, NCCL on GPU")
    p.add_argument("--distributed-sampling", choices=("independent", "shard"), default=None,
                   help="--distributed: each rank draws its share of a batch from its own stream "
                        "(independent, default), or keeps its share of the single-process batch (shard: "
                        "the single-process result up to float rounding)")
    def add_ope(p):
        from torchrl_pcm.envs.step import MEMBER_SAMPLING

        p.add_argument("--model", required=True, nargs="+", metavar="FILE",
                       help="a model file from `train`; several (e.g. one per training seed) act as one "
                            "ensemble of their members, with a model-error interval")
        _add_policy_args(p, "a target policy (repeatable; syntax below)")
        p.add_argument("--env", default=None, help="gymnasium id (default: the one the model was trained on)")
        p.add_argument("--num-rollouts", "--rollouts", type=_positive_int, default=10, help="imagined rollouts per policy")
        p.add_argument("--max-steps", "--horizon", type=_positive_int, default=1000, help="steps per imagined rollout")
        p.add_argument("--gamma", type=_discount, default=DEFAULT_GAMMA, help="discount")
        p.add_argument("--seed", type=int, default=0, help="seed of start states and stochastic policies")
        p.add_argument("--sample", action="store_true", help="sample model predictions instead of the mean")
        p.add_argument("--member-sampling", choices=MEMBER_SAMPLING, default=OPE_MEMBER_SAMPLING,
                       help="ensemble models: each step takes the members' mean prediction (mean, default) "
                            "or a random member's (step), or each rollout follows one member (trajectory); "
                            "the model-error interval always comes from every member's own rollouts")
        p.add_argument("--data", default=None,
                       help="dataset whose episode starts seed the rollouts (default: the model's own)")
        p.add_argument("--real-starts", action="store_true",
                       help="start from the real env's reset states instead (needs the simulator)")
        p.add_argument("--json", default=None, help="write the results to this JSON file")
        p.add_argument("--ray", default=None, metavar="local|ADDRESS",
                       help="evaluate the policies on Ray workers: 'local' starts Ray on this "
                            "machine, ADDRESS joins a cluster (auto, HOST:PORT, ray://HOST:10001); "
                            "needs pip install torchrl-pcm[ray]")
        p.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                       help="Ray workers, each loading the model once (default 2; with --ray)")

    p = add("evaluate", cmd_evaluate, "Off-policy evaluation: each policy's value inside the model.")
    add_ope(p)
    p.add_argument("--support", action="store_true",
                   help="also each policy's imagined states' median distance to the nearest state of --data "
                        "(the training data), beside the data's own held-out episodes' (far beyond it: the "
                        "model extrapolates)")
    p = add("select", cmd_select, "Offline policy selection: rank policies by model value, pick the best.")
    add_ope(p)
    p.add_argument("--true-values", default=None,
                   help="JSON from `true-value` to report regret@1, rank correlation and error")
    p.add_argument("--rank-by", choices=("value", "lcb"), default="value",
                   help="rank by the estimate, or by its lower confidence bound (pessimistic: the total "
                        "interval's low end with an ensemble model, else the rollout CI's)")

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
