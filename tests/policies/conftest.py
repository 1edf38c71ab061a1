"""Fixtures of the policy tests: the raw RL-Zoo checkpoints of ``../shared/sb3-zoo``."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.conftest import REPO, find_zoo


def find_sb3_zoo() -> Path | None:
    """$TORCHRL_PCM_SB3_ZOO, else ``sb3-zoo`` beside the reference zoo, else ``../shared/sb3-zoo``."""
    env = os.environ.get("TORCHRL_PCM_SB3_ZOO")
    if env:
        candidate = Path(env)
    else:
        zoo = find_zoo()
        candidate = (zoo.parent if zoo is not None else REPO.parent / "shared") / "sb3-zoo"
    return candidate if (candidate / "README.md").exists() else None


@pytest.fixture(scope="session")
def sb3_zoo_dir() -> Path:
    zoo = find_sb3_zoo()
    if zoo is None:
        pytest.skip("raw RL-Zoo checkpoints not found: set TORCHRL_PCM_SB3_ZOO or place them at ../shared/sb3-zoo")
    return zoo
