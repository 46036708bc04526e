"""The five audit checks, re-run from the run directory alone.

Each check is one function from a :class:`~audit.run_dir.Run` to a
:class:`~audit.findings.Verdict`, registered with :func:`register`; :func:`run_checks`
runs them in order. A failed verdict lists every :class:`~audit.findings.Finding` behind
it, each naming a file and a line or item. Checks never trust what they verify: the
chain is recomputed, epsilon is recomputed with another library, and the server's view is
parsed from the raw message bytes.

1. chain: the ledger's hash chain is intact and complete.
2. epsilon: each client's epsilon, recomputed with dp_accounting, is within the target
   and matches what the ledger reports.
3. projection: projection ran once per client after the last round, and none of its
   outputs appears in the server's view.
4. masking: the server never held an unmasked individual upload.
5. selftest: the DP-mode decomposability self-test passed at start-up.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from privacy.secagg.errors import MalformedMessage
from privacy.secagg.messages import MaskedInput, Message, UnmaskResponse, decode

from .epsilon import ABS_TOL, REL_TOL, TARGET_SLACK, Recomputed, Spend, recompute, spends_by_client, tolerance
from .findings import AuditDataError, Finding, Verdict
from .ledger import LEDGER_FILE, LedgerLine, verify_chain
from .matching import find_bytes, find_run
from .run_dir import Run, included, load_projection
from .server_view import InstanceView, ViewMessage
from .uniformity import ALPHA, assess

CheckFunction = Callable[[Run], Verdict]


@dataclass(frozen=True)
class Check:
    number: int
    name: str
    title: str
    function: CheckFunction


@dataclass(frozen=True)
class CheckResult:
    number: int
    name: str
    title: str
    verdict: Verdict

    @property
    def passed(self) -> bool:
        return self.verdict.passed


REGISTRY: list[Check] = []


def register(number: int, name: str, title: str) -> Callable[[CheckFunction], CheckFunction]:
    def add(function: CheckFunction) -> CheckFunction:
        REGISTRY.append(Check(number, name, title, function))
        REGISTRY.sort(key=lambda check: check.number)
        return function

    return add


def run_checks(run: Run) -> tuple[CheckResult, ...]:
    results = []
    for check in REGISTRY:
        try:
            verdict = check.function(run)
        except AuditDataError as err:  # data the check could not read is a failure of that check
            verdict = Verdict.fail([err.finding])
        results.append(CheckResult(check.number, check.name, check.title, verdict))
    return tuple(results)


# -- shared ledger views ------------------------------------------------------------------


def _not_private(run: Run) -> str:
    return f"not applicable: non-private run ({run.run_start.where}: privacy.unit is null)"


def _undeclared_privacy(run: Run) -> Finding | None:
    """Checks 2 and 5 may say "not applicable" only for a run that declares itself non-private:
    a missing declaration must not read as one."""
    start = run.run_start
    if start is None:
        return Finding(LEDGER_FILE, "no run_start entry: cannot tell whether the run was private")
    if not isinstance(start.entry.get("privacy"), dict):
        return Finding(start.where, "run_start has no privacy block: cannot tell whether the run was private")
    return None


def _participants(run: Run) -> set[int]:
    """Every client that trained or contributed in some round."""
    clients = {line.field("client", int) for line in run.entries("dp_round")}
    for line in run.entries("round"):
        clients.update(included(line))
    return clients


# -- 1. chain -----------------------------------------------------------------------------


@register(1, "chain", "the ledger's hash chain is intact and complete")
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
        findings += _completeness(run.ledger.lines)
    if findings:
        return Verdict.fail(findings + ([crash] if crash else []))
    reason = (
        f"{status.verified} entries, seq 0..{status.verified - 1}, every link and hash verifies, "
        f"run_start to run_end; head {status.head}"
    )
    return Verdict.ok(reason + (f"; {crash}" if crash else ""))


def _completeness(lines: tuple[LedgerLine, ...]) -> list[Finding]:
    """An intact chain can still be a cut-short one: it must open and close the run."""
    if not lines:
        return [Finding(LEDGER_FILE, "empty: no entry was ever written")]
    findings = []
    if lines[0].kind != "run_start":
        findings.append(Finding(lines[0].where, f"first entry is {lines[0].kind!r}, not run_start"))
    if lines[-1].kind != "run_end":
        findings.append(
            Finding(
                lines[-1].where,
                f"last entry is {lines[-1].kind!r}, not run_end: the run did not finish, or its ledger was cut short",
            )
        )
    return findings


# -- 2. epsilon ---------------------------------------------------------------------------


@register(
    2, "epsilon", "each client's epsilon, recomputed with dp_accounting (PLD), is within target and matches the ledger"
)
def check_epsilon(run: Run) -> Verdict:
    undeclared = _undeclared_privacy(run)
    if undeclared is not None:
        return Verdict.fail([undeclared])
    rounds = run.entries("dp_round")
    if not run.is_private and not rounds:
        return Verdict.ok(_not_private(run))
    by_client, findings = spends_by_client(rounds)
    summaries = []
    for client, spends in by_client.items():
        recomputed = recompute(spends)
        findings += _spend_findings(run, recomputed)
        final = recomputed[-1]
        summaries.append(
            f"client {client}: {final.spend.reported:.3f} reported ({final.spend.accountant}) vs "
            f"{final.reference:.3f} {final.reference_name}"
            + ("" if final.reference_name == "PLD" else f" ({final.pld:.3f} PLD)")
            + f" at delta {final.spend.delta:g}"
        )
    findings += _unaccounted_uploads(run, by_client)
    if not by_client and not findings:
        findings.append(Finding(LEDGER_FILE, "a private run with no dp_round entry"))
    targets = sorted({spend.target for spends in by_client.values() for spend in spends})
    return Verdict.from_findings(
        findings,
        f"{'; '.join(summaries)}; all within target {', '.join(map(str, targets))} "
        f"(match tolerance max({REL_TOL:.0%}, {ABS_TOL}), target slack {TARGET_SLACK:.1%})",
    )


def _spend_findings(run: Run, recomputed: tuple[Recomputed, ...]) -> list[Finding]:
    findings = []
    steps_so_far = 0
    for result in recomputed:
        spend = result.spend
        label = f"client {spend.client} round {spend.round}"
        steps_so_far += 0 if spend.skipped else spend.steps
        if spend.total_steps != steps_so_far:
            findings.append(
                Finding(
                    spend.where, f"{label}: total_steps {spend.total_steps}, but the steps so far sum to {steps_so_far}"
                )
            )
        for name, value in (("target_epsilon", spend.target), ("delta", spend.delta)):
            declared = run.privacy.get(name)
            if declared is not None and value != declared:
                findings.append(Finding(spend.where, f"{label}: {name} {value} differs from run_start's {declared}"))
        # A skipped round spends nothing; the epsilon it records is not a new claim.
        if not spend.skipped and not result.matches:
            findings.append(
                Finding(
                    spend.where,
                    f"{label}: reported epsilon {spend.reported:.3f} ({spend.accountant}) but {result.reference_name} "
                    f"recomputes {result.reference:.3f} (tolerance {tolerance(result.reference):.3f})",
                )
            )
        if not result.within_target:
            findings.append(
                Finding(spend.where, f"{label}: PLD epsilon {result.pld:.3f} exceeds the target {spend.target}")
            )
    return findings


def _unaccounted_uploads(run: Run, by_client: dict[int, tuple[Spend, ...]]) -> list[Finding]:
    """In a private run, every upload in a released aggregate must come from accounted training."""
    if not run.is_private:
        return []
    trained = {(s.client, s.round) for spends in by_client.values() for s in spends if not s.skipped}
    findings = []
    for line in run.entries("round"):
        number = line.field("round", int)
        for client in included(line):
            if (client, number) not in trained:
                findings.append(
                    Finding(
                        line.where,
                        f"round {number}: client {client} is in the aggregate without a dp_round entry that trained",
                    )
                )
    return findings


# -- 3. projection ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Secret:
    """One client-private vector that must never reach the server."""

    label: str  # e.g. "client 1's projected prototype 3 (clients/1/projection.npz)"
    vector: np.ndarray  # float64, 1-D


@register(
    3, "projection", "projection ran once per client after the last round, and none of its outputs reached the server"
)
def check_projection(run: Run) -> Verdict:
    projections = run.entries("projection")
    rounds = [line.field("round", int) for line in run.entries("round")]
    last_round = max(rounds, default=None)
    findings = _projection_schedule(run, projections, last_round)
    secrets = []
    for line in projections:
        try:
            secrets += _projection_secrets(run, line)
        except AuditDataError as err:
            findings.append(err.finding)
    findings += run.server_view.problems  # a file that cannot be read cannot be cleared
    leaks, searched = _search_server_view(run.server_view.instances, secrets)
    findings += leaks
    return Verdict.from_findings(
        findings,
        f"{len(projections)} clients projected once each after the last round ({last_round}), "
        f"nothing ran after; {len(secrets)} projected vectors absent from {searched}",
    )


def _projection_schedule(run: Run, projections: list[LedgerLine], last_round: int | None) -> list[Finding]:
    findings = []
    by_client: dict[int, list[LedgerLine]] = defaultdict(list)
    for line in projections:
        by_client[line.field("client", int)].append(line)
    for client in sorted(_participants(run) | by_client.keys()):
        lines = by_client.get(client, [])
        if not lines:
            findings.append(Finding(LEDGER_FILE, f"client {client} took part in the run but has no projection entry"))
        for repeat in lines[1:]:
            findings.append(
                Finding(repeat.where, f"client {client}'s projection ran again (first at {lines[0].where})")
            )
    training = run.entries("round", "secagg_instance", "dp_round")
    for line in projections:
        later = next((entry for entry in training if entry.number > line.number), None)
        if later is not None:
            findings.append(
                Finding(
                    later.where,
                    f"{later.kind} entry after the projection at {line.where}: no round may follow projection",
                )
            )
        after = line.field("after_round", int)
        if last_round is not None and after != last_round:
            findings.append(Finding(line.where, f"after_round is {after}, but the last round is {last_round}"))
    return findings


def _projection_secrets(run: Run, line: LedgerLine) -> list[Secret]:
    """The projected prototypes, the chosen segments' windows and their representations."""
    client, relative = line.field("client", int), line.field("file", str)
    arrays = load_projection(run.client_file(relative, line.where), relative)
    named = {
        "projected prototype": "prototypes",
        "segment window": "segment_windows",
        "representation": "representations",
    }
    return [
        Secret(f"client {client}'s {label} {i} ({relative})", np.asarray(row, dtype=np.float64).reshape(-1))
        for label, array in named.items()
        for i, row in enumerate(arrays[array])
    ]


