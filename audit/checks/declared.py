"""What checks 2 and 5 need to say "not applicable": a run that declares itself non-private.

The declaration is the site's: its run_start's ``privacy`` block, under which it trained
(in a simulation, the run's one run_start)."""

from __future__ import annotations

from ..findings import Finding
from ..ledger import LedgerEntry
from ..run_dir import Party
from ..schema import LedgerKind


def declared_privacy(site: Party) -> LedgerEntry | Finding:
    """The run_start entry if it declares whether the run was private, else the finding that
    says it does not: a missing declaration must not read as a non-private run."""
    start = site.run_start
    if start is None:
        return Finding(site.ledger_file, f"no {LedgerKind.RUN_START} entry: cannot tell whether the run was private")
    if not isinstance(start.entry.get("privacy"), dict):
        return Finding(
            start.where, f"{LedgerKind.RUN_START} has no privacy block: cannot tell whether the run was private"
        )
    return start


def not_private(start: LedgerEntry) -> str:
    return f"not applicable: non-private run ({start.where}: privacy.unit is null)"
