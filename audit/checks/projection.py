"""Check 3: projection ran once per client after the last round, and none of its outputs
(projected prototypes, chosen segments' windows, representations) reached the server; nor
did any segment or representation an explanation shows (``explain`` runs at a site after
the run and records each explanation's data in the ledger's ``explanation`` entries).

A run whose model has no prototypes (run_start's ``model.kind``, ``MODEL_KINDS_WITH_PROTOTYPES``)
has no projection: the check is not applicable to it, and says so, as long as the ledger
records no projection and no explanation (either would be a finding).

Projections and explanations are the site's (its ledger, its files); the rounds are the
server's. In a deployed federation the server's directory holds nothing but the server's,
so every file in it is searched too, byte for byte (``Run.server_files``): a checkpoint or a
file the server wrote is as much a leak as a message it received."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from ..findings import AuditDataError, Finding, Verdict
from ..ledger import LedgerEntry
from ..matching import Needles
from ..run_dir import Party, Run, included, load_arrays, load_projection
from ..schema import EXPLANATION_ARRAYS, LedgerKind
from ..server_view import InstanceView


@dataclass(frozen=True, eq=False)
class Secret:
    """One client-private vector that must never reach the server."""

    label: str  # e.g. "client 1's projected prototype 3 (clients/1/projection.npz)"
    vector: np.ndarray  # float64, 1-D


def check_projection(run: Run) -> Verdict:
    site = run.audited_site()
    projections = site.entries(LedgerKind.PROJECTION)
    explanations = site.entries(LedgerKind.EXPLANATION)
    if not site.has_prototypes and not projections and not explanations:
        return Verdict.ok(
            f"not applicable: the run's model ({site.model_kind}, model.kind in {LedgerKind.RUN_START}'s config) "
            "has no prototypes, so no client projected anything and there are no projected vectors to search for"
        )
    rounds = [line.field("round", int) for line in run.server.entries(LedgerKind.ROUND)]
    last_round = max(rounds, default=None)
    if site.has_prototypes:
        findings = _projection_schedule(run, site, projections, last_round)
    else:
        findings = [
            Finding(line.where, f"a projection, but the run's model ({site.model_kind}) has no prototypes")
            for line in projections
        ]
    findings += _explanation_schedule(site, projections)
    secrets = []
    for line in projections:
        try:
            secrets += _projection_secrets(site, line)
        except AuditDataError as err:
            findings.append(err.finding)
    explained = 0
    for line in explanations:
        try:
            shown = _explanation_secrets(site, line)
        except AuditDataError as err:
            findings.append(err.finding)
            continue
        secrets += shown
        explained += len(shown)
    findings += run.server_view.problems  # a file that cannot be read cannot be cleared
    needles = Needles([secret.vector for secret in secrets])
    leaks, searched = _search_server_view(run.server_view.instances, secrets, needles)
    findings += leaks
    files = run.server_files()
    if files:
        findings += _search_server_files(run.server, files, secrets, needles)
        searched += f" and every file of the server's directory ({len(files)}, as bytes)"
    shown_vectors = f" and {explained} vectors of {len(explanations)} explanations" if explanations else ""
    return Verdict.from_findings(
        findings,
        f"{len(projections)} clients projected once each after the last round ({last_round}), "
        f"nothing ran after; {len(secrets) - explained} projected vectors{shown_vectors} absent from {searched}",
    )


def _participants(run: Run, site: Party) -> set[int]:
    """Every client the site speaks for that trained or contributed in some round."""
    clients = {line.field("client", int) for line in site.entries(LedgerKind.DP_ROUND)}
    for line in run.server.entries(LedgerKind.ROUND):
        clients.update(filter(run.covers, included(line)))
    return clients


def _projection_schedule(
    run: Run, site: Party, projections: list[LedgerEntry], last_round: int | None
) -> list[Finding]:
    findings = []
    by_client: dict[int, list[LedgerEntry]] = defaultdict(list)
    for line in projections:
        by_client[line.field("client", int)].append(line)
    if not run.simulation and not projections and last_round is not None:
        # A site's own entries are what name its client id; without a projection (and, in a
        # non-private run, without dp_round entries) it names none, and is a participant the
        # loop below cannot see.
        findings.append(
            Finding(site.ledger_file, f"no {LedgerKind.PROJECTION} entry, but the run's model has prototypes")
        )
    for client in sorted(_participants(run, site) | by_client.keys()):
        lines = by_client.get(client, [])
        if not lines:
            findings.append(
                Finding(
                    site.ledger_file, f"client {client} took part in the run but has no {LedgerKind.PROJECTION} entry"
                )
            )
        for repeat in lines[1:]:
            findings.append(
                Finding(repeat.where, f"client {client}'s projection ran again (first at {lines[0].where})")
            )
    # Line numbers order entries of one ledger only: the site's training entries (all of them
    # in a simulation) must not follow its projection; the server's rounds, by after_round.
    training = site.entries(LedgerKind.ROUND, LedgerKind.SECAGG_INSTANCE, LedgerKind.DP_ROUND)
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


def _explanation_schedule(site: Party, projections: list[LedgerEntry]) -> list[Finding]:
    """An explanation reads a finished run: it follows run_end and its client's projection."""
    findings = []
    ends = site.entries(LedgerKind.RUN_END)
    projected = {line.field("client", int): line for line in projections}
    for line in site.entries(LedgerKind.EXPLANATION):
        client = line.field("client", int)
        if not ends or line.number < ends[0].number:
            findings.append(Finding(line.where, f"explanation of client {client} before {LedgerKind.RUN_END}"))
        if client not in projected:
            findings.append(Finding(line.where, f"explanation of client {client}, which has no projection"))
    return findings


