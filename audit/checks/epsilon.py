"""Check 2: each client's epsilon, recomputed with dp_accounting, is within the target and
matches what the ledger reports (the recomputation itself: ``audit.epsilon``).

Everything it recomputes is the site's (its ledger's dp_round entries, under its run_start's
declaration); the server's round entries say whose uploads were released. In a deployed
federation the site's declaration must also agree with the server's wherever both state a
value: a site that trained under another target or unit than the federation announced
makes a claim nobody else checked."""

from __future__ import annotations

from typing import Any

from ..epsilon import ABS_TOL, REL_TOL, TARGET_SLACK, Recomputed, Spend, recompute, spends_by_client, tolerance
from ..findings import Finding, Verdict
from ..run_dir import Party, Run, included
from ..schema import LedgerKind
from .declared import declared_privacy, not_private


def check_epsilon(run: Run) -> Verdict:
    site = run.audited_site()
    declared = declared_privacy(site)
    if isinstance(declared, Finding):
        return Verdict.fail([declared])
    disagreements = _declarations_differ(run, site)
    rounds = site.entries(LedgerKind.DP_ROUND)
    if not site.is_private and not rounds:
        return Verdict.from_findings(disagreements, not_private(declared))
    by_client, findings = spends_by_client(rounds)
    findings = disagreements + findings
    summaries = []
    for client, spends in by_client.items():
        recomputed = recompute(spends)
        findings += _spend_findings(site, recomputed)
        final = recomputed[-1]
        summaries.append(
            f"client {client}: {final.spend.reported:.3f} reported ({final.spend.accountant}) vs "
            f"{final.reference:.3f} {final.reference_name}"
            + ("" if final.reference_name == "PLD" else f" ({final.pld:.3f} PLD)")
            + f" at delta {final.spend.delta:g}"
        )
    findings += _unaccounted_uploads(run, site, by_client)
    if not by_client and not findings:
        findings.append(Finding(site.ledger_file, f"a private run with no {LedgerKind.DP_ROUND} entry"))
    targets = sorted({spend.target for spends in by_client.values() for spend in spends})
    return Verdict.from_findings(
        findings,
        f"{'; '.join(summaries)}; all within target {', '.join(map(str, targets))} "
        f"(match tolerance max({REL_TOL:.0%}, {ABS_TOL}), target slack {TARGET_SLACK:.1%})",
    )


# Where run_start declares what the accounting depends on: the privacy block, and the dp
# section of the configuration it was made from (the clipping norm, the batch plan).
DECLARATIONS = (("privacy",), ("config", "dp"))


def _declarations_differ(run: Run, site: Party) -> list[Finding]:
    """The site's declarations against the server's, value by value where both state one (a
    null is no statement, except privacy.unit's: null there declares a non-private run). In
    a simulation both are the one run_start, which agrees with itself."""
    server_start, site_start = run.server.run_start, site.run_start
    if server_start is None or site_start is None or site is run.server:
        return []  # a missing run_start is check 1's finding (and declared_privacy's)
    findings = []
    for path in DECLARATIONS:
        theirs, ours = _block(server_start.entry, path), _block(site_start.entry, path)
        stated = [name for name in ours if name in theirs and ours[name] is not None and theirs[name] is not None]
        differ = [name for name in stated if ours[name] != theirs[name]]
        if path == ("privacy",) and (ours.get("unit") is None) != (theirs.get("unit") is None):
            differ.insert(0, "unit")
        findings += [
            Finding(
                site_start.where,
                f"{'.'.join(path)}.{name} is {ours.get(name)!r}, but the server's {LedgerKind.RUN_START} "
                f"({server_start.where}) declares {theirs.get(name)!r}",
            )
            for name in differ
        ]
    return findings


def _block(entry: dict[str, Any], path: tuple[str, ...]) -> dict[str, Any]:
    """``entry[path[0]][path[1]]...``, or {} where a level is missing or not an object."""
    block: Any = entry
    for key in path:
        block = block.get(key) if isinstance(block, dict) else None
    return block if isinstance(block, dict) else {}


def _spend_findings(site: Party, recomputed: tuple[Recomputed, ...]) -> list[Finding]:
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
            declared = site.privacy.get(name)
            if declared is not None and value != declared:
                findings.append(
                    Finding(spend.where, f"{label}: {name} {value} differs from {LedgerKind.RUN_START}'s {declared}")
                )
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


def _unaccounted_uploads(run: Run, site: Party, by_client: dict[int, tuple[Spend, ...]]) -> list[Finding]:
    """In a private run, every upload in a released aggregate must come from accounted
    training: each of the site's, by the server's round entries."""
    if not site.is_private:
        return []
    trained = {(s.client, s.round) for spends in by_client.values() for s in spends if not s.skipped}
    findings = []
    for line in run.server.entries(LedgerKind.ROUND):
        number = line.field("round", int)
        for client in filter(run.covers, included(line)):
            if (client, number) not in trained:
                findings.append(
                    Finding(
                        line.where,
                        f"round {number}: client {client} is in the aggregate without a "
                        f"{LedgerKind.DP_ROUND} entry that trained",
                    )
                )
    return findings
