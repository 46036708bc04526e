"""A report as a list of blocks (headings, paragraphs, tables, the figure): what every
rendered format prints, so that Markdown and HTML cannot say different things."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Union

from privacy.dp.record import count_of

from .model import PrivacyReport, SecAggSummary
from .statement import threat_model


@dataclass(frozen=True)
class Heading:
    text: str
    level: int = 2


@dataclass(frozen=True)
class Paragraph:
    text: str  # may hold `code` spans, as Markdown writes them


@dataclass(frozen=True)
class Table:
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]


@dataclass(frozen=True)
class Facts:
    """Labelled values, one per row: a table without a header row."""

    rows: tuple[tuple[str, str], ...]  # (label, value); values may hold `code` spans


@dataclass(frozen=True)
class Figure:
    caption: str
    png: bytes | None = None  # the figure's own image; None: the one plot given to the renderer


Block = Union[Heading, Paragraph, Table, Facts, Figure]

NOT_RECORDED = "not recorded"


def document(report: PrivacyReport) -> list[Block]:
    blocks: list[Block] = [
        Heading(f"Privacy-budget report: {report.run_dir}", 1),
        Paragraph(_overall(report)),
        _run_facts(report),
        Heading("Privacy-relevant settings"),
        _settings_facts(report),
        Heading("Per-client budget" if report.private else "Clients"),
        _client_table(report),
        *(Paragraph(line) for line in report.empirical_audit),
    ]
    if any(client.history for client in report.clients):
        target = "" if report.target_epsilon is None else f"; the dotted line is the target, {report.target_epsilon}"
        blocks.append(
            Figure(
                "Cumulative epsilon after each round, one panel per client: as the trainer reported it (wide pale "
                "solid line) and as the audit recomputed it with PLD (dashed line with x markers, drawn over it)"
                f"{target}"
            )
        )
    blocks += [Heading("Secure aggregation"), *_secagg_blocks(report.secagg)]
    blocks += [Heading("Threat model", 3), Facts(tuple((i.title, i.text) for i in threat_model(report.secagg)))]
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
        Facts(tuple((item.title, item.text) for item in report.statement)),
    ]
    return blocks


def round_ranges(rounds: Sequence[int | None], rounds_run: int) -> str:
    """Rounds a client took part in, for people: "all 40", or ranges such as "1-12, 14-40
    (39 of 40)"; entries without a round number (check 1 reports them) are counted apart."""
    numbers = sorted({r for r in rounds if r is not None})
    unnumbered = sum(1 for r in rounds if r is None)
    if not numbers:
        text = "none"
    elif numbers == list(range(1, rounds_run + 1)):
        text = f"all {rounds_run}"
    else:
        spans: list[list[int]] = []  # [first, last] of each run of consecutive rounds
        for number in numbers:
            if spans and number == spans[-1][1] + 1:
                spans[-1][1] = number
            else:
                spans.append([number, number])
        listed = ", ".join(str(first) if first == last else f"{first}-{last}" for first, last in spans)
        text = f"{listed} ({len(numbers)} of {rounds_run})"
    return text + (f"; {unnumbered} without a round number" if unnumbered else "")


def _or_not_recorded(value: object) -> str:
    return NOT_RECORDED if value is None else str(value)


def _number(value: float | None, spec: str = ".3f") -> str:
    return "n/a" if value is None else format(value, spec)


def _run_facts(report: PrivacyReport) -> Facts:
    started = report.started and datetime.fromisoformat(report.started).strftime("%Y-%m-%d %H:%M:%S %Z")
    software = report.software_version and f"fedskill-secure {report.software_version}"
    return Facts(
        (
            ("run directory", report.run_dir),
            ("started", _or_not_recorded(started)),
            ("software", _or_not_recorded(software)),
            ("git commit", _or_not_recorded(report.git_commit)),
            ("ledger head", report.ledger_head),
        )
    )


