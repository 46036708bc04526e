"""Audit: the privacy ledger, the server's view, the checks and the reports.

Everything here reads what a run wrote into its directory; nothing imports ``fedskill``.
See ``docs/audit.md``.

- ``audit.schema``: the run directory's contract, shared with the trainer: its file names,
  the ledger kinds (``LedgerKind``) and one record per kind.
- :class:`PrivacyLedger` (``audit.ledger``): the hash-chained ledger a run appends to.
- :func:`open_run` (``audit.run_dir``): read a simulation's run directory, or a deployed
  server's with a site's (:class:`NotARunDir` if it is not one); a :class:`Run` is the
  server's :class:`Party` and the site's.
- :func:`run_checks` (``audit.checks``): the five checks, as typed results.
- :func:`write_report` (``audit.report``): the privacy-budget report (md, html, json).
"""

from .checks import CheckResult, format_line, run_checks
from .findings import Finding, Verdict
from .ledger import PrivacyLedger
from .report import build_report, write_report
from .run_dir import NotARunDir, Party, Run, open_run

__all__ = [
    "CheckResult",
    "Finding",
    "NotARunDir",
    "Party",
    "PrivacyLedger",
    "Run",
    "Verdict",
    "build_report",
    "format_line",
    "open_run",
    "run_checks",
    "write_report",
]
