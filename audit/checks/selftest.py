"""Check 5: the DP-mode decomposability self-test passed at start-up, before any training,
and caught every coupled negative control (a self-test that cannot fail proves nothing)."""

from __future__ import annotations

from typing import Any

from ..findings import Finding, Verdict
from ..run_dir import Run
from ..schema import LedgerKind
from .declared import declared_privacy, not_private


def check_selftest(run: Run) -> Verdict:
    site = run.audited_site()  # the self-test runs where the training does
    declared = declared_privacy(site)
    if isinstance(declared, Finding):
        return Verdict.fail([declared])
    if not site.is_private:
        return Verdict.ok(not_private(declared))
    tests = site.entries(LedgerKind.DECOMPOSABILITY_SELFTEST)
    if not tests:
        return Verdict.fail(
            [Finding(site.ledger_file, f"a private run with no {LedgerKind.DECOMPOSABILITY_SELFTEST} entry")]
        )
    # Before its own ledger's first training entry: line numbers compare within one ledger.
    first_training = next(iter(site.entries(LedgerKind.DP_ROUND, LedgerKind.ROUND)), None)
    findings = []
    for line in tests:
        if not line.field("passed", bool):
            findings.append(Finding(line.where, f"self-test failed: {_selftest_summary(line.entry)}"))
        missed = [name for name, seen in line.entry.get("controls_detected", {}).items() if not seen]
        if missed or not line.entry.get("controls_detected"):
            findings.append(
                Finding(line.where, f"the self-test could not see coupling: missed {missed or 'every control'}")
            )
        if first_training is not None and line.number > first_training.number:
            findings.append(Finding(line.where, f"recorded after training began ({first_training.where})"))
    test = tests[0]
    return Verdict.from_findings(findings, f"passed at {test.where}, before training: {_selftest_summary(test.entry)}")


def _selftest_summary(entry: dict[str, Any]) -> str:
    sizes = entry.get("companion_sizes", [])
    controls = entry.get("controls_detected", {})
    return (
        f"relative change {entry.get('relative_change')} (tolerance {entry.get('tolerance')}) between batches "
        f"of {' and '.join(str(s) for s in sizes)} companions; coupled controls caught: "
        f"{sum(bool(v) for v in controls.values())} of {len(controls)}"
    )
