"""`fedskill-secure audit` and `report`: one line per check, and the exit codes."""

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
