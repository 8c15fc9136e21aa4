"""Fixtures shared by the test modules."""
from __future__ import annotations

import pytest
import torch


@pytest.fixture
def one_thread():
    """Run a test with one torch intra-op thread, restoring the setting after.

    Loops of thousands of tiny ops (env steps, CAC, small solves) only contend on a shared 2-core
    machine when torch spreads them over threads.
    """
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
