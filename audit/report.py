"""The privacy-budget report of a run, as Markdown, self-contained HTML or JSON.

Three layers, so that every format says the same thing:
1. :func:`build_report` gathers the facts into a :class:`PrivacyReport` (numbers, from the
   ledger, the recomputation and the audit verdicts). JSON is this, serialized.
2. :func:`document` turns a report into a list of blocks (headings, paragraphs, tables,
   the figure).
3. :func:`render_markdown` and :func:`render_html` print the blocks. The HTML embeds the
   epsilon-per-round plot as a base64 PNG, so the file is complete on its own.

The statement section follows the reporting checklist of Ponomareva et al., "How to DP-fy
ML: A Practical Guide to Machine Learning with Differential Privacy" (JAIR 2023, section
5.3): the DP setting, the data accesses and outputs covered, the unit and adjacency, the
accounting (type, assumptions such as the sampling), the formal statement, and what it
does not cover.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import importlib.metadata
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

from privacy.dp.record import adjacency_statement, public_statement
from privacy.secagg.constants import STAGE_LABELS

from .checks import run_checks
from .epsilon import PLD_DISCRETIZATION, Recomputed, recompute, spends_by_client
from .ledger import verify_chain
from .run_dir import Run, included

FORMATS = ("md", "html", "json")
SETTINGS = ("threshold", "graph", "degree", "bits", "clip", "scale", "frac_bits")  # of secagg_instance


# -- 1. facts -----------------------------------------------------------------------------


@dataclass(frozen=True)
class EpsilonPoint:
    round: int
    reported: float
    recomputed_pld: float


@dataclass(frozen=True)
class ClientBudget:
    client: int
    rounds: tuple[int, ...]  # rounds whose released aggregate includes this client's upload
    accountant: str | None = None  # None in a non-private run, and so are the numbers below
    epsilon: float | None = None  # as reported by the trainer, cumulative at the end
    epsilon_pld: float | None = None  # recomputed by the audit
    delta: float | None = None
    noise_multiplier: float | None = None
    max_grad_norm: float | None = None
    sample_rate: float | None = None
    steps: int | None = None
    budget_left: float | None = None  # target minus the larger of the two epsilons
    history: tuple[EpsilonPoint, ...] = ()


@dataclass(frozen=True)
class StageDropouts:
    stage: str
    dropouts: int  # clients lost at this stage, over all instances
    survived: int  # instances that still completed after losing clients at this stage


@dataclass(frozen=True)
class SecAggSummary:
    enabled: bool | None
    instances: int
    plaintext_instances: int  # aggregations whose uploads the server received in the clear
    completed: int
    aborted: tuple[str, ...]  # "purpose (ledger.jsonl:N): error"
    dropouts: tuple[StageDropouts, ...]
    aborted_rounds: tuple[str, ...]  # "round 3: reason"
    clip_events: int
    settings: tuple[str, ...]  # distinct threshold/graph/encoding settings used


@dataclass(frozen=True)
class CheckVerdict:
    number: int
    name: str
    title: str
    passed: bool
    reason: str
    findings: tuple[str, ...]


@dataclass(frozen=True)
class StatementItem:
    title: str
    text: str


@dataclass(frozen=True)
class PrivacyReport:
    run_dir: str
    private: bool
    privacy_unit: str | None
    adjacency: str | None
    public_units: int | None  # each site's declared size; the true counts are never recorded
    target_epsilon: float | None
    delta: float | None
    accountants: tuple[str, ...]  # the trainer's, then the audit's recomputation
    sampling: str | None
    ledger_head: str
    clients: tuple[ClientBudget, ...]
    secagg: SecAggSummary
    verdicts: tuple[CheckVerdict, ...]
    statement: tuple[StatementItem, ...]
    empirical_audit: tuple[str, ...] = ()  # lines from dp_audit.json (see _empirical_audit)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)


def build_report(run: Run) -> PrivacyReport:
    results = run_checks(run)
    privacy = run.privacy
    by_client, _ = spends_by_client(run.entries("dp_round"))  # unreadable entries: check 2's findings
    recomputed = {client: recompute(spends) for client, spends in by_client.items()}
    trainer_accountants = sorted({spend.accountant for spends in by_client.values() for spend in spends})
    clients = _client_budgets(run, recomputed)
    report = PrivacyReport(
        run_dir=str(run.path),
        private=run.is_private,
        privacy_unit=privacy.get("unit"),
        adjacency=privacy.get("adjacency"),
        public_units=privacy.get("public_units"),
        target_epsilon=privacy.get("target_epsilon"),
        delta=privacy.get("delta"),
        accountants=tuple(
            [f"trainer: {name}" for name in trainer_accountants]
            + ([_audit_accountant(recomputed)] if recomputed else [])
        ),
        sampling=privacy.get("sampling", "Poisson") if run.is_private else None,
        ledger_head=verify_chain(run.ledger).head,
        clients=clients,
        secagg=_secagg_summary(run),
        verdicts=tuple(
            CheckVerdict(r.number, r.name, r.title, r.passed, r.verdict.reason, tuple(map(str, r.verdict.findings)))
            for r in results
        ),
        statement=(),  # worded from the facts above, next
        empirical_audit=_empirical_audit(run, clients),
    )
    return dataclasses.replace(report, statement=_statement(report))


def _audit_accountant(recomputed: dict[int, tuple[Recomputed, ...]]) -> str:
    version = importlib.metadata.version("dp-accounting")
    extra = any(r.reference_name == "RDP" for results in recomputed.values() for r in results)
    return f"audit: dp_accounting {version} PLD (pessimistic, discretization {PLD_DISCRETIZATION:g})" + (
        "; RDP with Opacus' orders to compare RDP-reported values" if extra else ""
    )


def _client_budgets(run: Run, recomputed: dict[int, tuple[Recomputed, ...]]) -> tuple[ClientBudget, ...]:
    rounds: dict[int, list[int]] = {}
    for line in run.entries("round"):
        for client in included(line):
            rounds.setdefault(client, []).append(line.entry.get("round"))
    budgets = []
    for client in sorted(rounds.keys() | recomputed.keys()):
        taken = tuple(rounds.get(client, ()))
        results = recomputed.get(client)
        if not results:
            budgets.append(ClientBudget(client, taken))
            continue
        last = results[-1].spend
        spent = max(last.reported, results[-1].pld)
        budgets.append(
            ClientBudget(
                client=client,
                rounds=taken,
                accountant=last.accountant,
                epsilon=last.reported,
                epsilon_pld=results[-1].pld,
                delta=last.delta,
                noise_multiplier=last.noise_multiplier,
                max_grad_norm=last.max_grad_norm,
                sample_rate=last.sample_rate,
                steps=last.total_steps,
                budget_left=last.target - spent,
                history=tuple(EpsilonPoint(r.spend.round, r.spend.reported, r.pld) for r in results),
            )
        )
    return tuple(budgets)


def _empirical_audit(run: Run, clients: tuple[ClientBudget, ...]) -> tuple[str, ...]:
    """Each client's measured epsilon lower bound from RUN_DIR/dp_audit.json (written by
    benchmarks/dp_audit.py) next to its claimed epsilon, or how to produce the file."""
    if not run.is_private:
        return ()
    path = run.path / "dp_audit.json"
    if not path.is_file():
        return (
            f"Empirical audit: not run. `python benchmarks/dp_audit.py {run.path}` (from the repository root) "
            "measures a lower bound on each client's epsilon with a white-box canary and writes dp_audit.json.",
        )
    try:
        audited = {entry["client"]: entry for entry in json.loads(path.read_text())["clients"]}
    except (OSError, ValueError, KeyError, TypeError) as err:
        return (f"Empirical audit: {path} cannot be read ({err!r}).",)
    lines = ["Empirical audit (benchmarks/dp_audit.py; a lower bound for one canary and one test, not a proof):"]
    for c in clients:
        a = audited.get(c.client)
        if c.epsilon is None or a is None:
            lines.append(f"client {c.client}: not audited" + ("" if c.epsilon is None else " (not in dp_audit.json)"))
            continue
        audited_as = (a["sample_rate"], a["noise_multiplier"], a["max_grad_norm"], a["steps"], a["delta"])
        stale = audited_as != (c.sample_rate, c.noise_multiplier, c.max_grad_norm, c.steps, c.delta)
        lines.append(
            f"client {c.client}: claimed epsilon {c.epsilon:.3f} at delta {c.delta:g}, measured lower bound "
            f"{a['epsilon_lower_bound']:.2f} ({a['confidence']:.0%} confidence, "
            f"{a['trials_per_world']} trials per world); "
            f"power check (sigma x {a['power_check_scale']:g}): lower bound {a['power_check_lower_bound']:.2f} "
            f"{'exceeds' if a['power_check_exceeds_claim'] else 'does NOT exceed'} the claim; "
            + (
                "STALE: audited other settings than the ledger's, rerun the audit"
                if stale
                else "PASS"
                if a["passed"]
                else "FAIL"
            )
        )
    return tuple(lines)


def _secagg_summary(run: Run) -> SecAggSummary:
    instances = run.entries("secagg_instance")
    dropouts = {stage: 0 for stage in STAGE_LABELS}
    survived = {stage: 0 for stage in STAGE_LABELS}
    aborted, settings, clip_events = [], {}, 0
    for line in instances:
        entry = line.entry
        for stage, clients in _new_dropouts(entry.get("dropouts") or {}).items():
            dropouts[stage] = dropouts.get(stage, 0) + len(clients)
            if clients and entry.get("completed"):
                survived[stage] = survived.get(stage, 0) + 1
        if not entry.get("completed"):
            aborted.append(f"{entry.get('purpose')} ({line.where}): {entry.get('error')}")
        setting = ", ".join(f"{name} {entry[name]}" for name in SETTINGS if entry.get(name) is not None)
        settings[setting] = None  # a dict keeps first-seen order
        clip_events += _count(entry.get("clip_events"))
    start = run.run_start
    return SecAggSummary(
        enabled=None if start is None else start.entry.get("secagg"),
        instances=len(instances),
        plaintext_instances=len(run.entries("plaintext_instance")),
        completed=sum(1 for line in instances if line.entry.get("completed")),
        aborted=tuple(aborted),
        dropouts=tuple(StageDropouts(stage, dropouts[stage], survived[stage]) for stage in dropouts),
        aborted_rounds=tuple(
            f"round {line.entry.get('round')} ({line.where}): {line.entry.get('reason')}"
            for line in run.entries("round")
            if line.entry.get("skipped")
        ),
        clip_events=clip_events,
        settings=tuple(settings),
    )


def _new_dropouts(dropouts: dict[str, list[int]]) -> dict[str, set[int]]:
    """Clients lost at each stage, counted at the first stage they are missing from, whether
    the run records each stage's losses or everyone missing by then."""
    seen: set[int] = set()
    new = {}
    for stage in sorted(dropouts, key=lambda s: STAGE_LABELS.index(s) if s in STAGE_LABELS else len(STAGE_LABELS)):
        new[stage] = set(dropouts[stage]) - seen
        seen |= new[stage]
    return new