def _search_server_view(instances: Iterable[InstanceView], secrets: list[Secret]) -> tuple[list[Finding], str]:
    findings, files, messages, vectors = [], 0, 0, 0
    for view in instances:
        files += 1
        floats = [("decoded_sum", view.decoded_sum)] if view.decoded_sum is not None else []
        floats += [(f"uploads[{upload.index}].vector", upload.vector) for upload in view.uploads]
        vectors += len(floats)
        messages += len(view.messages)
        for secret in secrets:
            for name, values in floats:
                start = find_run(values, secret.vector)
                if start is not None:
                    stop = start + secret.vector.size
                    findings.append(Finding(f"{view.file}: {name}[{start}:{stop}]", f"equals {secret.label}"))
            for message in view.messages:
                hit = find_bytes(message.raw, secret.vector)
                if hit is not None:
                    offset, dtype = hit
                    findings.append(
                        Finding(
                            view.item("messages", message.index),
                            f"bytes from offset {offset} are {secret.label} as {dtype}",
                        )
                    )
    return findings, f"{files} server-view files ({vectors} float vectors, {messages} messages as bytes)"


# -- 4. masking ---------------------------------------------------------------------------


@register(4, "masking", "the server never held an unmasked individual upload")
def check_masking(run: Run) -> Verdict:
    findings = []
    start = run.run_start
    if start is not None and start.entry.get("secagg") is False:
        findings.append(Finding(start.where, "secure aggregation was off (run_start.secagg is false)"))
    findings += _instances_recorded(run)
    findings += run.server_view.problems
    masked = 0
    for view in run.server_view.instances:
        view_findings, view_masked = _judge_instance(view)
        findings += view_findings
        masked += view_masked
    return Verdict.from_findings(
        findings,
        f"{len(run.server_view.instances)} instances: {masked} masked inputs parsed from their bytes and uniform "
        f"(alpha {ALPHA:g} per test), only sums of two or more clients decoded, "
        "no client's self-mask and mask-key shares both revealed",
    )


