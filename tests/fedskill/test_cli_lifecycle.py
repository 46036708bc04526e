"""`fedskill-secure train` across a run's life, as a user meets it: a finished run, Ctrl-C,
damaged checkpoints, the budget guard, and --out naming something that already exists.

Every refusal is one ``error: ...`` line on stderr with exit code 2 and leaves every file
of the run directory byte-identical. Each behaviour has one test that starts the real
executable in a subprocess (``_cli``), as a user would; the other cases call the CLI's
``main`` in this process (``run_cli``), and the run directories are prepared in-process.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from audit import format_line, open_run, run_checks
from audit.ledger import read_entries, scan_ledger, verify_chain
from fedskill.config import config_from_dict
from fedskill.explain import plot_prototype_segments
from fedskill.run_dir import prepare_run_dir
from fedskill.train import train

pytestmark = pytest.mark.slow  # each subprocess imports torch and opacus: ~10-20 s on a busy machine

ROOT = Path(__file__).resolve().parents[2]


def _tiny(rounds: int) -> dict:
    """The smallest federation that trains: 3 clients, 120 trajectories, ~0.5 s a round."""
    return {
        "data": {"n_trajectories": 120},
        "model": {"prototypes": 4},
        "federation": {"clients": 3, "rounds": rounds, "local_epochs": 1, "batch_size": 64, "clusters": 4},
    }


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def _cli(*args: object, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fedskill.cli", *map(str, args)],
        env=_env(),
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=900,
    )


def _yaml(path: Path, raw: dict) -> Path:
    path.write_text(yaml.safe_dump(raw))
    return path


def _hashes(top: Path) -> dict[str, str]:
    """SHA-256 of ``top`` if it is a file, else of every file under it by relative path (so
    that a new file shows too)."""
    files = [top] if top.is_file() else sorted(path for path in top.rglob("*") if path.is_file())
    return {str(path.relative_to(top)): hashlib.sha256(path.read_bytes()).hexdigest() for path in files}


class _Stop(Exception):
    """Raised from ``on_round`` to stop a run the way a crash would."""


def _train_until(raw: dict, run: Path, rounds_done: int) -> Path:
    """Train ``raw`` into ``run`` in-process and stop right after checkpoint ``rounds_done``."""
    config = config_from_dict(raw)
    prepare_run_dir(config, run)

    def stop(report) -> None:
        if report.round + 1 == rounds_done:
            raise _Stop

    with pytest.raises(_Stop):
        train(config, run, progress=False, on_round=stop)
    return run


def _assert_audit_passes(run: Path) -> None:
    failed = [format_line(result) for result in run_checks(open_run(run)) if not result.passed]
    assert failed == []


def _dp_totals(run: Path) -> dict[int, int]:
    """Each client's DP-SGD steps as the ledger's newest dp_round entry totals them."""
    return {e["client"]: e["total_steps"] for e in read_entries(run / "ledger.jsonl") if e["kind"] == "dp_round"}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A finished 2-round run. Read it only (compare hashes)."""
    config = config_from_dict(_tiny(2))
    run = prepare_run_dir(config, tmp_path_factory.mktemp("finished") / "run")
    train(config, run, progress=False)
    return run


# -- item 2: --resume of a finished run ----------------------------------------------------


def test_resume_of_a_finished_run_refuses_and_changes_nothing(finished_run):
    before = _hashes(finished_run)
    result = _cli("train", "--resume", finished_run, "--no-progress")
    assert (result.returncode, result.stdout, result.stderr) == (
        2,
        "",
        "error: run already finished at round 2; nothing to do\n",
    )
    assert _hashes(finished_run) == before


def test_resume_onto_a_ledger_with_an_unreadable_line_refuses_and_changes_nothing(tmp_path, run_cli):
    run = prepare_run_dir(config_from_dict(_tiny(2)), tmp_path / "run")
    (run / "ledger.jsonl").write_text("{not json\n")
    before = _hashes(run)
    result = run_cli("train", "--resume", run, "--no-progress")
    assert (result.returncode, result.stderr) == (
        2,
        f"error: the run's ledger is damaged ({run / 'ledger.jsonl'}:1: not valid JSON); refusing to touch {run}\n",
    )
    assert _hashes(run) == before


# -- item 4: Ctrl-C -----------------------------------------------------------------------


