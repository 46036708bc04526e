"""Fixtures shared by every test package."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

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


@dataclass(frozen=True)
class CliResult:
    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def run_cli(capsys, monkeypatch):
    """``fedskill-secure ARGS`` run in this process, from ``cwd``: the same ``main`` the console
    script calls, without the seconds an interpreter takes to import torch and Opacus. Each
    behaviour also has one test that starts the real executable in a subprocess."""
    from fedskill.cli import main

    def run(*args: object, cwd: Path | None = None) -> CliResult:
        if cwd is not None:
            monkeypatch.chdir(cwd)
        capsys.readouterr()
        try:
            code = main([str(arg) for arg in args])
        except SystemExit as exit:  # argparse's own refusals
            code = exit.code if isinstance(exit.code, int) else 2
        out, err = capsys.readouterr()
        return CliResult(code, out, err)

    return run


@pytest.fixture
def round_with_updates(tmp_path):
    """One round of the round core (``fedskill.rounds.algorithm.run_round``) over the
    simulation's channel, with each site's local update replaced by ``updates[site id]``
    (None: the site has nothing to upload), into a fresh run directory."""
    from fedskill.rounds.algorithm import run_round
    from fedskill.rounds.server import FederationServer
    from fedskill.train import SimulatedSites, simulated_sites

    def run(federation, updates, aggregator, round_index=0):
        run_dir = tmp_path / f"round-{len(list(tmp_path.iterdir()))}"
        run_dir.mkdir()
        server = FederationServer(federation.config, federation.server, run_dir)
        sites = simulated_sites(federation, run_dir, server)
        for site in sites:
            site.local_update = lambda broadcast, on_step, update=updates[site.id]: update
        return run_round(server, SimulatedSites(sites, aggregator), round_index)

    return run
