"""The run directory's contract: every file a run writes and every ledger entry's fields.

The trainer (``fedskill``) writes a run directory and the audit (``audit``) reads it; both
take every file name and ledger kind from here, and no other module spells one
(``tests/audit/test_schema.py``). ``docs/audit.md`` ("The run directory") describes the
layout and each entry.

Ledger entries: every entry is ``ENVELOPE_FIELDS`` (written by ``audit.ledger``) plus
exactly the fields of its kind's record (:data:`RECORDS`). The writer refuses an entry
whose fields differ (:func:`entry_problem`); the audit reports one (check 1). The
``dp_round`` record is ``privacy.dp.record.DPRoundRecord``: the DP layer builds it and
must not import ``audit``, so this module imports it, with the privacy unit and adjacency
enums beside it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from privacy.dp.record import Adjacency as Adjacency  # re-exported, as the schema's enums
from privacy.dp.record import DPRoundRecord
from privacy.dp.record import PrivacyUnit as PrivacyUnit

# -- paths --------------------------------------------------------------------------------

CONFIG_FILE = "config.yaml"  # the resolved configuration, written before anything else
METRICS_FILE = "metrics.json"  # final metrics (shape in README.md)
DATA_FILE = "data.json"  # the data's names: features, and action ids to their labels (fedskill.train)
METRICS_TABLE_FILE = "metrics_table.txt"  # every client's rows of the end-of-run table, above 10 clients
LEDGER_FILE = "ledger.jsonl"  # the hash-chained privacy ledger (audit.ledger)
SERVER_VIEW_DIR = "server_view"  # everything the server received, one JSON file per aggregation
SERVER_VIEW_GLOB = "*.json"
CHECKPOINTS_DIR = "checkpoints"  # the server's state after each completed round (tensors only); each site has its own
CHECKPOINT_GLOB = "round_*.pt"
DAMAGED_SUFFIX = ".damaged"  # a damaged checkpoint moved aside on resume; CHECKPOINT_GLOB no longer matches it
DP_AUDIT_FILE = "dp_audit.json"  # the empirical DP audit's result (benchmarks/dp_audit.py)
CLIENTS_DIR = "clients"  # clients/<id>/: client-private files, never sent to the server

# In each client's directory:
PROJECTION_FILE = "projection.npz"  # the projection outputs (audit.run_dir.PROJECTION_ARRAYS)
PROTOTYPES_PLOT_FILE = "prototypes.png"  # the projected prototypes, drawn
ACCOUNTANT_FILE = "accountant.json"  # a DP client's accountant state, for resuming
SECAGG_PARTICIPATION_FILE = "secagg_participation.json"  # privacy.secagg.ParticipationLog
TRAINING_CURVES_FILE = "training_curves.jsonl"  # the site's loss terms and validation metrics, per round
EXPLANATIONS_DIR = "explanations"  # what `explain` writes: the data shown (.npz) and, by default, the page
EXPLANATION_ARRAYS = ("segment_windows", "representations")  # every segment and representation a page shows


def client_file(client: int | str, name: str) -> str:
    """``clients/<id>/<name>``: a client's file, relative to the run directory (``client`` may
    be a placeholder such as "<id>", for prose)."""
    return f"{CLIENTS_DIR}/{client}/{name}"


def explanation_file(client: int | str, number: int, suffix: str) -> str:
    """``clients/<id>/explanations/NNNN<suffix>``: the client's explanation ``number`` (from 1),
    its data (".npz"), its page (".html") or its folder of PNGs ("")."""
    return client_file(client, f"{EXPLANATIONS_DIR}/{number:04d}{suffix}")


def server_view_name(instance: int) -> str:
    """The file name of an aggregation instance's server view, as ``server_view`` fields hold it."""
    return f"{instance:06d}.json"


def server_view_file(name: str) -> str:
    """``server_view/<name>``, relative to the run directory."""
    return f"{SERVER_VIEW_DIR}/{name}"


def checkpoint_name(rounds_done: int) -> str:
    """The checkpoint after ``rounds_done`` rounds, in ``CHECKPOINTS_DIR`` (matches ``CHECKPOINT_GLOB``)."""
    return f"round_{rounds_done:04d}.pt"


