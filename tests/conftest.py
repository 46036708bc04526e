"""Fixtures shared by every test package."""
from __future__ import annotations

import pytest
import torch


@pytest.fixture
def one_thread():
    """Small tensors on a 2-core machine: torch's extra threads only contend with each other
    and with anything else running, which made the DP tests up to 10x slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