def _instances_recorded(run: Run) -> list[Finding]:
    """The ledger and server_view/ must tell the same story about every aggregation."""
    findings = [
        Finding(line.where, "plaintext aggregation: the server held every upload of this instance in the clear")
        for line in run.entries("plaintext_instance")
    ]
    views = run.server_view.by_file()
    rounds_with_instances = set()
    for line in run.entries("secagg_instance"):
        file = f"server_view/{line.field('server_view', str)}"
        if line.entry.get("completed"):
            rounds_with_instances.add(line.field("round", int))
        view = views.get(file)
        if view is None:
            findings.append(
                Finding(line.where, f"names {file}, which is missing or unreadable: that view cannot be checked")
            )
        elif (view.purpose, view.session) != (line.entry.get("purpose"), line.entry.get("session")):
            findings.append(Finding(line.where, f"purpose/session differ from those in {file}"))
    for line in run.entries("round"):
        number = line.field("round", int)
        if included(line) and number not in rounds_with_instances:
            findings.append(
                Finding(
                    line.where,
                    f"round {number} released an aggregate but no completed secure-aggregation instance "
                    "is recorded for it",
                )
            )
    return findings


def _judge_instance(view: InstanceView) -> tuple[list[Finding], int]:
    """Findings for one instance file, and how many masked inputs it held."""
    if view.plaintext:
        senders = sorted({upload.sender for upload in view.uploads})
        return [
            Finding(
                view.file,
                f"plaintext instance: the server held {len(view.uploads)} unmasked uploads (clients {senders})",
            )
        ], 0
    findings, masked = [], 0
    labels: dict[int, int] = {}  # protocol index in the header -> sender label in the file
    revealed_self: set[int] = set()
    revealed_key: set[int] = set()
    for listed in view.messages:
        where = view.item("messages", listed.index)
        try:
            message = decode(listed.raw)
        except MalformedMessage as err:
            # The server held these bytes whoever sent them; nothing shows they were masked.
            findings.append(Finding(where, f"not a valid protocol message ({err}): it cannot be shown to be masked"))
            continue
        problem = _label_mismatch(view, listed, message, labels)
        if problem:
            findings.append(Finding(where, problem))
        if isinstance(message, MaskedInput):
            masked += 1
            verdict = assess(message.vector)
            if not verdict.uniform:
                findings.append(
                    Finding(where, f"MaskedInput from client {listed.sender} does not look masked: {verdict.explain()}")
                )
        elif isinstance(message, UnmaskResponse):
            revealed_self.update(share.peer for share in message.self_mask_shares)
            revealed_key.update(share.peer for share in message.mask_key_shares)
    for peer in sorted(revealed_self & revealed_key):
        findings.append(
            Finding(
                view.file,
                f"the server received both self-mask and mask-key shares of protocol index {peer}: "
                "it could remove all of that client's masks",
            )
        )
    if view.decoded_sum is not None and len(view.included) < 2:
        findings.append(
            Finding(
                f"{view.file}: decoded_sum",
                f"decoded over clients {list(view.included)}: a sum of one is an individual upload",
            )
        )
    return findings, masked


