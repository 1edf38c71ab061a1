"""What the scripts that read finished benchmark runs share: the table cell, their command line and
``--data`` rule, and how a figure is saved."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def sd(xs) -> float:
    """The seeds' sample standard deviation (``ddof=1``, as the benchmark's ``seed_std``; 0 for one seed)."""
    return float(np.std(xs, ddof=1)) if len(xs) > 1 else 0.0


def cell(xs, fmt=".3f") -> str:
    """``mean ± sd`` over seeds."""
    return f"{np.mean(xs):{fmt}} ± {sd(xs):{fmt}}"


def folders(spec) -> list[Path]:
    """The folders of one setting given as ``DIR`` or ``DIR,DIR2,...`` (its seeds run into several)."""
    return [Path(p) for p in str(spec).split(",")]


def label(spec) -> str:
    """A setting's name in the tables: its first folder's, ``(+N folders)`` when joined from more."""
    first, *rest = folders(spec)
    return first.name + (f" (+{len(rest)} folder{'s' * (len(rest) > 1)})" if rest else "")


def runs_parser(description: str, runs_help: str) -> argparse.ArgumentParser:
    """The command line of a script over finished runs: the run folders and ``--data``."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="+", help=runs_help)
    parser.add_argument("--data", type=Path, nargs="+",
                        help="each run's dataset folder, one for all or one per run (default: RUN/data)")
    return parser


def data_folders(parser, runs: list[Path], data: list[Path] | None) -> list[Path]:
    """Each run's dataset folder: ``--data`` gives one for all runs or one per run, else ``RUN/data``
    (a ``DIR,DIR2`` run's first folder's)."""
    data = data or [folders(run)[0] / "data" for run in runs]
    if len(data) not in (1, len(runs)):
        parser.error(f"--data takes one folder or one per run ({len(runs)}), got {len(data)}")
    return data * len(runs) if len(data) == 1 else data


def run_training_config(results: dict, seed: int):
    """The :class:`~torchrl_pcm.training.TrainingConfig` fields that decide a finished run's holdout
    split for ``seed`` (its ``holdout_split`` and ``holdout_fraction``), quiet: to rebuild that split."""
    from torchrl_pcm.training import TrainingConfig

    c = results["config"]
    return TrainingConfig(seed=int(seed), logger=None, progress=False,
                          holdout_split=c.get("holdout_split", TrainingConfig.holdout_split),
                          holdout_fraction=c.get("holdout_fraction", TrainingConfig.holdout_fraction))


def fqe_setting(fits: dict, config: dict) -> tuple[float, int]:
    """The (learning rate, target update interval) of one seed's FQE fits in a ``results.json``
    (``training.FQE.SEED``; runs made before the benchmark recorded them: the ``config``'s)."""
    return (float(fits.get("learning_rate", config["fqe_lr"])),
            int(fits.get("target_update_interval", config["fqe_target_update_interval"])))


def save_figure(fig, path: Path, dpi: int = 110) -> None:
    """Lay out ``fig``, write it to ``path`` (making its folder) and say where."""
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    print(f"plot: {path}")
