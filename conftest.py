"""Names every docstring example may use without importing them (``pytest --doctest-modules``)."""

import importlib.util

import pytest
import torch
from tensordict import TensorDict


@pytest.fixture(autouse=True)
def _doctest_names(doctest_namespace):
    doctest_namespace.update(torch=torch, TensorDict=TensorDict)


def pytest_collection_modifyitems(config, items):
    """The examples of ``torchrl_pcm.distributed`` need the optional Ray (extra ``ray``)."""
    if importlib.util.find_spec("ray") is not None:
        return
    skip = pytest.mark.skip(reason="needs Ray: pip install torchrl-pcm[ray]")
    for item in items:
        if item.name.startswith("torchrl_pcm.distributed."):
            item.add_marker(skip)