def _label_mismatch(view: InstanceView, listed: ViewMessage, message: Message, labels: dict[int, int]) -> str | None:
    """The file's labels must agree with the parsed header; the sender label may be a client
    id rather than the protocol index, but the correspondence must be one-to-one."""
    if message.session_id.hex() != view.session:
        return f"session {message.session_id.hex()} in the header, {view.session} in the file"
    # The type may be labelled by its class name (MaskedInput) or its wire name (MASKED_INPUT).
    names = (type(message).__name__, type(message).TYPE.name)
    if listed.type_name not in names or listed.stage != message.STAGE.label:
        return f"header says {names[0]} at {message.STAGE.label}, the file says {listed.type_name} at {listed.stage}"
    known = labels.setdefault(message.sender, listed.sender)
    if known != listed.sender or list(labels.values()).count(listed.sender) > 1:
        return f"sender {listed.sender} in the file does not match protocol index {message.sender} one-to-one"
    return None


# -- 5. decomposability self-test ---------------------------------------------------------


@register(5, "selftest", "the DP-mode decomposability self-test passed at start-up")
def check_selftest(run: Run) -> Verdict:
    undeclared = _undeclared_privacy(run)
    if undeclared is not None:
        return Verdict.fail([undeclared])
    if not run.is_private:
        return Verdict.ok(_not_private(run))
    tests = run.entries("decomposability_selftest")
    if not tests:
        return Verdict.fail([Finding(LEDGER_FILE, "a private run with no decomposability_selftest entry")])
    first_training = next(iter(run.entries("dp_round", "round")), None)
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


def _selftest_summary(entry: dict) -> str:
    sizes = entry.get("companion_sizes", [])
    controls = entry.get("controls_detected", {})
    return (
        f"relative change {entry.get('relative_change')} (tolerance {entry.get('tolerance')}) between batches "
        f"of {' and '.join(str(s) for s in sizes)} companions; coupled controls caught: "
        f"{sum(bool(v) for v in controls.values())} of {len(controls)}"
    )


def format_line(result: CheckResult) -> str:
    """One line per check, as ``fedskill-secure audit`` prints it."""
    return f"{'PASS' if result.passed else 'FAIL'}  {result.number} {result.name:<10}  {result.verdict.reason}"
