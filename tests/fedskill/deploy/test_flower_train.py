"""`fedskill-secure train --engine flower`: the server and three sites as separate processes on
Flower's deployment runtime train the same model as the simulation, the server's directory
holds none of a site's secrets, and no process is left behind."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from audit.ledger import read_entries, scan_ledger, verify_chain
from audit.matching import Needles
from audit.schema import (
    ACCOUNTANT_FILE,
    CHECKPOINT_GLOB,
    CHECKPOINTS_DIR,
    LEDGER_FILE,
    METRICS_FILE,
    PROJECTION_FILE,
    SECAGG_PARTICIPATION_FILE,
    SERVER_VIEW_DIR,
    TRAINING_CURVES_FILE,
    LedgerKind,
    site_checkpoint_file,
)
from fedskill.config import config_from_dict
from fedskill.deploy.launch import SERVER_DIR, SITES_DIR, WORK_DIR
from fedskill.deploy.site import load_site
from fedskill.deploy.site_data import TRAJECTORIES_FILE
from fedskill.train import prepare_run_dir, train
from privacy.secagg import crypto

SITES = 3
ROUNDS = 2


def _tiny() -> dict:
    """tests/fedskill/test_cli_lifecycle.py's tiny federation, in one instance per round."""
    return {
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


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same configuration trained by both engines: (flower OUT, simulation run directory)."""
    from fedskill.cli import main

    root = tmp_path_factory.mktemp("engines")
    config_file = root / "tiny.yaml"
    config_file.write_text(yaml.safe_dump(_tiny()))
    out = root / "flower"
    assert main(["train", "--engine", "flower", "--config", str(config_file), "--out", str(out)]) == 0
    config = config_from_dict(_tiny())
    simulated = prepare_run_dir(config, root / "simulation")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the sites' processes train (OMP_NUM_THREADS=1 in their environment)
    try:
        train(config, simulated, progress=False)
    finally:
        torch.set_num_threads(threads)
    return out, simulated


pytestmark = pytest.mark.slow


def _numbers(value):
    """Every number of a metrics file, by its path of keys."""
    if isinstance(value, dict):
        return {f"{key}/{path}": number for key, item in value.items() for path, number in _numbers(item).items()}
    if isinstance(value, list):
        return {f"{i}/{path}": number for i, item in enumerate(value) for path, number in _numbers(item).items()}
    return {"": value}


def test_both_engines_give_the_same_metrics(runs):
    out, simulated = runs
    flower = _numbers(json.loads((out / METRICS_FILE).read_text()))
    simulation = _numbers(json.loads((simulated / METRICS_FILE).read_text()))
    assert flower.keys() == simulation.keys()
    for path, value in simulation.items():
        assert flower[path] == pytest.approx(value, abs=1e-6), path


def test_both_engines_give_the_same_server_state_after_every_round(runs):
    out, simulated = runs
    server = out / SERVER_DIR
    names = sorted(p.name for p in (simulated / CHECKPOINTS_DIR).glob(CHECKPOINT_GLOB))
    assert names == sorted(p.name for p in (server / CHECKPOINTS_DIR).glob(CHECKPOINT_GLOB))
    assert len(names) == ROUNDS
    for name in names:
        flower = torch.load(server / CHECKPOINTS_DIR / name, weights_only=True)
        simulation = torch.load(simulated / CHECKPOINTS_DIR / name, weights_only=True)
        assert flower.keys() == simulation.keys() == {"rounds_done", "shared", "centroids"}
        for key in ("shared", "centroids"):
            np.testing.assert_allclose(flower[key].numpy(), simulation[key].numpy(), rtol=0, atol=1e-6)
    for i in range(SITES):  # and every site's prototypes, in its own directory
        site = out / SITES_DIR / f"site-{i}"
        for name in names:
            flower = torch.load(site / CHECKPOINTS_DIR / name, weights_only=True)["prototypes"]
            simulation = torch.load(simulated / site_checkpoint_file(i, int(name[6:10])), weights_only=True)
            np.testing.assert_allclose(flower.numpy(), simulation["prototypes"].numpy(), rtol=0, atol=1e-6)


def test_each_party_keeps_its_own_ledger(runs):
    out, _ = runs
    server = [e["kind"] for e in read_entries(out / SERVER_DIR / LEDGER_FILE)]
    assert server == ["run_start", *["secagg_instance", "round"] * ROUNDS, "run_end"]
    assert verify_chain(scan_ledger(out / SERVER_DIR / LEDGER_FILE)).intact
    for i in range(SITES):
        site = out / SITES_DIR / f"site-{i}"
        entries = list(read_entries(site / LEDGER_FILE))
        assert [e["kind"] for e in entries] == [LedgerKind.RUN_START, LedgerKind.PROJECTION, LedgerKind.RUN_END]
        assert entries[1]["file"] == PROJECTION_FILE and (site / PROJECTION_FILE).is_file()
        assert verify_chain(scan_ledger(site / LEDGER_FILE)).intact
        for name in (SECAGG_PARTICIPATION_FILE, TRAINING_CURVES_FILE, METRICS_FILE):
            assert (site / name).is_file(), name
        assert not (site / ACCOUNTANT_FILE).exists()  # not a DP run


def _site_secrets(site_dir: Path) -> tuple[list[bytes], list[np.ndarray]]:
    """(byte strings, float64 vectors) that only the site may hold: its private key (raw, hex,
    PEM), its data path and the raw bytes of its first training trajectory; its projected
    prototypes, each alone and all together. (Its checkpointed prototypes are not among
    them: each was matched to a centroid the server computed from the sums.)"""
    site = load_site(site_dir)
    raw = site.identity.private_bytes_raw()
    with np.load(Path(site.record.data) / TRAJECTORIES_FILE, allow_pickle=False) as data:
        first = data["train_states"][: int(data["train_lengths"][0])].tobytes()
    texts = [raw, raw.hex().encode(), crypto.identity_to_pem(site.identity), site.record.data.encode(), first]
    with np.load(site_dir / PROJECTION_FILE) as projection:
        projected = projection["prototypes"]
    return texts, [projected, *projected]


def test_the_servers_directory_holds_no_secret_of_any_site(runs):
    out, _ = runs
    server = out / SERVER_DIR
    files = [path for path in server.rglob("*") if path.is_file()]
    assert any(path.parent.name == SERVER_VIEW_DIR for path in files), "the server's view is among them"
    for i in range(SITES):
        texts, vectors = _site_secrets(out / SITES_DIR / f"site-{i}")
        needles = Needles([v.ravel() for v in vectors])
        for path in files:
            payload = path.read_bytes()
            for secret in texts:
                assert secret not in payload, f"site {i}'s secret in {path}"
            assert needles.find_bytes(payload) == {}, f"site {i}'s prototypes in {path}"
            if path.parent.name == SERVER_VIEW_DIR:
                decoded = np.array(json.loads(path.read_text())["decoded_sum"])
                assert needles.find_runs(decoded) == {}, f"site {i}'s prototypes in the sum of {path}"


def _processes_with_environment(entry: bytes) -> list[int]:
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
        if entry in environment and state != "Z":
            found.append(int(proc.name))
    return found


def test_no_process_of_the_federation_is_left_behind(runs):
    out, _ = runs
    flwr_home = (out / WORK_DIR / "flwr-home").resolve()
    # Every process of the federation (SuperLink, SuperNodes, SuperExecs, ServerApp and
    # ClientApp processes) inherits FLWR_HOME from the launcher.
    assert _processes_with_environment(f"FLWR_HOME={flwr_home}".encode()) == []
