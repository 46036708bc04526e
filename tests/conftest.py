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


class Interrupt(Exception):
    """Raised from a training callback to stop a run the way a crash would."""


@pytest.fixture
def train_interrupted_after_first_round():
    """Train ``config`` into ``run_dir`` and stop it by an exception after the first round (index 0)."""
    from fedskill.train import train

    def run(config, run_dir) -> None:
        def stop(report):
            if report.round == 0:
                raise Interrupt

        with pytest.raises(Interrupt):
            train(config, run_dir, progress=False, on_round=stop)

    return run
