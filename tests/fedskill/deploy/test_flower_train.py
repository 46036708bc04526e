"""`fedskill-secure train --engine flower`: the server and three sites as separate processes on
Flower's deployment runtime train the same model as the simulation, the server's directory
holds none of a site's secrets, and no process is left behind."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from audit.ledger import read_entries, scan_ledger, verify_chain
from audit.matching import Needles
from audit.schema import (
    ACCOUNTANT_FILE,
    LEDGER_FILE,
    METRICS_FILE,
    PROJECTION_FILE,
    SECAGG_PARTICIPATION_FILE,
    SERVER_VIEW_DIR,
    TRAINING_CURVES_FILE,
    LedgerKind,
)
from fedskill.deploy.launch import SERVER_DIR, SITES_DIR
from fedskill.deploy.site import load_site
from fedskill.deploy.site_data import TRAJECTORIES_FILE
from privacy.secagg import crypto

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def out(tmp_path_factory, simulated):
    """TINY trained by `train --engine flower`: its OUT directory."""
    from fedskill.cli import main

    out = tmp_path_factory.mktemp("engines") / "flower"
    assert main(["train", "--engine", "flower", "--config", str(simulated.config_file), "--out", str(out)]) == 0
    return out


def test_both_engines_give_the_same_metrics(out, simulated):
    simulated.assert_same_metrics(out)


def test_both_engines_give_the_same_state_after_every_round(out, simulated):
    simulated.assert_same_checkpoints(out)


def test_each_party_keeps_its_own_ledger(out, simulated):
    server = [e["kind"] for e in read_entries(out / SERVER_DIR / LEDGER_FILE)]
    assert server == ["run_start", *["secagg_instance", "round"] * simulated.rounds, "run_end"]
    assert verify_chain(scan_ledger(out / SERVER_DIR / LEDGER_FILE)).intact
    for i in range(simulated.sites):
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


def test_the_servers_directory_holds_no_secret_of_any_site(out, simulated):
    server = out / SERVER_DIR
    files = [path for path in server.rglob("*") if path.is_file()]
    assert any(path.parent.name == SERVER_VIEW_DIR for path in files), "the server's view is among them"
    for i in range(simulated.sites):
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


def test_no_process_of_the_federation_is_left_behind(out, left_behind):
    assert left_behind(out) == []
