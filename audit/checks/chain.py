"""Check 1: the ledger's hash chain is intact and complete, and every entry is a record of its kind.

Intact: :func:`~audit.ledger.verify_chain` finds no break. Complete: the chain opens with
run_start and closes with run_end, since a ledger cut short keeps a valid chain; after
run_end come only entries that read the finished run (``AFTER_RUN_KINDS``: explanations). Well-formed:
every entry has exactly the fields of its kind's record in ``audit.schema``, and its round
numbers count from 1 and never go back (``ROUND_NUMBER_FIELDS``).

Each party's ledger is checked on its own, as it has its own chain: a simulation's one
ledger, or a deployed server's and its site's. A party's ledger holds only the kinds that
party writes (``PARTY_KINDS``), and a site's names one client, its own: the other checks
read each kind from its writer's ledger, so an entry anywhere else would go unread.
"""

from __future__ import annotations

from ..findings import Finding, Verdict
from ..ledger import LedgerEntry, verify_chain
from ..run_dir import Party, Run
from ..schema import AFTER_RUN_KINDS, ROUND_NUMBER_FIELDS, LedgerKind, PartyRole


def check_chain(run: Run) -> Verdict:
    verdicts = [(party, _check_ledger(party)) for party in run.parties]
    if len(verdicts) == 1:
        return verdicts[0][1]
    findings = [finding for _, verdict in verdicts for finding in verdict.findings]
    return Verdict.from_findings(
        findings, "; ".join(f"{party.role}'s ledger: {verdict.reason}" for party, verdict in verdicts)
    )


def _check_ledger(party: Party) -> Verdict:
    if not party.has_ledger:
        return Verdict.fail([Finding(party.ledger_file, "missing: the run's privacy claims cannot be read")])
    status = verify_chain(party.ledger)
    crash = None
    if status.torn_line is not None:
        verified = f"; the {status.verified} entries before it verify" if status.intact else ""
        crash = Finding(f"{party.ledger_file}:{status.torn_line}", "crash: last entry incomplete" + verified)
    findings = []
    if status.broken is not None:
        findings.append(Finding(f"{party.ledger_file}:{status.broken.line}", status.broken.reason))
    else:
        findings += _completeness(party)
    entries = party.ledger.entries
    findings += [Finding(line.where, problem) for line in entries if (problem := line.problem) is not None]
    findings += _round_numbering(entries)
    findings += _whose_entries(party)
    if findings:
        return Verdict.fail(findings + ([crash] if crash else []))
    after = sum(1 for line in entries if line.kind in AFTER_RUN_KINDS)
    reason = (
        f"{status.verified} entries, seq 0..{status.verified - 1}, every link and hash verifies, "
        f"every entry has its kind's fields, rounds numbered from 1, {LedgerKind.RUN_START} to "
        f"{LedgerKind.RUN_END}" + (f" (then {after} read the finished run)" if after else "") + f"; head {status.head}"
    )
    return Verdict.ok(reason + (f"; {crash}" if crash else ""))


def _round_numbering(entries: tuple[LedgerEntry, ...]) -> list[Finding]:
    """Rounds are numbered from 1, in order (a re-run round repeats its number): a ledger
    counting from 0, or mixing the two numberings, would put every claim one round off."""
    findings, latest = [], 1
    for line in entries:
        for name in ROUND_NUMBER_FIELDS:
            if name not in line.entry:
                continue
            number = line.entry[name]
            if not isinstance(number, int) or isinstance(number, bool) or number < 1:
                findings.append(Finding(line.where, f"{name} is {number!r}: rounds are numbered from 1"))
            elif number < latest:
                findings.append(Finding(line.where, f"{name} is {number}, after round {latest}: rounds never go back"))
            else:
                latest = number
    return findings


def _whose_entries(party: Party) -> list[Finding]:
    """Entries of a kind this party does not write, and a site's entries of another client."""
    findings = [
        Finding(
            line.where, f"a {line.kind} entry in the {party.role}'s ledger, which holds only {', '.join(party.kinds)}"
        )
        for line in party.ledger.entries
        if line.kind is not None and line.kind not in party.kinds and line.problem is None
    ]
    if party.role == PartyRole.SITE and len(party.clients) > 1:
        findings.append(
            Finding(
                party.ledger_file,
                f"entries of clients {sorted(party.clients)}: a site's ledger holds its own client's only",
            )
        )
    return findings


def _completeness(party: Party) -> list[Finding]:
    """An intact chain can still be a cut-short one: it must open and close the run."""
    entries = party.ledger.entries
    if not entries:
        return [Finding(party.ledger_file, "empty: no entry was ever written")]
    first = entries[0]
    # Entries that read the finished run (explanations) may follow run_end; the run itself ends there.
    last = next((line for line in reversed(entries) if line.kind not in AFTER_RUN_KINDS), entries[-1])
    findings = []
    if first.kind != LedgerKind.RUN_START:
        findings.append(Finding(first.where, f"first entry is {first.kind!r}, not {LedgerKind.RUN_START}"))
    if last.kind != LedgerKind.RUN_END:
        findings.append(
            Finding(
                last.where,
                f"last entry is {last.kind!r}, not {LedgerKind.RUN_END}: the run did not finish, "
                "or its ledger was cut short",
            )
        )
    return findings
