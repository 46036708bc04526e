"""The tiny federation both engines train (`train --engine flower` tests), its simulation
run, shared by the session, and the comparison of a flower run with it."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from audit.schema import CHECKPOINT_GLOB, CHECKPOINTS_DIR, METRICS_FILE, site_checkpoint_file
from fedskill.config import config_from_dict
from fedskill.deploy.launch import SERVER_DIR, SITES_DIR
from fedskill.run_dir import prepare_run_dir
from fedskill.train import train

SITES = 3
ROUNDS = 2
# tests/fedskill/test_cli_lifecycle.py's tiny federation, in one aggregation instance per round.
TINY = {
    "data": {"n_trajectories": 120},
    "model": {"prototypes": 4},
    "federation": {
        "clients": SITES,
        "rounds": ROUNDS,
        "local_epochs": 1,
        "batch_size": 64,
        "clusters": 4,
        "alignment": "single",
    },
}


def _numbers(value) -> dict:
    """Every number of a metrics file, by its path of keys."""
    if isinstance(value, dict):
        return {f"{key}/{path}": number for key, item in value.items() for path, number in _numbers(item).items()}
    if isinstance(value, list):
        return {f"{i}/{path}": number for i, item in enumerate(value) for path, number in _numbers(item).items()}
    return {"": value}


@dataclass(frozen=True)
class Simulated:
    """TINY trained by the simulation; what a flower run of TINY must equal."""

    config_file: Path  # TINY as YAML, for `train --config`
    run_dir: Path
    sites: int = SITES
    rounds: int = ROUNDS

    def assert_same_metrics(self, out: Path) -> None:
        flower = _numbers(json.loads((out / METRICS_FILE).read_text()))
        simulation = _numbers(json.loads((self.run_dir / METRICS_FILE).read_text()))
        assert flower.keys() == simulation.keys()
        for path, value in simulation.items():
            assert flower[path] == pytest.approx(value, abs=1e-6), path

    def assert_same_checkpoints(self, out: Path) -> None:
        """The server's W^g and P^g, and every site's prototypes, after every round."""
        server = out / SERVER_DIR
        names = sorted(p.name for p in (self.run_dir / CHECKPOINTS_DIR).glob(CHECKPOINT_GLOB))
        assert names == sorted(p.name for p in (server / CHECKPOINTS_DIR).glob(CHECKPOINT_GLOB))
        assert len(names) == ROUNDS
        for name in names:
            flower = torch.load(server / CHECKPOINTS_DIR / name, weights_only=True)
            simulation = torch.load(self.run_dir / CHECKPOINTS_DIR / name, weights_only=True)
            assert flower.keys() == simulation.keys() == {"rounds_done", "shared", "centroids"}
            for key in ("shared", "centroids"):
                np.testing.assert_allclose(flower[key].numpy(), simulation[key].numpy(), rtol=0, atol=1e-6)
        for i in range(SITES):  # and every site's prototypes, in its own directory
            site = out / SITES_DIR / f"site-{i}"
            for rounds, name in enumerate(names, start=1):
                flower = torch.load(site / CHECKPOINTS_DIR / name, weights_only=True)["prototypes"]
                simulation = torch.load(self.run_dir / site_checkpoint_file(i, rounds), weights_only=True)
                np.testing.assert_allclose(flower.numpy(), simulation["prototypes"].numpy(), rtol=0, atol=1e-6)


@pytest.fixture(scope="session")
def simulated(tmp_path_factory) -> Simulated:
    root = tmp_path_factory.mktemp("simulated")
    config_file = root / "tiny.yaml"
    config_file.write_text(yaml.safe_dump(TINY))
    config = config_from_dict(TINY)
    run_dir = prepare_run_dir(config, root / "run")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the sites' processes train (OMP_NUM_THREADS=1 in their environment)
    try:
        train(config, run_dir, progress=False)
    finally:
        torch.set_num_threads(threads)
    return Simulated(config_file, run_dir)


def processes_with_environment(entry: str) -> list[int]:
    """Live processes whose environment holds ``entry`` (KEY=VALUE)."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            environment = (proc / "environ").read_bytes().split(b"\0")
            state = (proc / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if entry.encode() in environment and state != "Z":
            found.append(int(proc.name))
    return found


@pytest.fixture(scope="session")  # a function of no state: module fixtures use it too
def left_behind():
    """Live processes of the federation whose runtime is ``OUT/flower``: every process of it
    (SuperLink, SuperNodes, SuperExecs, ServerApp and ClientApp processes) inherits FLWR_HOME
    from the launcher."""
    from fedskill.deploy.launch import WORK_DIR

    def find(out: Path) -> list[int]:
        return processes_with_environment(f"FLWR_HOME={(out / WORK_DIR / 'flwr-home').resolve()}")

    return find
