"""Names every docstring example may use without importing them (``pytest --doctest-modules``)."""

import pytest
import torch
from tensordict import TensorDict


@pytest.fixture(autouse=True)
def _doctest_names(doctest_namespace):
    doctest_namespace.update(torch=torch, TensorDict=TensorDict)
