"""The five audit checks, re-run from the run directory alone.

Each check is one function from a :class:`~audit.run_dir.Run` to a
:class:`~audit.findings.Verdict`, in a module of its own; :data:`CHECKS` lists them in
order and :func:`run_checks` runs them. A failed verdict lists every
:class:`~audit.findings.Finding` behind it, each naming a file and a line or item. Checks
never trust what they verify: the chain is recomputed, epsilon is recomputed with another
library, and the server's view is parsed from the raw message bytes.

1. chain (``chain.py``): the ledger's hash chain is intact and complete, every entry
   has its kind's fields (``audit.schema``), and rounds are numbered from 1, in order.
2. epsilon (``epsilon.py``): each client's epsilon, recomputed with dp_accounting, is
   within the target and matches what the ledger reports.
3. projection (``projection.py``): projection ran once per client after the last round,
   and none of its outputs appears in the server's view.
4. masking (``masking.py``): the server never held an unmasked individual upload.
5. selftest (``selftest.py``): the DP-mode decomposability self-test passed at start-up.

Each check reads each kind of entry from the party that writes it (``audit.run_dir``), so
the same check audits a simulation's run directory and a deployed site's pair of
directories. Checks 2, 3 and 5 read only what a site wrote: on a server's directory
audited alone they are not applicable (``Check.site_part``), which is not a failure.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from ..findings import AuditDataError, Verdict
from ..run_dir import Run
from ..schema import LedgerKind
from .chain import check_chain
from .epsilon import check_epsilon
from .masking import check_masking
from .projection import check_projection
from .selftest import check_selftest

CheckFunction = Callable[[Run], Verdict]


@dataclass(frozen=True)
class Check:
    number: int
    name: str
    title: str
    function: CheckFunction
    # What the check reads from a site's directory, said when there is none (a server's
    # directory audited alone); None: it runs on the server's alone.
    site_part: str | None = None


@dataclass(frozen=True)
class CheckResult:
    number: int
    name: str
    title: str
    verdict: Verdict

    @property
    def passed(self) -> bool:
        return self.verdict.passed


CHECKS: tuple[Check, ...] = (
    Check(
        1,
        "chain",
        "the ledger's hash chain is intact and complete, every entry has its kind's fields, "
        "and rounds are numbered from 1, in order",
        check_chain,
    ),
    Check(
        2,
        "epsilon",
        "each client's epsilon, recomputed with dp_accounting (PLD), is within target and matches the ledger",
        check_epsilon,
        f"each site's epsilon is recomputed from the {LedgerKind.DP_ROUND} entries of its own ledger",
    ),
    Check(
        3,
        "projection",
        "projection ran once per client after the last round, and none of its outputs reached the server",
        check_projection,
        "the vectors searched for are a site's projection and explanations, in its own directory",
    ),
    Check(4, "masking", "the server never held an unmasked individual upload", check_masking),
    Check(
        5,
        "selftest",
        "the DP-mode decomposability self-test passed at start-up",
        check_selftest,
        "each site runs the self-test and records it in its own ledger",
    ),
)


def run_checks(run: Run) -> tuple[CheckResult, ...]:
    return tuple(CheckResult(check.number, check.name, check.title, _verdict(check, run)) for check in CHECKS)


def _verdict(check: Check, run: Run) -> Verdict:
    if check.site_part is not None and run.site is None:
        return Verdict.ok(f"not applicable without --site: {check.site_part}")
    try:
        return check.function(run)
    except AuditDataError as err:  # data the check could not read is a failure of that check
        return Verdict.fail([err.finding])


def format_line(result: CheckResult) -> str:
    """One line per check, as ``fedskill-secure audit`` prints it."""
    return f"{'PASS' if result.passed else 'FAIL'}  {result.number} {result.name:<10}  {result.verdict.reason}"


__all__ = [
    "CHECKS",
    "Check",
    "CheckResult",
    "check_chain",
    "check_epsilon",
    "check_masking",
    "check_projection",
    "check_selftest",
    "format_line",
    "run_checks",
]
