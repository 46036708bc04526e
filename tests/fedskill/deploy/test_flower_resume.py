"""`train --engine flower --resume`: a launcher stopped (SIGTERM) after round 1 leaves no
process behind, and the resumed run, the server from its checkpoint and each site from its
own, ends exactly as the uninterrupted simulation."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from audit.ledger import read_entries
from audit.schema import CHECKPOINTS_DIR, LEDGER_FILE, LedgerKind, checkpoint_name
from fedskill.deploy.launch import SERVER_DIR, SITES_DIR
from fedskill.deploy.training import ROUNDS_LOG, RUNTIME_DIR

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[3]


def _stop_after_round_1(out: Path, config_file: Path) -> subprocess.CompletedProcess:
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
    return subprocess.CompletedProcess(launcher.args, launcher.returncode, stdout, stderr)


def test_a_stopped_run_resumes_where_it_stopped_and_ends_as_the_simulation(tmp_path, simulated, left_behind):
    from fedskill.cli import main

    out = tmp_path / "flower"
    stopped = _stop_after_round_1(out, simulated.config_file)
    assert stopped.returncode == 130, stopped.stderr
    assert f"train --engine flower --resume {out}" in stopped.stderr
    assert left_behind(out) == []
    assert (out / SERVER_DIR / CHECKPOINTS_DIR / checkpoint_name(1)).is_file()
    assert not (out / SERVER_DIR / CHECKPOINTS_DIR / checkpoint_name(2)).exists()

    assert main(["train", "--engine", "flower", "--resume", str(out)]) == 0
    simulated.assert_same_metrics(out)
    simulated.assert_same_checkpoints(out)
    assert left_behind(out) == []
    # One run in each party's ledger: one start, every round, one end.
    server = list(read_entries(out / SERVER_DIR / LEDGER_FILE))
    assert [e["kind"] for e in server].count(LedgerKind.RUN_START) == 1
    assert sorted({e["round"] for e in server if e["kind"] == LedgerKind.ROUND}) == [1, 2]
    for i in range(simulated.sites):
        kinds = [e["kind"] for e in read_entries(out / SITES_DIR / f"site-{i}" / LEDGER_FILE)]
        assert kinds == [LedgerKind.RUN_START, LedgerKind.PROJECTION, LedgerKind.RUN_END]
