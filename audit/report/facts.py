"""Gathering a report's facts from a run: the ledger, the recomputation and the audit verdicts.

The report reads a simulation's run directory, where one ledger holds every party's
entries; a deployed federation's parties are audited with ``fedskill-secure audit`` instead."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
from datetime import datetime, timezone
from typing import Any

import numpy as np

from privacy.secagg.config import resolve_threshold
from privacy.secagg.constants import STAGE_LABELS
from privacy.secagg.errors import ConfigurationError

from ..checks import run_checks
from ..epsilon import PLD_DISCRETIZATION, Recomputed, recompute, spends_by_client
from ..findings import AuditDataError
from ..ledger import LedgerEntry, verify_chain
from ..run_dir import NotARunDir, Party, Run, included, load_projection
from ..schema import DP_AUDIT_FILE, LedgerKind
from .model import (
    CheckVerdict,
    ClientBudget,
    EpsilonPoint,
    PrivacyReport,
    RunSettings,
    SecAggSummary,
    StageDropouts,
)
from .statement import statement

SETTINGS = ("threshold", "graph", "bits", "clip", "frac_bits")  # SecAggInstanceRecord fields shown as settings


def build_report(run: Run) -> PrivacyReport:
    if not run.simulation:
        raise NotARunDir(
            f"{run.server.path} is a deployed server's directory: `report` reads a simulation's run directory; "
            "audit a deployed site with `audit SERVER_DIR --site SITE_DIR`"
        )
    results = run_checks(run)
    run_dir = run.server  # in a simulation, the one party that holds every entry
    privacy = run_dir.privacy
    by_client, _ = spends_by_client(run_dir.entries(LedgerKind.DP_ROUND))  # unreadable entries: check 2's findings
    recomputed = {client: recompute(spends) for client, spends in by_client.items()}
    trainer_accountants = sorted({spend.accountant for spends in by_client.values() for spend in spends})
    clients = _client_budgets(run_dir, recomputed)
    start = run_dir.run_start.entry if run_dir.run_start else {}
    settings = _settings(start.get("config"))
    report = PrivacyReport(
        run_dir=str(run_dir.path),
        started=_utc(start.get("time")),
        software_version=start.get("software_version"),
        git_commit=start.get("git_commit"),
        private=run_dir.is_private,
        model_kind=run_dir.model_kind,
        has_prototypes=run_dir.has_prototypes,
        privacy_unit=privacy.get("unit"),
        adjacency=privacy.get("adjacency"),
        public_units=privacy.get("public_units"),
        target_epsilon=privacy.get("target_epsilon"),
        delta=privacy.get("delta"),
        accountants=tuple(
            [f"trainer: {name}" for name in trainer_accountants]
            + ([_audit_accountant(recomputed)] if recomputed else [])
        ),
        sampling=privacy.get("sampling", "Poisson") if run_dir.is_private else None,
        ledger_head=verify_chain(run_dir.ledger).head,
        settings=settings,
        rounds_run=len(_recorded(run_dir.entries(LedgerKind.ROUND), "round", int)),
        clients=clients,
        secagg=_secagg_summary(run_dir, settings),
        verdicts=tuple(
            CheckVerdict(r.number, r.name, r.title, r.passed, r.verdict.reason, tuple(map(str, r.verdict.findings)))
            for r in results
        ),
        statement=(),  # worded from the facts above, next
        empirical_audit=empirical_audit(run_dir, clients),
    )
    return dataclasses.replace(report, statement=statement(report))


def _utc(timestamp: Any) -> str | None:
    """A ledger time (seconds since the epoch) as ISO 8601 in UTC, to the second."""
    if not isinstance(timestamp, (int, float)) or isinstance(timestamp, bool):
        return None
    return datetime.fromtimestamp(timestamp, timezone.utc).isoformat(timespec="seconds")


def _configured(config: Any, section: str, key: str) -> Any:
    """``config[section][key]``, or None where the configuration does not record it."""
    part = config.get(section) if isinstance(config, dict) else None
    return part.get(key) if isinstance(part, dict) else None


def _settings(config: Any) -> RunSettings:
    return RunSettings(
        clients=_configured(config, "federation", "clients"),
        rounds=_configured(config, "federation", "rounds"),
        dropout_rate=_configured(config, "federation", "dropout_rate"),
        epsilon=_configured(config, "dp", "epsilon"),
        delta=_configured(config, "dp", "delta"),
        privacy_unit=_configured(config, "dp", "privacy_unit"),
        max_grad_norm=_configured(config, "dp", "max_grad_norm"),
        accountant=_configured(config, "dp", "accountant"),
        secagg=_configured(config, "secagg", "enabled"),
        secagg_threshold=_configured(config, "secagg", "threshold"),
        secagg_graph=_configured(config, "secagg", "graph"),
    )


def _floor(settings: RunSettings) -> int | None:
    """The fewest clients a sum may cover, as the protocol resolves it (privacy.secagg.config)."""
    if settings.secagg_threshold is None or not isinstance(settings.clients, int):
        return None
    try:
        return max(2, resolve_threshold(settings.secagg_threshold, settings.clients))
    except ConfigurationError:
        return None


def _audit_accountant(recomputed: dict[int, tuple[Recomputed, ...]]) -> str:
    version = importlib.metadata.version("dp-accounting")
    extra = any(r.reference_name == "RDP" for results in recomputed.values() for r in results)
    return f"audit: dp_accounting {version} PLD (pessimistic, discretization {PLD_DISCRETIZATION:g})" + (
        "; RDP with Opacus' orders to compare RDP-reported values" if extra else ""
    )


def _client_budgets(run_dir: Party, recomputed: dict[int, tuple[Recomputed, ...]]) -> tuple[ClientBudget, ...]:
    rounds: dict[int, list[int | None]] = {}
    for line in run_dir.entries(LedgerKind.ROUND):
        for client in included(line):
            rounds.setdefault(client, []).append(line.entry.get("round"))
    # One declared size for every site (dp.public_units, or derived from the configuration).
    public_units = run_dir.privacy.get("public_units")
    projected = _projected_segments(run_dir)
    budgets = []
    for client in sorted(rounds.keys() | recomputed.keys()):
        taken = tuple(rounds.get(client, ()))
        results = recomputed.get(client)
        if not results:
            budgets.append(ClientBudget(client, taken, public_units, projected.get(client)))
            continue
        last = results[-1].spend
        spent = max(last.reported, results[-1].pld)
        budgets.append(
            ClientBudget(
                client=client,
                rounds=taken,
                public_units=public_units,
                projected_segments=projected.get(client),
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


def _projected_segments(run_dir: Party) -> dict[int, int]:
    """Per client, how many distinct training segments its projection became: what its
    prototypes.png draws. A file check 3 cannot read is left out (check 3 reports it)."""
    counts = {}
    for line in run_dir.entries(LedgerKind.PROJECTION):
        try:
            client, relative = line.field("client", int), line.field("file", str)
            arrays = load_projection(run_dir.file(relative, line.where), relative)
        except AuditDataError:
            continue
        counts[client] = len(np.unique(arrays["segment_index"]))
    return counts


def empirical_audit(run_dir: Party, clients: tuple[ClientBudget, ...]) -> tuple[str, ...]:
    """Each client's measured epsilon lower bound from the run's dp_audit.json (written by
    benchmarks/dp_audit.py) next to its claimed epsilon, or how to produce the file."""
    if not run_dir.is_private:
        return ()
    path = run_dir.path / DP_AUDIT_FILE
    if not path.is_file():
        return (
            f"Empirical audit: not run. `python benchmarks/dp_audit.py {run_dir.path}` (from the repository root) "
            f"measures a lower bound on each client's epsilon with a white-box canary and writes {DP_AUDIT_FILE}.",
        )
    try:
        audited = {entry["client"]: entry for entry in json.loads(path.read_text())["clients"]}
    except (OSError, ValueError, KeyError, TypeError) as err:
        return (f"Empirical audit: {path} cannot be read ({err!r}).",)
    lines = ["Empirical audit (benchmarks/dp_audit.py; a lower bound for one canary and one test, not a proof):"]
    for c in clients:
        a = audited.get(c.client)
        if c.epsilon is None or a is None:
            lines.append(
                f"client {c.client}: not audited" + ("" if c.epsilon is None else f" (not in {DP_AUDIT_FILE})")
            )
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


def _secagg_summary(run_dir: Party, settings: RunSettings) -> SecAggSummary:
    instances = run_dir.entries(LedgerKind.SECAGG_INSTANCE)
    dropouts = {stage: 0 for stage in STAGE_LABELS}
    survived = {stage: 0 for stage in STAGE_LABELS}
    aborted, clip_events = [], 0
    used: dict[str, None] = {}  # a dict keeps first-seen order
    for line in instances:
        entry = line.entry
        for stage, clients in _new_dropouts(entry.get("dropouts") or {}).items():
            dropouts[stage] = dropouts.get(stage, 0) + len(clients)
            if clients and entry.get("completed"):
                survived[stage] = survived.get(stage, 0) + 1
        if not entry.get("completed"):
            aborted.append(f"{entry.get('purpose')} ({line.where}): {entry.get('error')}")
        setting = ", ".join(f"{name} {entry[name]}" for name in SETTINGS if entry.get(name) is not None)
        used[setting] = None
        clip_events += _count(entry.get("clip_events"))
    start = run_dir.run_start
    return SecAggSummary(
        enabled=None if start is None else start.entry.get("secagg"),
        federation_size=settings.clients,
        thresholds=_recorded(instances, "threshold", int),
        graphs=_recorded(instances, "graph", str),
        floor=_floor(settings),
        instances=len(instances),
        plaintext_instances=len(run_dir.entries(LedgerKind.PLAINTEXT_INSTANCE)),
        completed=sum(1 for line in instances if line.entry.get("completed")),
        aborted=tuple(aborted),
        dropouts=tuple(StageDropouts(stage, dropouts[stage], survived[stage]) for stage in dropouts),
        aborted_rounds=tuple(
            f"round {line.entry.get('round')} ({line.where}): {line.entry.get('reason')}"
            for line in run_dir.entries(LedgerKind.ROUND)
            if line.entry.get("skipped")
        ),
        clip_events=clip_events,
        settings=tuple(used),
    )


def _recorded(lines: list[LedgerEntry], name: str, kind: type) -> tuple[Any, ...]:
    """The distinct values of a field over these entries, sorted; values of another type are
    left out (check 1 and the checks that read the field report them)."""
    return tuple(sorted({value for line in lines if isinstance(value := line.entry.get(name), kind)}))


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
