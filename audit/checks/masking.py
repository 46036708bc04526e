"""Check 4: the server never held an unmasked individual upload.

Every message in the server's view is parsed from its raw bytes; every masked input must
look uniform (``audit.uniformity``); only sums of two or more clients may be decoded; no
client's self-mask and mask-key shares may both be revealed; and the ledger and the
server's view must tell the same story about every aggregation.

All of that is the server's directory. A deployed site's audit adds its own inputs: every
sum the server decoded over it holds a masked input labelled with its id, so the judgement
of the masked inputs covered the site's. Only a deployed site's audit checks this.
"""

from __future__ import annotations

from privacy.secagg.errors import MalformedMessage, ParticipationLogError
from privacy.secagg.messages import MaskedInput, Message, UnmaskResponse, decode
from privacy.secagg.participation import ParticipationLog

from ..findings import Finding, Verdict
from ..run_dir import Run, included
from ..schema import SECAGG_PARTICIPATION_FILE, LedgerKind, server_view_file
from ..server_view import InstanceView, ViewMessage
from ..uniformity import ALPHA, assess


def check_masking(run: Run) -> Verdict:
    findings = []
    start = run.server.run_start
    if start is not None and start.entry.get("secagg") is False:
        findings.append(Finding(start.where, f"secure aggregation was off ({LedgerKind.RUN_START}.secagg is false)"))
    findings += _instances_recorded(run)
    findings += run.server_view.problems
    masked = 0
    for view in run.server_view.instances:
        view_findings, view_masked = _judge_instance(view)
        findings += view_findings
        masked += view_masked
    own = ""
    if run.site is not None and not run.simulation:
        site_findings, site_masked = _site_inputs(run)
        findings += site_findings + _participation(run)
        ids = ", ".join(map(str, sorted(run.site.clients))) or "none named in its ledger"
        own = f" ({site_masked} of them the site's, client {ids})"
    return Verdict.from_findings(
        findings,
        f"{len(run.server_view.instances)} instances: {masked} masked inputs{own} parsed from their bytes and uniform "
        f"(alpha {ALPHA:g} per test), only sums of two or more clients decoded, "
        "no client's self-mask and mask-key shares both revealed",
    )


def _participation(run: Run) -> list[Finding]:
    """A deployed site's participation log against the server's view: every sum the site
    helped unmask is one the server published, and no purpose was decoded for two survivor
    sets (the difference of the two sums would reveal uploads)."""
    site = run.audited_site()
    where = site.location(SECAGG_PARTICIPATION_FILE)
    try:
        unmasked = ParticipationLog(site.path / SECAGG_PARTICIPATION_FILE).purposes()
    except ParticipationLogError as error:
        return [Finding(where, str(error))]
    decoded: dict[str, dict[tuple[int, ...], str]] = {}  # purpose -> survivor set -> the first file holding it
    for view in run.server_view.instances:
        if not view.plaintext and view.decoded_sum is not None:
            decoded.setdefault(view.purpose, {}).setdefault(tuple(view.included), view.file)
    findings = [
        Finding(
            where,
            f"the site helped unmask {purpose} for clients {list(survivors)}; no sum in the server's view",
        )
        for purpose, survivors in sorted(unmasked.items())
        if survivors not in decoded.get(purpose, {})
    ]
    for purpose, sets in sorted(decoded.items()):
        if len(sets) > 1:
            files = ", ".join(sets.values())
            findings.append(
                Finding(files, f"{purpose} was decoded for {len(sets)} survivor sets; their difference reveals uploads")
            )
    return findings


def _site_inputs(run: Run) -> tuple[list[Finding], int]:
    """Findings for sums decoded over one of the site's clients without its masked input in
    the view (its input then reached the server in some form nobody judged), and how many
    of its masked inputs the view holds. A plaintext instance is already a finding."""
    names = (MaskedInput.__name__, MaskedInput.TYPE.name)
    findings, masked = [], 0
    for view in run.server_view.instances:
        if view.plaintext:
            continue
        for client in filter(run.covers, view.included):
            own = [m for m in view.messages if m.sender == client and m.type_name in names]
            masked += len(own)
            if not own:
                findings.append(
                    Finding(
                        f"{view.file}: included",
                        f"the sum was decoded over client {client}, but the view holds no masked input from it: "
                        "how its input reached the server cannot be checked",
                    )
                )
    return findings, masked


def _instances_recorded(run: Run) -> list[Finding]:
    """The ledger and server_view/ must tell the same story about every aggregation."""
    findings = [
        Finding(line.where, "plaintext aggregation: the server held every upload of this instance in the clear")
        for line in run.server.entries(LedgerKind.PLAINTEXT_INSTANCE)
    ]
    views = run.server_view.by_file()
    rounds_with_instances = set()
    for line in run.server.entries(LedgerKind.SECAGG_INSTANCE):
        file = run.server.location(server_view_file(line.field("server_view", str)))
        if line.entry.get("completed"):
            rounds_with_instances.add(line.field("round", int))
        view = views.get(file)
        if view is None:
            findings.append(
                Finding(line.where, f"names {file}, which is missing or unreadable: that view cannot be checked")
            )
        elif (view.purpose, view.session) != (line.entry.get("purpose"), line.entry.get("session")):
            findings.append(Finding(line.where, f"purpose/session differ from those in {file}"))
    for line in run.server.entries(LedgerKind.ROUND):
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
    labels: dict[int, int | None] = {}  # protocol index in the header -> sender label in the file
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


def _label_mismatch(
    view: InstanceView, listed: ViewMessage, message: Message, labels: dict[int, int | None]
) -> str | None:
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
