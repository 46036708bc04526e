"""Both engines run the same round core: a tiny federation trained by the simulation and by
the Flower engine's ServerApp and ClientApps (their messages carried in this process,
``in_process``) gives the same metrics, the same W^g and P^g after every round, and the
same ledger entries, party by party, for both alignments and both clusterings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from audit.ledger import read_entries
from audit.schema import CHECKPOINT_GLOB, CHECKPOINTS_DIR, LEDGER_FILE, METRICS_FILE, LedgerKind
from fedskill.config import config_from_dict
from fedskill.deploy.launch import assemble_metrics, prepare_flower_run
from fedskill.run_dir import prepare_run_dir
from fedskill.train import train

from .in_process import train_in_process

SITES = 3
TINY = {
    "data": {"n_trajectories": 90},
    "model": {"prototypes": 4},
    "federation": {"clients": SITES, "rounds": 2, "local_epochs": 1, "batch_size": 64, "clusters": 4},
}
# A site's own ledger opens and closes with run_start and run_end; the simulation's one
# ledger is opened and closed once, by the server.
LEDGER_ENVELOPE = {LedgerKind.RUN_START, LedgerKind.RUN_END}


def _numbers(value, path="") -> dict:
    if isinstance(value, dict):
        return {k: v for key, item in value.items() for k, v in _numbers(item, f"{path}/{key}").items()}
    return {path: value}


def _kinds(entries, party) -> list[str]:
    """The kinds of ``party``'s entries (a client id, or None: the server's, which name no client)."""
    return [e["kind"] for e in entries if e.get("client") == party and e["kind"] not in LEDGER_ENVELOPE]


def _checkpoints(directory: Path) -> list[dict]:
    return [torch.load(p, weights_only=True) for p in sorted((directory / CHECKPOINTS_DIR).glob(CHECKPOINT_GLOB))]


# (model.kind, federation.alignment, federation.clustering); single aligns by one K-means
# step, so it has no GMM; GAIL (no prototypes) plays its policy in the source's public world.
CASES = [
    ("fedskill", "single", "kmeans"),
    ("fedskill", "loop", "kmeans"),
    ("fedskill", "loop", "gmm"),
    ("gail", "single", "kmeans"),
]


@pytest.mark.parametrize("kind, alignment, clustering", CASES)
def test_both_engines_train_the_same_federation(tmp_path, one_thread, kind, alignment, clustering):
    federation = {**TINY["federation"], "alignment": alignment, "clustering": clustering}
    config = config_from_dict({**TINY, "model": {**TINY["model"], "kind": kind}, "federation": federation})
    simulated = prepare_run_dir(config, tmp_path / "simulation")
    train(config, simulated, progress=False)
    run = prepare_flower_run(config, tmp_path / "flower")
    train_in_process(run)
    assemble_metrics(run)

    ours, theirs = (
        _numbers(json.loads((run.out / METRICS_FILE).read_text())),
        _numbers(json.loads((simulated / METRICS_FILE).read_text())),
    )
    assert ours.keys() == theirs.keys()
    for path, value in theirs.items():
        assert ours[path] == pytest.approx(value, abs=1e-6), path

    server, reference = _checkpoints(run.server_dir), _checkpoints(simulated)
    assert len(server) == len(reference) == config.federation.rounds
    for flower, simulation in zip(server, reference):
        assert flower.keys() == simulation.keys()
        for key in set(flower) - {"rounds_done"}:
            np.testing.assert_allclose(flower[key].numpy(), simulation[key].numpy(), rtol=0, atol=1e-6)

    simulation_ledger = list(read_entries(simulated / LEDGER_FILE))
    assert _kinds(read_entries(run.server_dir / LEDGER_FILE), None) == _kinds(simulation_ledger, None)
    for i, site_dir in enumerate(run.site_dirs):
        assert _kinds(read_entries(site_dir / LEDGER_FILE), i) == _kinds(simulation_ledger, i)
