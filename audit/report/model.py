"""What a privacy-budget report says: the facts, as frozen data (``--format json`` is this, serialized)."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass


@dataclass(frozen=True)
class EpsilonPoint:
    round: int  # the round's number, from 1
    reported: float
    recomputed_pld: float


@dataclass(frozen=True)
class ClientBudget:
    client: int
    # rounds whose released aggregate includes this client's upload (None: a round entry that
    # lacks its number, which check 1 reports)
    rounds: tuple[int | None, ...]
    public_units: int | None = None  # the site's declared size (dp.public_units), not its true count
    # distinct training segments its projection became, which its prototypes.png draws (None:
    # no readable projection file, which check 3 reports)
    projected_segments: int | None = None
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
    federation_size: int | None  # n: the clients of the whole federation (the roster)
    thresholds: tuple[int, ...]  # t as the instances recorded it (shares needed per secret)
    graphs: tuple[str, ...]  # "complete" or "sparse", as recorded
    floor: int | None  # the fewest clients any sum may cover: max(2, t of the federation)
    instances: int
    plaintext_instances: int  # aggregations whose uploads the server received in the clear
    completed: int
    aborted: tuple[str, ...]  # "purpose (ledger.jsonl:N): error"
    dropouts: tuple[StageDropouts, ...]
    aborted_rounds: tuple[str, ...]  # "round 3: reason"
    clip_events: int
    settings: tuple[str, ...]  # distinct threshold/graph/encoding settings used


@dataclass(frozen=True)
class RunSettings:
    """The privacy-relevant settings of the run's configuration (run_start's ``config``); None
    where it does not record one. What the trainer derives from them (noise multiplier,
    sample rate, steps) is in each :class:`ClientBudget`."""

    clients: int | None
    rounds: int | None  # configured; the ledger says how many ran
    dropout_rate: float | None  # simulated dropouts per client and round
    epsilon: float | None
    delta: float | None  # configured; None with DP on means the default for the public size
    privacy_unit: str | None
    max_grad_norm: float | None
    accountant: str | None
    secagg: bool | None
    secagg_threshold: float | None  # a fraction of the clients, or a count
    secagg_graph: str | None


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
    started: str | None  # when the run started (run_start's time), ISO 8601 in UTC
    software_version: str | None  # fedskill-secure's version, as run_start records it
    git_commit: str | None
    private: bool
    model_kind: str  # run_start's model.kind (``Run.model_kind``)
    has_prototypes: bool  # the model has prototypes, and so a projection per client
    privacy_unit: str | None
    adjacency: str | None
    public_units: int | None  # each site's declared size; the true counts are never recorded
    target_epsilon: float | None
    delta: float | None
    accountants: tuple[str, ...]  # the trainer's, then the audit's recomputation
    sampling: str | None
    ledger_head: str
    settings: RunSettings
    rounds_run: int  # distinct round numbers in the ledger's round entries
    clients: tuple[ClientBudget, ...]
    secagg: SecAggSummary
    verdicts: tuple[CheckVerdict, ...]
    statement: tuple[StatementItem, ...]
    empirical_audit: tuple[str, ...] = ()  # lines from dp_audit.json (see facts.empirical_audit)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)
