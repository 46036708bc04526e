"""`fedskill-secure train --engine flower`: the server and three sites as separate processes on
Flower's deployment runtime train the same model as the simulation, the server's directory
holds none of a site's secrets, and no process is left behind.

One flower run serves every test, and it is a stopped and resumed one: the launcher is
stopped (SIGTERM) once round 1 is logged, which must end every process of the federation,
and `train --engine flower --resume` continues the server from its checkpoint and each site
from its own. That it then ends exactly as the uninterrupted simulation shows both the
engine and its resume (training the run a second time, uninterrupted, would double the
cost of these tests and show nothing more: round 1 is an uninterrupted flower round)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from audit.ledger import read_entries, scan_ledger, verify_chain
from audit.matching import Needles
from audit.schema import (
    ACCOUNTANT_FILE,
    CHECKPOINTS_DIR,
    LEDGER_FILE,
    METRICS_FILE,
    PROJECTION_FILE,
    SECAGG_PARTICIPATION_FILE,
    SERVER_VIEW_DIR,
    TRAINING_CURVES_FILE,
    LedgerKind,
    checkpoint_name,
)
from fedskill.deploy.launch import SERVER_DIR, SITES_DIR
from fedskill.deploy.secrets_scan import find_site_secrets, site_secrets
from fedskill.deploy.secrets_scan import main as secrets_scan_main
from fedskill.deploy.training import ROUNDS_LOG, RUNTIME_DIR

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[3]


@dataclass(frozen=True)
class Stopped:
    """The launcher stopped after round 1, and what its OUT directory held then."""

    process: subprocess.CompletedProcess
    left_behind: list[int]  # processes of the federation alive after the launcher ended
    checkpoints: list[str]  # the server's checkpoint files


def _stop_after_round_1(out: Path, config_file: Path, left_behind: Callable[[Path], list[int]]) -> Stopped:
    """Run the launcher as its own process and send it SIGTERM once round 1 is logged."""
    launcher = subprocess.Popen(
        [sys.executable, "-m", "fedskill.cli", "train", "--engine", "flower", "--config", config_file, "--out", out],
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    log = out / SERVER_DIR / RUNTIME_DIR / ROUNDS_LOG
    deadline = time.monotonic() + 600
    while not (log.exists() and log.read_text().count("\n") >= 1) and launcher.poll() is None:
        assert time.monotonic() < deadline, "round 1 did not end within 600 s"
        time.sleep(0.5)
    launcher.send_signal(signal.SIGTERM)
    stdout, stderr = launcher.communicate(timeout=180)
    checkpoints = sorted(p.name for p in (out / SERVER_DIR / CHECKPOINTS_DIR).iterdir())
    return Stopped(
        subprocess.CompletedProcess(launcher.args, launcher.returncode, stdout, stderr), left_behind(out), checkpoints
    )


@pytest.fixture(scope="module")
def stopped_and_resumed(tmp_path_factory, simulated, left_behind) -> tuple[Path, Stopped]:
    """TINY trained by `train --engine flower`, stopped after round 1 and resumed: its OUT
    directory, and what the stop left."""
    from fedskill.cli import main

    out = tmp_path_factory.mktemp("engines") / "flower"
    stopped = _stop_after_round_1(out, simulated.config_file, left_behind)
    assert stopped.process.returncode == 130, stopped.process.stderr
    assert main(["train", "--engine", "flower", "--resume", str(out)]) == 0
    return out, stopped


@pytest.fixture(scope="module")
def out(stopped_and_resumed) -> Path:
    return stopped_and_resumed[0]


def test_a_stopped_launcher_ends_every_process_and_prints_the_resume_command(stopped_and_resumed):
    out, stopped = stopped_and_resumed
    assert f"train --engine flower --resume {out}" in stopped.process.stderr
    assert stopped.left_behind == []
    assert stopped.checkpoints == [checkpoint_name(1)]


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


def test_the_servers_directory_holds_no_secret_of_any_site(out, simulated):
    server = out / SERVER_DIR
    files = [path for path in server.rglob("*") if path.is_file()]
    assert any(path.parent.name == SERVER_VIEW_DIR for path in files), "the server's view is among them"
    for i in range(simulated.sites):
        site = out / SITES_DIR / f"site-{i}"
        assert find_site_secrets(server, site) == []
        needles = Needles(site_secrets(site).vectors)
        for path in server.glob(f"{SERVER_VIEW_DIR}/*.json"):
            decoded = np.array(json.loads(path.read_text())["decoded_sum"])
            assert needles.find_runs(decoded) == {}, f"site {i}'s prototypes in the sum of {path}"


def test_the_scan_finds_each_kind_of_site_secret_planted_in_a_server_file(out, tmp_path):
    site = out / SITES_DIR / "site-1"
    secrets = site_secrets(site)
    assert secrets.vectors, "a model with prototypes: its projection is among the secrets"
    for name, secret in secrets.texts.items():
        server = tmp_path / name.replace(" ", "-")
        server.mkdir()
        (server / "notes.bin").write_bytes(b"before" + secret + b"after")
        assert find_site_secrets(server, site) == [f"{name} in {server / 'notes.bin'}"]
    planted = tmp_path / "projected"
    planted.mkdir()
    (planted / "checkpoint.bin").write_bytes(b"x" + secrets.vectors[1].tobytes())
    assert find_site_secrets(planted, site) == [f"projected prototypes in {planted / 'checkpoint.bin'}"]


def test_the_scan_command_reports_every_site_clean(out, capsys):
    assert secrets_scan_main([str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["server_files"] > 0 and report["found"] == {f"site-{i}": [] for i in range(3)}


def test_no_process_of_the_federation_is_left_behind(out, left_behind):
    assert left_behind(out) == []


def test_each_site_audits_what_the_server_published_with_its_own_directory(out, simulated, run_cli):
    # The command `train --engine flower` prints for each site at the end of the run.
    for i in range(simulated.sites):
        result = run_cli("audit", out / SERVER_DIR, "--site", out / SITES_DIR / f"site-{i}")
        assert result.returncode == 0, result.stdout
        assert result.stdout.count("PASS") == 5