def _projection_secrets(site: Party, line: LedgerEntry) -> list[Secret]:
    """The projected prototypes, the chosen segments' windows and their representations."""
    client, relative = line.field("client", int), line.field("file", str)
    arrays = load_projection(site.file(relative, line.where), site.location(relative))
    named = {
        "projected prototype": "prototypes",
        "segment window": "segment_windows",
        "representation": "representations",
    }
    return _secrets(arrays, named, f"client {client}'s", site.location(relative))


def _explanation_secrets(site: Party, line: LedgerEntry) -> list[Secret]:
    """Every segment window and representation the explanation shows."""
    client, relative = line.field("client", int), line.field("file", str)
    where = site.location(relative)
    arrays = load_arrays(site.file(relative, line.where), where, EXPLANATION_ARRAYS, "explanation")
    named = {"segment window": "segment_windows", "representation": "representations"}
    return _secrets(arrays, named, f"client {client}'s explanation", where)


def _secrets(arrays: dict[str, np.ndarray], named: dict[str, str], owner: str, relative: str) -> list[Secret]:
    return [
        Secret(f"{owner} {label} {i} ({relative})", np.asarray(row, dtype=np.float64).reshape(-1))
        for label, array in named.items()
        for i, row in enumerate(arrays[array])
    ]


def _search_server_view(
    instances: Iterable[InstanceView], secrets: list[Secret], needles: Needles
) -> tuple[list[Finding], str]:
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


def _search_server_files(
    server: Party, files: tuple[Path, ...], secrets: list[Secret], needles: Needles
) -> list[Finding]:
    """Every file as raw bytes: a checkpoint stores its tensors' bytes as they are, and so
    would anything else the server wrote down."""
    findings = []
    for path in files:
        where = server.location(path.relative_to(server.path).as_posix())
        try:
            payload = path.read_bytes()
        except OSError as err:
            findings.append(Finding(where, f"cannot be read ({err.strerror}): it cannot be cleared"))
            continue
        hits = needles.find_bytes(payload)
        for i, secret in enumerate(secrets):
            if i in hits:
                offset, dtype = hits[i]
                findings.append(Finding(where, f"bytes from offset {offset} are {secret.label} as {dtype}"))
    return findings
