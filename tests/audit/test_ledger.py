"""Check 1: the hash chain catches every edit of the ledger, and survives a crash."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from audit.checks import check_chain
from audit.ledger import PrivacyLedger, entry_hash, read_entries, scan_ledger, verify_chain
from audit.run_dir import open_run
from audit.schema import LEDGER_FILE

REPO = Path(__file__).resolve().parents[2]
CHILD_ENV = {**os.environ, "PYTHONPATH": str(REPO)}  # child processes import this checkout


def _chain(run: Path):
    return check_chain(open_run(run))


def test_an_untouched_ledger_verifies_and_names_its_head(private_run):
    verdict = _chain(private_run)
    status = verify_chain(scan_ledger(private_run / LEDGER_FILE))
    assert verdict.passed, verdict.reason
    assert status.intact and status.verified == len(list(read_entries(private_run / LEDGER_FILE)))
    assert status.head in verdict.reason  # to compare with a copy kept elsewhere


def test_changing_a_field_fails_on_that_line(private_run, files):
    lines = files.ledger_lines(private_run)
    entry = json.loads(lines[4])
    entry["epsilon"] = entry["epsilon"] / 2  # a smaller epsilon, the hash left as it was
    lines[4] = json.dumps(entry).encode() + b"\n"
    files.write_ledger_lines(private_run, lines)
    verdict = _chain(private_run)
    assert not verdict.passed
    assert verdict.reason.startswith("ledger.jsonl:5: content does not match its hash")


def test_deleting_a_line_fails_where_it_was(private_run, files):
    lines = files.ledger_lines(private_run)
    del lines[4]
    files.write_ledger_lines(private_run, lines)
    verdict = _chain(private_run)
    assert not verdict.passed
    assert verdict.reason.startswith("ledger.jsonl:5: seq is 5, expected 4")


def test_reordering_two_lines_fails_on_the_first_of_them(private_run, files):
    lines = files.ledger_lines(private_run)
    lines[4], lines[5] = lines[5], lines[4]
    files.write_ledger_lines(private_run, lines)
    verdict = _chain(private_run)
    assert not verdict.passed
    assert verdict.reason.startswith("ledger.jsonl:5: seq is 5, expected 4")


def test_appending_a_replayed_line_fails_on_it(private_run, files):
    lines = files.ledger_lines(private_run)
    files.write_ledger_lines(private_run, lines + [lines[2]])
    verdict = _chain(private_run)
    assert not verdict.passed
    assert verdict.reason.startswith(f"ledger.jsonl:{len(lines) + 1}: seq is 2, expected {len(lines)}")


def test_appending_a_forged_line_fails_on_it(private_run, files):
    lines = files.ledger_lines(private_run)
    last = json.loads(lines[-1])
    # Right seq and link, but the forger did not (or could not) produce the right hash.
    forged = {
        "seq": last["seq"] + 1,
        "kind": "run_end",
        "time": 0.0,
        "rounds_done": 99,
        "prev": last["hash"],
        "hash": "f" * 64,
    }
    files.write_ledger_lines(private_run, lines + [json.dumps(forged).encode() + b"\n"])
    verdict = _chain(private_run)
    assert not verdict.passed
    assert verdict.reason.startswith(f"ledger.jsonl:{len(lines) + 1}: content does not match its hash")


def test_a_line_linked_to_the_wrong_predecessor_fails(private_run, files):
    lines = files.ledger_lines(private_run)
    entry = json.loads(lines[-1])
    entry["prev"] = json.loads(lines[0])["hash"]  # spliced onto an earlier entry
    entry["hash"] = entry_hash(entry)
    lines[-1] = json.dumps(entry).encode() + b"\n"
    files.write_ledger_lines(private_run, lines)
    verdict = _chain(private_run)
    assert not verdict.passed
    assert verdict.reason.startswith(f"ledger.jsonl:{len(lines)}: prev does not match")


def test_a_ledger_cut_short_is_incomplete(private_run, files):
    lines = files.ledger_lines(private_run)
    files.write_ledger_lines(private_run, lines[:-1])  # run_end removed: every hash still verifies
    verdict = _chain(private_run)
    assert not verdict.passed
    assert f"ledger.jsonl:{len(lines) - 1}: last entry is 'projection', not run_end" in verdict.reason


def test_a_missing_ledger_fails(private_run):
    (private_run / LEDGER_FILE).unlink()
    verdict = _chain(private_run)
    assert not verdict.passed and verdict.reason.startswith("ledger.jsonl: missing")


def test_a_torn_last_line_is_reported_as_a_crash_and_the_rest_verifies(private_run, files):
    lines = files.ledger_lines(private_run)
    files.write_ledger_lines(private_run, lines[:10] + [lines[10][:37]])  # the 11th write cut off
    status = verify_chain(scan_ledger(private_run / LEDGER_FILE))
    verdict = _chain(private_run)
    assert status.intact and status.verified == 10 and status.torn_line == 11
    assert not verdict.passed  # the run did not finish ...
    assert "ledger.jsonl:11: crash: last entry incomplete; the 10 entries before it verify" in map(
        str, verdict.findings
    )


CHILD = """
import sys
from audit.ledger import PrivacyLedger
ledger = PrivacyLedger(sys.argv[1])
ledger.append("run_start", config={}, secagg=True, privacy={}, software_version=None, git_commit=None)
i = 1
while True:  # large entries make a kill in the middle of a write likely
    ledger.append("round", round=i, included=[], skipped=True, reason="x" * 200_000)
    i += 1
