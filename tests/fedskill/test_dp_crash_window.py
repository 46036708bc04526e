"""No crash window in the privacy claim: a DP site's steps are in its accountant's file and
its ledger before any upload can be made from them, so a run stopped right after a release
cannot resume with fewer steps than were spent, in either engine (both run the round core)."""

from __future__ import annotations

import pytest

from audit.ledger import read_entries
from audit.schema import ACCOUNTANT_FILE, LEDGER_FILE, LedgerKind
from fedskill.config import config_from_dict
from fedskill.rounds.records import ServerRecords
from fedskill.rounds.site import SiteRefusal
from fedskill.run_dir import prepare_run_dir
from fedskill.train import site_dir, train


class Crash(Exception):
    """The process dies right after the server received round 1's first sum."""


@pytest.fixture
def stopped_after_first_release(tmp_path, monkeypatch, small_dp_raw, one_thread):
    config = config_from_dict(small_dp_raw)
    run = prepare_run_dir(config, tmp_path / "run")
    release = ServerRecords.secure_instance

    def release_then_crash(self, purpose, ids, result):
        release(self, purpose, ids, result)
        raise Crash

    monkeypatch.setattr(ServerRecords, "secure_instance", release_then_crash)
    with pytest.raises(Crash):
        train(config, run, progress=False)
    monkeypatch.setattr(ServerRecords, "secure_instance", release)
    return config, run


def test_every_site_recorded_its_steps_before_the_first_sum_was_released(stopped_after_first_release):
    config, run = stopped_after_first_release
    entries = list(read_entries(run / LEDGER_FILE))
    kinds = [e["kind"] for e in entries]
    first_release = kinds.index(LedgerKind.SECAGG_INSTANCE)
    spent = [e for e in entries[:first_release] if e["kind"] == LedgerKind.DP_ROUND]
    assert sorted(e["client"] for e in spent) == list(range(config.federation.clients))
    assert all(e["round"] == 1 and e["steps"] > 0 for e in spent)


def test_a_resume_without_an_accountant_file_is_refused(stopped_after_first_release):
    config, run = stopped_after_first_release
    (site_dir(run, 1) / ACCOUNTANT_FILE).unlink()
    before = (run / LEDGER_FILE).read_bytes()
    with pytest.raises(SiteRefusal, match="client 1 has spent .* DP-SGD steps .* accountant state .* is missing"):
        train(config, run, progress=False)
    assert (run / LEDGER_FILE).read_bytes() == before


@pytest.mark.slow
def test_a_resumed_run_accounts_the_interrupted_attempt(stopped_after_first_release):
    config, run = stopped_after_first_release
    metrics = train(config, run, progress=False)
    entries = list(read_entries(run / LEDGER_FILE))
    for client in range(config.federation.clients):
        rounds = [e for e in entries if e["kind"] == LedgerKind.DP_ROUND and e["client"] == client]
        # Round 1 twice (the interrupted attempt and its re-run): both spent, both recorded.
        assert [e["round"] for e in rounds][:2] == [1, 1]
        assert rounds[-1]["total_steps"] == sum(e["steps"] for e in rounds)
        assert metrics["privacy"][str(client)]["epsilon"] > 0
