"""What a check reports: findings that name where the problem is, and verdicts built from them.

Every failure the audit reports is a :class:`Finding` with a location a reader can open:
``ledger.jsonl:12`` (file and line), ``server_view/000003.json: messages[4]`` (file and
item) or ``clients/1/projection.npz``. Reading code that meets data it cannot interpret
raises :class:`AuditDataError` carrying such a finding, and ``run_checks`` turns it into a
failed verdict instead of a traceback: malformed run data is an audit result, not a crash.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Finding:
    where: str  # a file, with a line or an item: what a reader opens to see the problem
    what: str

    def __str__(self) -> str:
        return f"{self.where}: {self.what}"


class AuditDataError(Exception):
    """Run data the audit cannot interpret; carries the finding that names it."""

    def __init__(self, finding: Finding) -> None:
        super().__init__(str(finding))
        self.finding = finding


@dataclass(frozen=True)
class Verdict:
    """Outcome of one check: pass or fail, a one-line reason, and every finding behind a fail."""

    passed: bool
    reason: str
    findings: tuple[Finding, ...] = ()

    @classmethod
    def ok(cls, reason: str) -> "Verdict":
        return cls(True, reason)

    @classmethod
    def fail(cls, findings: list[Finding] | tuple[Finding, ...]) -> "Verdict":
        if not findings:
            raise ValueError("a failed verdict needs at least one finding")
        more = f" (and {len(findings) - 1} more)" if len(findings) > 1 else ""
        return cls(False, f"{findings[0]}{more}", tuple(findings))

    @classmethod
    def from_findings(cls, findings: list[Finding], reason_if_ok: str) -> "Verdict":
        return cls.fail(findings) if findings else cls.ok(reason_if_ok)