def test_ctrl_c_names_the_last_complete_round_and_a_resume_command_that_works(tmp_path):
    # 12 rounds of ~0.5 s (minutes on a busy machine): the signal, sent once the first
    # checkpoint appears, arrives long before the last round; the resume trains the rest.
    config = _yaml(tmp_path / "tiny.yaml", _tiny(12))
    run = tmp_path / "a run"  # a space: the printed command must quote it
    checkpoints = run / "checkpoints"
    child = subprocess.Popen(
        [sys.executable, "-m", "fedskill.cli", "train", "--config", config, "--out", run, "--no-progress"],
        env=_env(),
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # As at a terminal: a test run started in the background of a shell (nohup, CI
        # runners) ignores SIGINT, and a child would inherit that and never see the Ctrl-C.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 600
    while not list(checkpoints.glob("*.pt")):
        assert child.poll() is None and time.monotonic() < deadline, "train ended before its first checkpoint"
        time.sleep(0.02)
    child.send_signal(signal.SIGINT)
    _, stderr = child.communicate(timeout=120)

    done = len(list(checkpoints.glob("*.pt")))
    assert child.returncode == 130
    assert len(stderr.splitlines()) == 1, stderr
    match = re.fullmatch(
        rf"interrupted after round {done} of 12 \(the last complete one\); resume with: (.+)\n", stderr
    )
    assert match, stderr
    status = verify_chain(scan_ledger(run / "ledger.jsonl"))
    assert status.intact and status.torn_line is None and status.verified > 0

    resumed = subprocess.run(match[1], shell=True, env=_env(), cwd=tmp_path, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming {run} after round {done} of 12" in resumed.stdout.splitlines()
    _assert_audit_passes(run)


def test_an_interrupted_projection_resumes_without_projecting_a_client_twice(tmp_path, monkeypatch, run_cli):
    """Ctrl-C after the last round, between two clients' projections: the resume projects the
    rest, and the audit finds one projection per client."""
    config = config_from_dict(_tiny(1))
    run = prepare_run_dir(config, tmp_path / "run")
    plotted = []

    def plot_then_interrupt(*args, **kwargs) -> None:
        plotted.append(args)
        if len(plotted) == 2:
            raise KeyboardInterrupt
        plot_prototype_segments(*args, **kwargs)

    monkeypatch.setattr("fedskill.rounds.site.plot_prototype_segments", plot_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        train(config, run, progress=False)
    monkeypatch.undo()

    result = run_cli("train", "--resume", run, "--no-progress")
    assert result.returncode == 0, result.stderr
    projected = [e["client"] for e in read_entries(run / "ledger.jsonl") if e["kind"] == "projection"]
    assert sorted(projected) == [0, 1, 2]
    assert all((run / "clients" / str(c) / "prototypes.png").is_file() for c in range(3))
    _assert_audit_passes(run)


# -- item 5: damaged checkpoints and the budget guard ---------------------------------------


def test_a_damaged_checkpoint_is_set_aside_and_its_round_redone_from_the_one_before(tmp_path):
    """Non-DP, secure aggregation: the redone round is the same computation, so the run ends
    as an uninterrupted one does, and every client's participation log still holds exactly the
    survivor sets it recorded before (the redone round was unmasked for those only)."""
    config = config_from_dict(_tiny(3))
    straight = train(config, prepare_run_dir(config, tmp_path / "straight"), progress=False)
    run = _train_until(_tiny(3), tmp_path / "run", rounds_done=2)
    logs = [run / "clients" / str(c) / "secagg_participation.json" for c in range(3)]
    unmasked_before = [json.loads(log.read_text())["purposes"] for log in logs]
    damaged = run / "checkpoints" / "round_0002.pt"
    truncated = damaged.read_bytes()[: damaged.stat().st_size // 2]
    damaged.write_bytes(truncated)

    result = _cli("train", "--resume", run, "--no-progress")
    assert result.returncode == 0, result.stderr
    assert re.fullmatch(
        rf"warning: {re.escape(str(damaged))} is damaged \(unreadable: RuntimeError: [^\n]+\); "
        r"moved it aside to round_0002\.pt\.damaged\n",
        result.stderr,
    ), result.stderr
    assert f"resuming {run} after round 1 of 3" in result.stdout.splitlines()
    assert (run / "checkpoints" / "round_0002.pt.damaged").read_bytes() == truncated
    assert json.loads((run / "metrics.json").read_text()) == straight
    for before, log in zip(unmasked_before, logs):
        after = json.loads(log.read_text())["purposes"]
        assert {purpose: after[purpose] for purpose in before} == before
    _assert_audit_passes(run)


def test_a_dp_fall_back_charges_the_lost_round_again_and_the_budget_guard_says_so(tmp_path, small_dp_raw, run_cli):
    """The accountant never goes backwards: the round redone from the older checkpoint is
    charged on top of everything spent, so the last round no longer fits the budget; the
    guard's refusal is one line per client even under --no-progress."""
    run = _train_until(small_dp_raw, tmp_path / "run", rounds_done=2)
    spent = _dp_totals(run)
    per_round = spent[0] // 2
    (run / "checkpoints" / "round_0002.pt").write_bytes(os.urandom(4096))

    result = run_cli("train", "--resume", run, "--no-progress")
    assert result.returncode == 0, result.stderr
    damaged = re.escape(str(run / "checkpoints" / "round_0002.pt"))
    warning = rf"warning: {damaged} is damaged \(unreadable: [^\n]+\); moved it aside to round_0002\.pt\.damaged\n"
    assert re.fullmatch(warning, result.stderr), result.stderr
    lines = result.stdout.splitlines()
    assert f"resuming {run} after round 1 of 3" in lines
    for client in range(3):
        refusal = f"round 3/3: client {client} does not train (budget guard: "
        assert len([line for line in lines if line.startswith(refusal)]) == 1, lines
    assert _dp_totals(run) == {client: steps + per_round for client, steps in spent.items()}
    _assert_audit_passes(run)


def test_a_resume_with_no_intact_checkpoint_after_recorded_rounds_refuses_and_changes_nothing(tmp_path, run_cli):
    """The only checkpoint loads but its tensors do not fit the federation (one weight short)."""
    run = _train_until(_tiny(3), tmp_path / "run", rounds_done=1)
    checkpoint = run / "checkpoints" / "round_0001.pt"
    state = torch.load(checkpoint, weights_only=True)
    torch.save({**state, "shared": state["shared"][:-1]}, checkpoint)
    before = _hashes(run)

    result = run_cli("train", "--resume", run, "--no-progress")
    n = len(state["shared"])
    assert (result.returncode, result.stderr) == (
        2,
        f"error: {run / 'checkpoints'} has no intact checkpoint (round_0001.pt: its shared is torch.float64 of "
        f"shape ({n - 1},); this run needs torch.float64 of shape ({n},)) but the ledger records completed rounds; "
        "refusing to start the run again from round 1\n",
    )
    assert _hashes(run) == before


# -- item 6c: --out naming something that exists ------------------------------------------------


def test_out_naming_an_unfinished_run_suggests_the_resume_command_that_works(tmp_path):
    config = _yaml(tmp_path / "tiny.yaml", _tiny(1))
    run = prepare_run_dir(config_from_dict(_tiny(1)), tmp_path / "my run")
    before = _hashes(run)

    result = _cli("train", "--config", config, "--out", run, "--no-progress", cwd=tmp_path)
    assert result.returncode == 2
    match = re.fullmatch(
        rf"error: {re.escape(str(run))} already exists and is an unfinished run directory; "
        r"resume it with: (.+), or choose a new --out\n",
        result.stderr,
    )
    assert match, result.stderr
    assert _hashes(run) == before

    resumed = subprocess.run(match[1], shell=True, env=_env(), cwd=tmp_path, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    _assert_audit_passes(run)


@pytest.mark.parametrize("existing", ["finished run", "not a run and not empty", "a file"])
def test_out_naming_something_else_that_exists_refuses_and_changes_nothing(existing, finished_run, tmp_path, run_cli):
    if existing == "finished run":
        out, message = finished_run, f"{finished_run} already exists and holds a run that finished at round 2"
    elif existing == "not a run and not empty":
        out = tmp_path / "notes"
        out.mkdir()
        (out / "todo.txt").write_text("not a run\n")
        message = f"{out} already exists, is not empty and is not a run directory (no config.yaml)"
    else:
        out = tmp_path / "run.txt"
        out.write_text("a file\n")
        message = f"{out} already exists and is not a directory"
    before = _hashes(out)

    result = run_cli("train", "--out", out, "--rounds", "1", "--no-progress")
    assert (result.returncode, result.stdout) == (2, "")
    assert result.stderr.startswith(f"error: {message}; choose a new") and result.stderr.count("\n") == 1
    assert _hashes(out) == before


def test_out_naming_an_empty_directory_trains_into_it(tmp_path, run_cli):
    out = tmp_path / "empty"
    out.mkdir()
    result = run_cli("train", "--config", _yaml(tmp_path / "tiny.yaml", _tiny(1)), "--out", out, "--no-progress")
    assert result.returncode == 0, result.stderr
    assert (out / "config.yaml").is_file()
    _assert_audit_passes(out)


def test_a_resume_with_a_damaged_participation_log_refuses_and_changes_nothing(tmp_path, run_cli):
    """The log is what stops a re-run round being unmasked for a second survivor set: a
    resume without it could leak an upload, so it is refused, not started afresh."""
    run = _train_until(_tiny(3), tmp_path / "run", rounds_done=1)
    log = run / "clients" / "1" / "secagg_participation.json"
    log.write_text(log.read_text()[:-7])  # a torn write
    before = _hashes(run)

    result = run_cli("train", "--resume", run, "--no-progress")
    assert result.returncode == 2
    assert result.stderr.startswith(f"error: {log}: unreadable participation log (")
    assert result.stderr.endswith("; refusing to go on without it: restore the file from a backup\n")
    assert result.stderr.count("\n") == 1
    assert _hashes(run) == before