def _count(value: Any) -> int:
    """Clipping events are recorded as a total or as one count per client."""
    if isinstance(value, list):
        return sum(int(v) for v in value)
    return int(value or 0)


def _statement(report: PrivacyReport) -> tuple[StatementItem, ...]:
    """The statement section, in the order of the "How to DP-fy ML" reporting checklist."""
    unit = report.privacy_unit
    secagg = report.secagg.enabled
    projected = StatementItem(
        "What is not protected",
        "The locally projected models. After the last round each client replaces its prototypes by "
        "representations of real training segments (projection, Algorithm 2 of the paper). They are not "
        "differentially private: they stay on the client (clients/<id>/projection.npz), and audit check 3 "
        "verifies that none of them, nor the chosen segments, reached the server.",
    )
    verifiable = StatementItem(
        "Transparency and verifiability",
        "Every number in this report is recomputed from the run directory by `fedskill-secure audit RUN_DIR` "
        f"and `fedskill-secure report RUN_DIR`. The ledger's head hash is {report.ledger_head}: keep a copy "
        "outside the run directory, since a ledger rewritten from scratch can only be told apart by it.",
    )
    if not report.private:
        server = (
            StatementItem(
                "What secure aggregation does not hide",
                "The server received only masked uploads and learned only the sums over the clients included in "
                "each instance. Secure aggregation alone does not hide a single prototype: secure clustering "
                "releases one sum per K-means iteration over the same prototypes, so when an iteration's summed "
                "change count is 1 the difference of two sums is one prototype, and when a client drops out "
                "between iterations the difference is that client's own statistics. Only differential privacy "
                "bounds this; see docs/secure_clustering.md.",
            )
            if secagg
            else StatementItem(
                "What the server learns",
                "Everything uploaded: secure aggregation was off, so the server received every client's weights "
                "and clustering statistics in the clear (audit check 4 fails for this reason).",
            )
        )
        return (
            StatementItem(
                "DP setting",
                "None: this run was trained without differential privacy. No epsilon applies to any client.",
            ),
            server,
            projected,
            verifiable,
        )
    weaker = (
        " Segment-level protection is weaker than trajectory-level: a patient's stay spans several segments, "
        "so the stay as a whole is protected only as a group of that many units."
        if unit == "segment"
        else ""
    )
    per_client = "; ".join(
        f"client {c.client}: ({c.epsilon:.3f}, {c.delta:g})-DP reported, epsilon {c.epsilon_pld:.3f} recomputed"
        for c in report.clients
        if c.epsilon is not None
    )
    return (
        StatementItem(
            "DP setting",
            "Each client (hospital) runs DP-SGD on its own data with one accountant for the whole federation. "
            "Its guarantee covers everything derived from its uploads, against the server and the other clients, "
            "without trusting the aggregation"
            + (" (secure aggregation in addition hides each upload inside the sum)." if secagg else "."),
        ),
        StatementItem(
            "What is protected",
            "Every released aggregate of every round (summed model weights and summed clustering statistics), "
            "and hence, as post-processing, the global model after each round and the prototype centroids.",
        ),
        projected,
        StatementItem(
            "Privacy unit and adjacency", f"Unit: one {unit}. {adjacency_statement(unit).capitalize()}.{weaker}"
        ),
        StatementItem("Assumed public", public_statement(unit, report.public_units).capitalize() + "."),
        StatementItem(
            "Accounting",
            "; ".join(report.accountants)
            + ". Composition per client over every DP-SGD step of every round, never reset by a round or a restart.",
        ),
        StatementItem(
            "Sampling",
            f"{report.sampling} sampling of units at each client's recorded sample rate, "
            "which is what both accountants assume.",
        ),
        StatementItem("Formal statement", f"Add/remove-one-{unit} differential privacy per client: {per_client}."),
        StatementItem(
            "Not covered by the accounting",
            "Hyperparameter tuning (noise, clipping, learning rate, rounds, chosen on any data) and repeated runs "
            "on the same data are not accounted for; nor is anything released outside the recorded aggregates.",
        ),
        StatementItem(
            "Noise generation",
            "Gaussian noise is drawn from a CSPRNG in floating point. The accounting assumes exact real-valued "
            "Gaussian noise; floating-point sampling deviates from it (Mironov, CCS 2012), so the guarantee is "
            "that of the idealised mechanism.",
        ),
        verifiable,
    )


