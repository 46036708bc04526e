"""DP through the real training entry point: the accountant continues across a resume,
the ledger adds up, and the independent audit agrees."""

import json

import pytest

from audit import open_run, run_checks, write_report
from audit.ledger import read_entries
from fedskill.cli import main
from fedskill.config.dp_plan import run_delta
from fedskill.run_dir import prepare_run_dir


def _dp_rounds(run):
    return [e for e in read_entries(run / "ledger.jsonl") if e["kind"] == "dp_round"]


@pytest.mark.slow
def test_dp_epsilon_continues_across_a_resume_and_the_audit_passes(
    tmp_path, small_dp_run, train_interrupted_after_first_round
):
    config, _, straight = small_dp_run
    resumed_dir = prepare_run_dir(config, tmp_path / "b")
    train_interrupted_after_first_round(config, resumed_dir)
    after_first = {e["client"]: e["total_steps"] for e in _dp_rounds(resumed_dir)}
    assert main(["train", "--resume", str(resumed_dir), "--no-progress"]) == 0
    resumed = json.loads((resumed_dir / "metrics.json").read_text())

    # The accountant continued: the same total spend as the uninterrupted run, not a restart.
    for client, spent in straight["privacy"].items():
        assert resumed["privacy"][client]["epsilon"] == pytest.approx(spent["epsilon"], rel=1e-9)
        assert 0.95 * 4.0 <= spent["epsilon"] <= 4.0
    entries = _dp_rounds(resumed_dir)
    for client, first in after_first.items():
        totals = [e["total_steps"] for e in entries if e["client"] == client]
        assert totals[0] == first and totals == sorted(totals) and totals[-1] > first
    results = run_checks(open_run(resumed_dir))
    assert all(r.passed for r in results), [r for r in results if not r.passed]


@pytest.mark.slow
def test_a_dp_runs_ledger_and_report_number_rounds_from_one_and_state_delta(small_dp_run, tmp_path):
    config, run, _ = small_dp_run
    rounds = list(range(1, config.federation.rounds + 1))
    for client in range(config.federation.clients):
        assert [e["round"] for e in _dp_rounds(run) if e["client"] == client] == rounds
    report = json.loads(write_report(open_run(run), "json", None))
    assert report["delta"] == run_delta(config) is not None
    assert report["rounds_run"] == len(rounds)
    for client in report["clients"]:
        assert client["rounds"] == rounds and [p["round"] for p in client["history"]] == rounds
    html = write_report(open_run(run), "html", tmp_path / "report.html")
    assert f"<td>all {len(rounds)}</td>" in html
