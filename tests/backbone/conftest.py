"""Fixtures of the backbone tests."""
import pytest
import torch


@pytest.fixture
def one_torch_thread():
    """One intra-op thread: on a shared 2-core machine, OpenMP threads spin-waiting on each other made
    small-tensor steps ~10x slower in CPU time. Restored afterwards. A module asks for it with
    ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
