"""What the scripts that read finished benchmark runs share: the table cell and the ``--data`` rule."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def cell(xs, fmt=".3f") -> str:
    """``mean ± std`` over seeds (``ddof=1``; 0 for one seed)."""
    return f"{np.mean(xs):{fmt}} ± {np.std(xs, ddof=1) if len(xs) > 1 else 0.0:{fmt}}"


def data_folders(parser, runs: list[Path], data: list[Path] | None) -> list[Path]:
    """Each run's dataset folder: ``--data`` gives one for all runs or one per run, else ``RUN/data``."""
    data = data or [run / "data" for run in runs]
    if len(data) not in (1, len(runs)):
        parser.error(f"--data takes one folder or one per run ({len(runs)}), got {len(data)}")
    return data * len(runs) if len(data) == 1 else data
