"""Shared test settings."""

import sys

import pytest


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny graphs on two shared, busy cores run 5-20x slower with two OpenMP threads than one."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
