"""A report as a list of blocks (headings, paragraphs, tables, the figure): what every
rendered format prints, so that Markdown and HTML cannot say different things."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Union

from privacy.dp.record import count_of

from .model import PrivacyReport, SecAggSummary


@dataclass(frozen=True)
class Heading:
    text: str
    level: int = 2


@dataclass(frozen=True)
class Paragraph:
    text: str


@dataclass(frozen=True)
class Table:
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]


@dataclass(frozen=True)
class Figure:
    caption: str


Block = Union[Heading, Paragraph, Table, Figure]


def document(report: PrivacyReport) -> list[Block]:
    blocks: list[Block] = [
        Heading(f"Privacy-budget report: {report.run_dir}", 1),
        Paragraph(_overall(report)),
        Heading("Privacy unit and accounting"),
        _privacy_table(report),
        Heading("Per-client budget"),
        _client_table(report),
        *(Paragraph(line) for line in report.empirical_audit),
    ]
    if any(client.history for client in report.clients):
        blocks.append(Figure("Cumulative epsilon per round: reported (solid) and recomputed with PLD (dashed)"))
    blocks += [Heading("Secure aggregation"), *_secagg_blocks(report.secagg)]
    blocks += [
        Heading("Audit verdicts"),
        Table(
            ("check", "verdict", "reason"),
            tuple((f"{v.number} {v.name}", "PASS" if v.passed else "FAIL", v.reason) for v in report.verdicts),
        ),
    ]
    failures = tuple((f"{v.number} {v.name}", finding) for v in report.verdicts for finding in v.findings)
    if failures:
        blocks += [Paragraph("Every finding behind the failed checks:"), Table(("check", "finding"), failures)]
    blocks += [
        Heading("Privacy statement"),
        Paragraph('In the form recommended by Ponomareva et al., "How to DP-fy ML" (2023), section 5.3.'),
        Table(("", ""), tuple((item.title, item.text) for item in report.statement)),
    ]
    return blocks


def _public_size(report: PrivacyReport) -> str:
    if report.public_units is None or report.privacy_unit is None:
        return "not recorded: this run's sampling rate and weights may come from each client's true count"
    return f"{count_of(report.public_units, report.privacy_unit)} (declared, not counted)"


def _privacy_table(report: PrivacyReport) -> Table:
    if not report.private:
        return Table(
            ("", ""), (("differential privacy", "no: no privacy unit, adjacency, target or accountant applies"),)
        )
    return Table(
        ("", ""),
        (
            ("differential privacy", "yes"),
            ("privacy unit", str(report.privacy_unit)),
            ("adjacency", str(report.adjacency)),
            ("each site's public size", _public_size(report)),
            ("target", f"epsilon {report.target_epsilon} at delta {report.delta or 'per client (below)'}"),
            ("accountants", "; ".join(report.accountants)),
            ("sampling", str(report.sampling)),
        ),
    )


def _overall(report: PrivacyReport) -> str:
    failed = [v.name for v in report.verdicts if not v.passed]
    audit = "all audit checks pass" if not failed else f"audit checks FAILED: {', '.join(failed)}"
    kind = f"private run (unit: {report.privacy_unit})" if report.private else "non-private run"
    return f"{kind.capitalize()}, {len(report.clients)} clients; {audit}."


def _client_table(report: PrivacyReport) -> Table:
    def number(value: float | None, spec: str = ".3f") -> str:
        return "n/a" if value is None else format(value, spec)

    return Table(
        (
            "client",
            "epsilon (reported / PLD)",
            "delta",
            "noise multiplier",
            "clipping norm",
            "sample rate",
            "steps",
            "rounds taken part in",
            "budget left",
        ),
        tuple(
            (
                str(c.client),
                "n/a" if c.epsilon is None else f"{c.epsilon:.3f} / {c.epsilon_pld:.3f}",
                number(c.delta, "g"),
                number(c.noise_multiplier),
                number(c.max_grad_norm, "g"),
                number(c.sample_rate, ".4g"),
                number(c.steps, "d"),
                f"{len(c.rounds)}: {', '.join(map(str, c.rounds))}" if c.rounds else "0",
                number(c.budget_left),
            )
            for c in report.clients
        ),
    )


def _secagg_blocks(summary: SecAggSummary) -> list[Block]:
    enabled = {True: "on", False: "off (plaintext uploads)", None: "unknown"}[summary.enabled]
    plaintext = f", {summary.plaintext_instances} plaintext aggregations" if summary.plaintext_instances else ""
    blocks: list[Block] = [
        Paragraph(
            f"Secure aggregation {enabled}: {summary.instances} instances, {summary.completed} completed, "
            f"{len(summary.aborted)} aborted{plaintext}; {summary.clip_events} clipping events. "
            f"Settings: {' | '.join(summary.settings) or 'none recorded'}."
        )
    ]
    if summary.instances:
        blocks.append(
            Table(
                ("stage", "clients dropped", "instances completed despite them"),
                tuple((d.stage, str(d.dropouts), str(d.survived)) for d in summary.dropouts),
            )
        )
    for title, items in (("Aborted instances", summary.aborted), ("Aborted rounds", summary.aborted_rounds)):
        blocks.append(Paragraph(f"{title}: {'; '.join(items) if items else 'none'}."))
    return blocks