"""


def _child(command: list[str], **kwargs) -> subprocess.Popen:
    return subprocess.Popen(command, cwd=REPO, env=CHILD_ENV, **kwargs)


def _sigkill_once_written(child: subprocess.Popen, ledger: Path, lines: int, timeout: float) -> None:
    """SIGKILL ``child`` as soon as ``ledger`` holds ``lines`` lines (or after ``timeout``)."""
    try:
        deadline = time.monotonic() + timeout
        while (not ledger.exists() or ledger.read_bytes().count(b"\n") < lines) and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL


@pytest.mark.slow
def test_a_process_killed_mid_run_leaves_a_chain_that_verifies_up_to_its_last_entry(tmp_path):
    path = tmp_path / LEDGER_FILE
    # The child imports torch before its first write: tens of seconds on a busy machine.
    _sigkill_once_written(_child([sys.executable, "-c", CHILD, str(path)]), path, lines=20, timeout=300)
    scan = scan_ledger(path)
    status = verify_chain(scan)
    assert status.intact, status.broken
    assert status.verified == len(scan.lines) >= 20
    # Resuming drops a torn tail and continues the same chain.
    PrivacyLedger(path).append("run_end", rounds_done=status.verified)
    resumed = verify_chain(scan_ledger(path))
    assert resumed.intact and resumed.torn_line is None and resumed.verified == status.verified + 1


@pytest.mark.slow
def test_a_training_run_killed_with_sigkill_leaves_a_verifiable_ledger_and_resumes(tmp_path, run_cli):
    """The real trainer, not a stand-in: kill it mid-run, verify, resume (in this process),
    audit the chain."""
    from audit import run_checks

    config = tmp_path / "small.yaml"
    config.write_text(
        "data: {n_trajectories: 120}\nmodel: {prototypes: 4}\n"
        # ~0.5 s a round: the kill comes long before the end
        "federation: {clients: 3, rounds: 20, local_epochs: 1, batch_size: 64, clusters: 4}\n"
    )
    run = tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "fedskill.cli",
        "train",
        "--config",
        str(config),
        "--out",
        str(run),
        "--no-progress",
    ]
    ledger = run / LEDGER_FILE
    child = _child(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _sigkill_once_written(child, ledger, lines=6, timeout=600)
    status = verify_chain(scan_ledger(ledger))
    assert status.intact and status.verified >= 6
    resume = run_cli("train", "--resume", run, "--no-progress")
    assert resume.returncode == 0, resume.stderr
    chain = next(r for r in run_checks(open_run(run)) if r.name == "chain")
    assert chain.passed, chain
