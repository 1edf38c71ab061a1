"""Shared fixtures: where the reference policy zoo lives, and deterministic torch."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]

# The suite's models are tiny: extra threads only add contention on a shared 2-core machine.
torch.set_num_threads(1)


def find_zoo() -> Path | None:
    """The shared zoo: $TORCHRL_PCM_ZOO, else ``../shared/zoo`` beside the repository."""
    env = os.environ.get("TORCHRL_PCM_ZOO")
    candidate = Path(env) if env else REPO.parent / "shared" / "zoo"
    return candidate if (candidate / "README.md").exists() else None


@pytest.fixture(scope="session")
def zoo_dir() -> Path:
    zoo = find_zoo()
    if zoo is None:
        pytest.skip("reference policy zoo not found: set TORCHRL_PCM_ZOO or place it at ../shared/zoo")
    return zoo


@pytest.fixture(autouse=True)
def _seed_torch():
    torch.manual_seed(0)
    yield