# -- 2. the document ------------------------------------------------------------------------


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
            ("each site's public size", f"{report.public_units} {report.privacy_unit}s (declared, not counted)"),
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


# -- 3. rendering ---------------------------------------------------------------------------


def plot_epsilon(report: PrivacyReport) -> bytes:
    """PNG of cumulative epsilon per round for every client, drawn without pyplot's global state."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure as MplFigure
    from matplotlib.ticker import MaxNLocator

    figure = MplFigure(figsize=(8, 4), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    for client in report.clients:
        if not client.history:
            continue
        rounds = [point.round for point in client.history]
        (line,) = axes.plot(
            rounds, [p.reported for p in client.history], marker="o", label=f"client {client.client} (reported)"
        )
        axes.plot(rounds, [p.recomputed_pld for p in client.history], linestyle="--", color=line.get_color())
    axes.plot([], [], color="gray", linestyle="--", label="recomputed (PLD)")  # legend entry for the dashes
    if report.target_epsilon is not None:
        axes.axhline(report.target_epsilon, color="black", linewidth=1, linestyle=":", label="target")
    axes.xaxis.set_major_locator(MaxNLocator(integer=True))
    axes.set_ylim(bottom=0)
    axes.set_xlabel("round")
    axes.set_ylabel("cumulative epsilon" + (f" at delta {report.delta:g}" if report.delta else ""))
    axes.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize="small")  # outside: never over a line
    axes.grid(alpha=0.3)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    return buffer.getvalue()


def render_markdown(blocks: list[Block], image: str | None) -> str:
    """``image``: path of the plot to link, or None to say where the plot is instead."""

    def cell(text: str) -> str:
        return text.replace("|", "\\|").replace("\n", " ")

    out = []
    for block in blocks:
        if isinstance(block, Heading):
            out.append(f"{'#' * block.level} {block.text}")
        elif isinstance(block, Paragraph):
            out.append(block.text)
        elif isinstance(block, Table):
            out.append("| " + " | ".join(map(cell, block.header)) + " |")
            out.append("|" + "---|" * len(block.header))
            out += ["| " + " | ".join(map(cell, row)) + " |" for row in block.rows]
        elif image is not None:
            out.append(f"![{block.caption}]({image})")
        else:
            out.append(f"({block.caption}: written with --out, or embedded in --format html.)")
        out.append("")
    return "\n".join(out)


_STYLE = """
body { font-family: sans-serif; max-width: 72em; margin: 2em auto; color: #222; }
table { border-collapse: collapse; margin: 1em 0; }
th, td { border: 1px solid #bbb; padding: 0.3em 0.6em; text-align: left; vertical-align: top; }
th { background: #eee; }
img { max-width: 100%; }
"""


def render_html(blocks: list[Block], png: bytes | None) -> str:
    esc = html.escape
    title = next((block.text for block in blocks if isinstance(block, Heading)), "Privacy-budget report")
    body = []
    for block in blocks:
        if isinstance(block, Heading):
            body.append(f"<h{block.level}>{esc(block.text)}</h{block.level}>")
        elif isinstance(block, Paragraph):
            body.append(f"<p>{esc(block.text)}</p>")
        elif isinstance(block, Table):
            head = "".join(f"<th>{esc(text)}</th>" for text in block.header)
            rows = "".join("<tr>" + "".join(f"<td>{esc(text)}</td>" for text in row) + "</tr>" for row in block.rows)
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        elif png is not None:
            data = base64.b64encode(png).decode("ascii")
            body.append(
                f'<figure><img alt="{esc(block.caption)}" src="data:image/png;base64,{data}">'
                f"<figcaption>{esc(block.caption)}</figcaption></figure>"
            )
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head><meta charset="utf-8">'
        f"<title>{esc(title)}</title><style>{_STYLE}</style></head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )


def write_report(run: Run, fmt: str, out: Path | None) -> str:
    """Render ``run``'s report; write it to ``out`` (Markdown also gets ``out`` with .png) or
    return it for printing. Returns the text."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, not {fmt!r}")
    report = build_report(run)
    if fmt == "json":
        text = report.to_json()
    else:
        blocks = document(report)
        png = plot_epsilon(report) if any(isinstance(block, Figure) for block in blocks) else None
        if fmt == "html":
            text = render_html(blocks, png)
        else:
            image = None
            if out is not None and png is not None:
                image_path = out.with_suffix(".png")
                image_path.write_bytes(png)
                image = image_path.name
            text = render_markdown(blocks, image)
    if out is not None:
        out.write_text(text)
    return text
