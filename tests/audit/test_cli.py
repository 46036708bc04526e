"""`fedskill-secure audit` and `report`: one line per check, and the exit codes."""

import subprocess
import sys

import pytest

from fedskill.cli import main


def test_audit_of_an_honest_run_prints_one_passing_line_per_check(private_run, capsys):
    assert main(["audit", str(private_run)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"audit of {private_run}"
    assert [line.split()[:3] for line in lines[1:]] == [
        ["PASS", "1", "chain"],
        ["PASS", "2", "epsilon"],
        ["PASS", "3", "projection"],
        ["PASS", "4", "masking"],
        ["PASS", "5", "selftest"],
    ]


def test_audit_exits_1_when_a_check_fails(plaintext_run, capsys):
    assert main(["audit", str(plaintext_run)]) == 1
    out = capsys.readouterr().out
    assert "FAIL  4 masking     ledger.jsonl:1: secure aggregation was off" in out
    assert "PASS  2 epsilon     not applicable: non-private run" in out


def test_audit_exits_2_on_a_directory_that_is_not_a_run(tmp_path, capsys):
    assert main(["audit", str(tmp_path)]) == 2
    assert capsys.readouterr().err == f"error: {tmp_path} is not a run directory (no config.yaml or ledger.jsonl)\n"
    assert main(["audit", str(tmp_path / "missing")]) == 2


def test_report_writes_the_requested_format(private_run, tmp_path, capsys):
    out = tmp_path / "report.html"
    assert main(["report", str(private_run), "--format", "html", "--out", str(out)]) == 0
    assert capsys.readouterr().out == f"report written to {out}\n"
    assert out.read_text().startswith("<!DOCTYPE html>")
    assert main(["report", str(tmp_path / "missing")]) == 2


@pytest.mark.slow
def test_the_printed_follow_up_commands_run_as_printed(tmp_path):
    """``audit it:`` and ``report on it:`` lines, pasted into a shell that has no venv on its
    PATH, run and succeed."""
    config = tmp_path / "small.yaml"
    config.write_text(
        "data: {n_trajectories: 120}\nmodel: {prototypes: 4}\n"
        "federation: {clients: 3, rounds: 1, local_epochs: 1, batch_size: 64, clusters: 4}\n"
    )
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    train = subprocess.run(
        [sys.executable, "-m", "fedskill.cli", "train", "--config", str(config), "--no-progress", "--out", "run"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    lines = {line.split(":", 1)[0]: line.split(":", 1)[1].strip() for line in train.stdout.splitlines() if ":" in line}
    for label in ("audit it", "report on it"):
        result = subprocess.run(lines[label], shell=True, cwd=tmp_path, env=env, capture_output=True, text=True)
        assert result.returncode == 0, (label, lines[label], result.stderr)
    assert (tmp_path / "run" / "report.html").is_file()
