"""Check 3: projection ran once per client after the last round, and none of its outputs
(projected prototypes, chosen segments' windows, representations) reached the server; nor
did any segment or representation an explanation shows (``explain`` runs at a site after
the run and records each explanation's data in the ledger's ``explanation`` entries).

A run whose model has no prototypes (run_start's ``model.kind``, ``MODEL_KINDS_WITH_PROTOTYPES``)
has no projection: the check is not applicable to it, and says so, as long as the ledger
records no projection and no explanation (either would be a finding)."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from ..findings import AuditDataError, Finding, Verdict
from ..ledger import LedgerEntry
from ..matching import Needles
from ..run_dir import Run, included, load_arrays, load_projection
from ..schema import EXPLANATION_ARRAYS, LEDGER_FILE, LedgerKind
from ..server_view import InstanceView


@dataclass(frozen=True, eq=False)
class Secret:
    """One client-private vector that must never reach the server."""

    label: str  # e.g. "client 1's projected prototype 3 (clients/1/projection.npz)"
    vector: np.ndarray  # float64, 1-D


def check_projection(run: Run) -> Verdict:
    projections = run.entries(LedgerKind.PROJECTION)
    explanations = run.entries(LedgerKind.EXPLANATION)
    if not run.has_prototypes and not projections and not explanations:
        return Verdict.ok(
            f"not applicable: the run's model ({run.model_kind}, model.kind in {LedgerKind.RUN_START}'s config) has no "
            "prototypes, so no client projected anything and there are no projected vectors to search for"
        )
    rounds = [line.field("round", int) for line in run.entries(LedgerKind.ROUND)]
    last_round = max(rounds, default=None)
    if run.has_prototypes:
        findings = _projection_schedule(run, projections, last_round)
    else:
        findings = [
            Finding(line.where, f"a projection, but the run's model ({run.model_kind}) has no prototypes")
            for line in projections
        ]
    findings += _explanation_schedule(run, projections)
    secrets = []
    for line in projections:
        try:
            secrets += _projection_secrets(run, line)
        except AuditDataError as err:
            findings.append(err.finding)
    explained = 0
    for line in explanations:
        try:
            shown = _explanation_secrets(run, line)
        except AuditDataError as err:
            findings.append(err.finding)
            continue
        secrets += shown
        explained += len(shown)
    findings += run.server_view.problems  # a file that cannot be read cannot be cleared
    leaks, searched = _search_server_view(run.server_view.instances, secrets)
    findings += leaks
    shown_vectors = f" and {explained} vectors of {len(explanations)} explanations" if explanations else ""
    return Verdict.from_findings(
        findings,
        f"{len(projections)} clients projected once each after the last round ({last_round}), "
        f"nothing ran after; {len(secrets) - explained} projected vectors{shown_vectors} absent from {searched}",
    )


def _participants(run: Run) -> set[int]:
    """Every client that trained or contributed in some round."""
    clients = {line.field("client", int) for line in run.entries(LedgerKind.DP_ROUND)}
    for line in run.entries(LedgerKind.ROUND):
        clients.update(included(line))
    return clients


def _projection_schedule(run: Run, projections: list[LedgerEntry], last_round: int | None) -> list[Finding]:
    findings = []
    by_client: dict[int, list[LedgerEntry]] = defaultdict(list)
    for line in projections:
        by_client[line.field("client", int)].append(line)
    for client in sorted(_participants(run) | by_client.keys()):
        lines = by_client.get(client, [])
        if not lines:
            findings.append(
                Finding(LEDGER_FILE, f"client {client} took part in the run but has no {LedgerKind.PROJECTION} entry")
            )
        for repeat in lines[1:]:
            findings.append(
                Finding(repeat.where, f"client {client}'s projection ran again (first at {lines[0].where})")
            )
    training = run.entries(LedgerKind.ROUND, LedgerKind.SECAGG_INSTANCE, LedgerKind.DP_ROUND)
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


def _explanation_schedule(run: Run, projections: list[LedgerEntry]) -> list[Finding]:
    """An explanation reads a finished run: it follows run_end and its client's projection."""
    findings = []
    ends = run.entries(LedgerKind.RUN_END)
    projected = {line.field("client", int): line for line in projections}
    for line in run.entries(LedgerKind.EXPLANATION):
        client = line.field("client", int)
        if not ends or line.number < ends[0].number:
            findings.append(Finding(line.where, f"explanation of client {client} before {LedgerKind.RUN_END}"))
        if client not in projected:
            findings.append(Finding(line.where, f"explanation of client {client}, which has no projection"))
    return findings


def _projection_secrets(run: Run, line: LedgerEntry) -> list[Secret]:
    """The projected prototypes, the chosen segments' windows and their representations."""
    client, relative = line.field("client", int), line.field("file", str)
    arrays = load_projection(run.client_file(relative, line.where), relative)
    named = {
        "projected prototype": "prototypes",
        "segment window": "segment_windows",
        "representation": "representations",
    }
    return _secrets(arrays, named, f"client {client}'s", relative)


def _explanation_secrets(run: Run, line: LedgerEntry) -> list[Secret]:
    """Every segment window and representation the explanation shows."""
    client, relative = line.field("client", int), line.field("file", str)
    arrays = load_arrays(run.client_file(relative, line.where), relative, EXPLANATION_ARRAYS, "explanation")
    named = {"segment window": "segment_windows", "representation": "representations"}
    return _secrets(arrays, named, f"client {client}'s explanation", relative)


def _secrets(arrays: dict[str, np.ndarray], named: dict[str, str], owner: str, relative: str) -> list[Secret]:
    return [
        Secret(f"{owner} {label} {i} ({relative})", np.asarray(row, dtype=np.float64).reshape(-1))
        for label, array in named.items()
        for i, row in enumerate(arrays[array])
    ]


def _search_server_view(instances: Iterable[InstanceView], secrets: list[Secret]) -> tuple[list[Finding], str]:
    needles = Needles([secret.vector for secret in secrets])
    findings, files, messages, vectors = [], 0, 0, 0
    for view in instances:
        files += 1
        floats = [("decoded_sum", view.decoded_sum)] if view.decoded_sum is not None else []
        floats += [(f"uploads[{upload.index}].vector", upload.vector) for upload in view.uploads]
        vectors += len(floats)
        messages += len(view.messages)
        runs = [(name, needles.find_runs(values)) for name, values in floats]
        in_bytes = [(message, needles.find_bytes(message.raw)) for message in view.messages]
        for i, secret in enumerate(secrets):  # each secret's findings together, as a reader follows one
            for name, found in runs:
                if i in found:
                    start = found[i]
                    findings.append(
                        Finding(f"{view.file}: {name}[{start}:{start + secret.vector.size}]", f"equals {secret.label}")
                    )
            for message, hits in in_bytes:
                if i in hits:
                    offset, dtype = hits[i]
                    findings.append(
                        Finding(
                            view.item("messages", message.index),
                            f"bytes from offset {offset} are {secret.label} as {dtype}",
                        )
                    )
    return findings, f"{files} server-view files ({vectors} float vectors, {messages} messages as bytes)"
