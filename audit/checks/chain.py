"""Check 1: the ledger's hash chain is intact and complete, and every entry is a record of its kind.

Intact: :func:`~audit.ledger.verify_chain` finds no break. Complete: the chain opens with
run_start and closes with run_end, since a ledger cut short keeps a valid chain; after
run_end come only entries that read the finished run (``AFTER_RUN_KINDS``: explanations). Well-formed:
every entry has exactly the fields of its kind's record in ``audit.schema``, and its round
numbers count from 1 and never go back (``ROUND_NUMBER_FIELDS``).
"""

from __future__ import annotations

from ..findings import Finding, Verdict
from ..ledger import LedgerEntry, verify_chain
from ..run_dir import Run
from ..schema import AFTER_RUN_KINDS, LEDGER_FILE, ROUND_NUMBER_FIELDS, LedgerKind


def check_chain(run: Run) -> Verdict:
    if not run.has_ledger:
        return Verdict.fail([Finding(LEDGER_FILE, "missing: the run's privacy claims cannot be read")])
    status = verify_chain(run.ledger)
    crash = None
    if status.torn_line is not None:
        verified = f"; the {status.verified} entries before it verify" if status.intact else ""
        crash = Finding(f"{LEDGER_FILE}:{status.torn_line}", "crash: last entry incomplete" + verified)
    findings = []
    if status.broken is not None:
        findings.append(Finding(f"{LEDGER_FILE}:{status.broken.line}", status.broken.reason))
    else:
        findings += _completeness(run.ledger.entries)
    findings += [Finding(line.where, problem) for line in run.ledger.entries if (problem := line.problem) is not None]
    findings += _round_numbering(run.ledger.entries)
    if findings:
        return Verdict.fail(findings + ([crash] if crash else []))
    after = sum(1 for line in run.ledger.entries if line.kind in AFTER_RUN_KINDS)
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


def _completeness(entries: tuple[LedgerEntry, ...]) -> list[Finding]:
    """An intact chain can still be a cut-short one: it must open and close the run."""
    if not entries:
        return [Finding(LEDGER_FILE, "empty: no entry was ever written")]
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
