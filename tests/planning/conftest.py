"""Planning tests run single-threaded: on shared, oversubscribed cores torch's thread pool is
slower by orders of magnitude for these small batches."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