def site_checkpoint_file(client: int | str, rounds_done: int) -> str:
    """``clients/<id>/checkpoints/round_NNNN.pt``: the site's own state (its prototypes) after
    ``rounds_done`` rounds, relative to the run directory."""
    return client_file(client, f"{CHECKPOINTS_DIR}/{checkpoint_name(rounds_done)}")


# -- the model ----------------------------------------------------------------------------

# The run's model, ``model.kind`` in its configuration (run_start's ``config``): the kinds
# with prototypes, which every client projects after the last round (a ``projection``
# entry, PROJECTION_FILE, PROTOTYPES_PLOT_FILE; check 3). The others (the baselines bc and
# convbc) have no prototypes, so their runs project nothing. ``fedskill.model.MODEL_KINDS``
# says the same of each kind (a test keeps the two equal).
MODEL_KINDS_WITH_PROTOTYPES = ("fedskill",)
DEFAULT_MODEL_KIND = "fedskill"  # a configuration without model.kind predates the key


# -- ledger entries -----------------------------------------------------------------------

ENVELOPE_FIELDS = ("seq", "kind", "time", "prev", "hash")  # on every entry, written by the ledger itself


class LedgerKind(StrEnum):
    RUN_START = "run_start"
    DECOMPOSABILITY_SELFTEST = "decomposability_selftest"
    DP_ROUND = "dp_round"
    SECAGG_INSTANCE = "secagg_instance"
    PLAINTEXT_INSTANCE = "plaintext_instance"
    ROUND = "round"
    PROJECTION = "projection"
    RUN_END = "run_end"
    EXPLANATION = "explanation"


# Entries a site may append after run_end: reading the finished run, never training.
AFTER_RUN_KINDS = (LedgerKind.EXPLANATION,)


class PartyRole(StrEnum):
    """Whose ledger it is. A simulation's one ledger holds every party's entries; in a
    deployed federation the server and each site keep their own (``docs/audit.md``)."""

    SIMULATION = "simulation"
    SERVER = "server"
    SITE = "site"


# The kinds each party's ledger may hold: check 1 reports any other, since the other checks
# read each kind from the party that writes it and would never see it. Both open and close
# their run; a site's entries name its client id (SITE_CLIENT_KINDS), the server's never do.
SITE_CLIENT_KINDS = (LedgerKind.DP_ROUND, LedgerKind.PROJECTION, LedgerKind.EXPLANATION)
PARTY_KINDS: dict[PartyRole, tuple[LedgerKind, ...]] = {
    PartyRole.SIMULATION: tuple(LedgerKind),
    PartyRole.SERVER: (
        LedgerKind.RUN_START,
        LedgerKind.SECAGG_INSTANCE,
        LedgerKind.PLAINTEXT_INSTANCE,
        LedgerKind.ROUND,
        LedgerKind.RUN_END,
    ),
    PartyRole.SITE: (LedgerKind.RUN_START, LedgerKind.DECOMPOSABILITY_SELFTEST, *SITE_CLIENT_KINDS, LedgerKind.RUN_END),
}


@dataclass(frozen=True)
class RunStartRecord:
    """The run's start: its envelope ``time`` is when the run began."""

    config: dict[str, Any]  # the resolved configuration, as in config.yaml
    secagg: bool  # False: plaintext aggregation (--no-secagg)
    # {unit (a PrivacyUnit), adjacency, target_epsilon, delta, accountant, public_units}, every
    # value null in a non-private run; public_units is each site's declared size
    privacy: dict[str, Any]
    software_version: str | None  # the installed fedskill-secure distribution's version
    git_commit: str | None  # HEAD of the checkout the trainer ran from; null when not a git checkout


@dataclass(frozen=True)
class DecomposabilitySelftestRecord:
    """DP mode, before training (fedskill/dp_selftest.py); no unit index or gradient value."""

    passed: bool
    relative_change: float
    tolerance: float
    companion_sizes: list[int]
    units_compared: int
    controls_detected: dict[str, bool]  # coupled negative control -> caught


# Every ``round`` field below, and ``after_round``, is the round's number as people count
# it: 1 for the first round, R for the last (the trainer counts from 0 internally). Check 1
# refuses a number below 1 or one that goes back.
ROUND_NUMBER_FIELDS = ("round", "after_round")