def _public_size(report: PrivacyReport) -> str:
    if report.public_units is None or report.privacy_unit is None:
        return "not recorded: this run's sampling rate and weights may come from each client's true count"
    return f"{count_of(report.public_units, report.privacy_unit)} (declared, not counted)"


def _per_client(values: Sequence[object]) -> str:
    """One value if every client has it, else each client's."""
    distinct = list(dict.fromkeys(values))
    if not distinct:
        return NOT_RECORDED
    return str(distinct[0]) if len(distinct) == 1 else f"per client: {', '.join(map(str, values))}"


def _settings_facts(report: PrivacyReport) -> Facts:
    s = report.settings
    rounds = f"{_or_not_recorded(s.rounds)} configured, {report.rounds_run} in the ledger"
    threshold = NOT_RECORDED if s.secagg_threshold is None else f"{s.secagg_threshold:.4g}"
    recorded_t = ", ".join(map(str, report.secagg.thresholds)) or NOT_RECORDED
    secagg = (
        "off (plaintext uploads)"
        if s.secagg is False
        else f"on: threshold {threshold} of the clients (t = {recorded_t}), {_or_not_recorded(s.secagg_graph)} graph"
    )
    common: list[tuple[str, str]] = [
        ("clients", _or_not_recorded(s.clients)),
        ("rounds", rounds),
        ("simulated dropout rate", _or_not_recorded(s.dropout_rate)),
        ("secure aggregation", secagg),
    ]
    if not report.private:
        return Facts(
            (("differential privacy", "no: no privacy unit, adjacency, target or accountant applies"), *common)
        )
    private = [c for c in report.clients if c.epsilon is not None]
    default = " (the default for the public size)" if s.delta is None and report.delta is not None else ""
    return Facts(
        (
            ("differential privacy", "yes"),
            ("target epsilon", _or_not_recorded(report.target_epsilon)),
            ("delta", _or_not_recorded(report.delta) + default),
            ("privacy unit", str(report.privacy_unit)),
            ("adjacency", str(report.adjacency)),
            ("each site's public size", _public_size(report)),
            ("clipping norm", _or_not_recorded(s.max_grad_norm)),
            ("accountants", "; ".join(report.accountants)),
            ("sampling", str(report.sampling)),
            # As the per-client table writes them, so that the two read alike.
            ("noise multiplier", _per_client([_number(c.noise_multiplier) for c in private])),
            ("sample rate", _per_client([_number(c.sample_rate, ".4g") for c in private])),
            ("DP-SGD steps", _per_client([_number(c.steps, "d") for c in private])),
            *common,
        )
    )


def _overall(report: PrivacyReport) -> str:
    failed = [v.name for v in report.verdicts if not v.passed]
    audit = "all audit checks pass" if not failed else f"audit checks FAILED: {', '.join(failed)}"
    kind = f"private run (unit: {report.privacy_unit})" if report.private else "non-private run"
    return f"{kind.capitalize()}, {len(report.clients)} clients; {audit}."


def _client_table(report: PrivacyReport) -> Table:
    if not report.private:  # no budget to show: every DP column would read n/a
        return Table(
            ("client", "rounds taken part in"),
            tuple((str(c.client), round_ranges(c.rounds, report.rounds_run)) for c in report.clients),
        )
    return Table(
        (
            "client",
            "epsilon (reported / PLD)",
            "delta",
            "noise multiplier",
            "clipping norm",
            "sample rate",
            "steps",
            "public size",
            "rounds taken part in",
            "budget left",
        ),
        tuple(
            (
                str(c.client),
                "n/a" if c.epsilon is None else f"{c.epsilon:.3f} / {c.epsilon_pld:.3f}",
                _number(c.delta, "g"),
                _number(c.noise_multiplier),
                _number(c.max_grad_norm, "g"),
                _number(c.sample_rate, ".4g"),
                _number(c.steps, "d"),
                _number(c.public_units, "d"),
                round_ranges(c.rounds, report.rounds_run),
                _number(c.budget_left),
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
