"""The ``torchrl-pcm`` command line: collect data, train PCM/PAM, evaluate, select, plan.

Run ``torchrl-pcm SUBCOMMAND --help`` for every flag. User errors end in one line and status 2,
Ctrl-C in one line and status 130; ``--debug`` (or ``TORCHRL_PCM_DEBUG=1``) shows tracebacks.
"""

from __future__ import annotations

import os
import pickle
import sys

from torchrl_pcm.cli.commands import _check_output_file
from torchrl_pcm.cli.parser import build_parser

__all__ = ["build_parser", "main"]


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