@dataclass(frozen=True)
class SecAggInstanceRecord:
    round: int
    purpose: str  # e.g. "round3/weights" (round 3's weights)
    session: str  # hex
    participants: dict[str, list[int]]  # stage -> clients whose message the server accepted
    dropouts: dict[str, list[int]]  # stage -> clients missing by then
    threshold: int
    graph: str  # "complete" or "sparse"
    bits: int
    clip: float
    frac_bits: int
    clip_events: int | None  # None: a deployment's sites count them, each in its own log
    included: list[int]  # clients whose inputs are in the decoded sum
    completed: bool
    error: str | None
    server_view: str  # server_view_name(instance)


@dataclass(frozen=True)
class PlaintextInstanceRecord:
    """An aggregation of a --no-secagg run: the server held every upload in the clear."""

    round: int
    purpose: str
    included: list[int]
    server_view: str  # server_view_name(instance)


@dataclass(frozen=True)
class RoundRecord:
    round: int
    included: list[int]  # clients whose uploads are in the released aggregate ([] if skipped)
    skipped: bool  # the round aborted and released nothing
    reason: str | None  # why it was skipped


@dataclass(frozen=True)
class ProjectionRecord:
    """Only the size goes into the ledger; the outputs stay in the client's directory."""

    client: int
    n_prototypes: int
    after_round: int  # the last round's number
    file: str  # client_file(client, PROJECTION_FILE)


@dataclass(frozen=True)
class RunEndRecord:
    rounds_done: int


@dataclass(frozen=True)
class ExplanationRecord:
    """``fedskill-secure explain`` ran at a site: what it produced, never what it shows. The
    data file holds every segment and representation the output shows (``EXPLANATION_ARRAYS``),
    so that check 3 can search the server's view for them."""

    client: int
    # The trajectory explained step by step: the id the user gave (``--trajectory``, the site's
    # own numbering), or None when the default rule chose it. That rule picks from the site's
    # data, so its pick is never recorded: None says only that it was the default.
    trajectory: int | None
    parts: list[str]  # the parts of the output, in order
    format: str  # "html" (one page) or "png" (a folder of figures)
    file: str  # explanation_file(client, n, ".npz"), relative to the run directory
    output: str  # where the page or the figures were written, relative to the run directory (in EXPLANATIONS_DIR)


LedgerRecord = (
    RunStartRecord
    | DecomposabilitySelftestRecord
    | DPRoundRecord
    | SecAggInstanceRecord
    | PlaintextInstanceRecord
    | RoundRecord
    | ProjectionRecord
    | RunEndRecord
    | ExplanationRecord
)

RECORDS: dict[LedgerKind, type[LedgerRecord]] = {
    LedgerKind.RUN_START: RunStartRecord,
    LedgerKind.DECOMPOSABILITY_SELFTEST: DecomposabilitySelftestRecord,
    LedgerKind.DP_ROUND: DPRoundRecord,
    LedgerKind.SECAGG_INSTANCE: SecAggInstanceRecord,
    LedgerKind.PLAINTEXT_INSTANCE: PlaintextInstanceRecord,
    LedgerKind.ROUND: RoundRecord,
    LedgerKind.PROJECTION: ProjectionRecord,
    LedgerKind.RUN_END: RunEndRecord,
    LedgerKind.EXPLANATION: ExplanationRecord,
}
_KIND_OF: dict[type[LedgerRecord], LedgerKind] = {record: kind for kind, record in RECORDS.items()}


def kind_of(record: LedgerRecord) -> LedgerKind:
    return _KIND_OF[type(record)]


def entry_problem(kind: Any, fields: Iterable[str]) -> str | None:
    """Why an entry of ``kind`` with these fields (envelope excluded) is not a record of its
    kind, or None if it is one: the writer refuses such an entry, the audit reports it."""
    if not isinstance(kind, str) or kind not in RECORDS:
        return f"kind {kind!r} is not a ledger kind (one of {', '.join(LedgerKind)})"
    record = RECORDS[LedgerKind(kind)]
    expected = {field.name for field in dataclasses.fields(record)}
    given = set(fields)
    missing, unexpected = sorted(expected - given), sorted(given - expected)
    if not missing and not unexpected:
        return None
    problems = [f"{label} {names}" for label, names in (("missing", missing), ("unexpected", unexpected)) if names]
    return f"{kind} entry does not have the fields of {record.__name__}: {'; '.join(problems)}"
