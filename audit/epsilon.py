"""Recomputing each client's epsilon from the ledger alone, with Google's ``dp_accounting``.

Each non-skipped ``dp_round`` entry records what the client's DP-SGD did that round:
``steps`` steps, each a Gaussian mechanism with ``noise_multiplier`` on a Poisson sample
of the client's privacy units at rate ``sample_rate``. The client's guarantee after a
round is the composition of every such step since the start of the run (one accountant
per client for the whole federation), so the recomputation composes, in ledger order,

    SelfComposed(PoissonSampled(sample_rate, Gaussian(noise_multiplier)), steps)

per round and reads epsilon at the entry's ``delta`` after each. A skipped round (the
client refused to train) composes nothing.

Two recomputations, because the trainer may use either kind of accountant:
- PLD (privacy loss distributions, pessimistic discretization): tight and independent of
  Opacus. This is the number compared with the target.
- The reference for "does the reported value match": PLD again if the trainer used a
  numerical accountant (Opacus "prv"), but dp_accounting's RDP accountant, with Opacus'
  default orders, if it used "rdp". RDP is a valid but looser upper bound (about 10% above
  PLD at epsilon 8), so comparing an RDP report with PLD would flag an honest run.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from .findings import AuditDataError, Finding
from .ledger import NUMBER, LedgerEntry
from .schema import Adjacency, LedgerKind

REL_TOL = 0.03
ABS_TOL = 0.02
"""Reported and recomputed epsilon match if they differ by at most max(3%, 0.02). The two
implementations of the same accounting agree far closer than this (Opacus PRV vs PLD: 0.14%,
Opacus RDP vs dp_accounting RDP: 0.07%, over 550 steps at q 0.054, sigma 1.1, epsilon 7-8); the absolute floor
covers PRV's own error bound (eps_error 0.01) where epsilon is small."""

TARGET_SLACK = 0.005
"""The PLD epsilon may exceed the target by 0.5% (relative) before check 2 fails: noise
calibrated with Opacus' PRV accountant to land just under the target can come out a hair
over it in another exact accountant. Anything more is a real overspend."""

PLD_DISCRETIZATION = 1e-3  # PLD value grid; error ~1e-5 relative at epsilon 8, ~10x faster than 1e-4
OPACUS_RDP_ORDERS = tuple([1 + x / 10.0 for x in range(1, 100)] + list(range(12, 64)))


def tolerance(epsilon: float) -> float:
    return max(REL_TOL * epsilon, ABS_TOL)


@dataclass(frozen=True)
class Spend:
    """The accounting inputs of one ``dp_round`` entry."""

    where: str  # ledger.jsonl:N
    client: int
    round: int
    skipped: bool
    steps: int
    total_steps: int
    sample_rate: float
    noise_multiplier: float
    max_grad_norm: float
    delta: float
    reported: float  # the trainer's cumulative epsilon after this round
    target: float
    accountant: str  # as the trainer names it, e.g. "opacus.prv"
    privacy_unit: str
    adjacency: str

    @property
    def accountant_family(self) -> str:
        """ "prv", "rdp", ...: the name without its library prefix."""
        return self.accountant.rsplit(".", 1)[-1].lower()

    @classmethod
    def from_line(cls, line: LedgerEntry) -> "Spend":
        spend = cls(
            where=line.where,
            client=line.field("client", int),
            round=line.field("round", int),
            skipped=bool(line.entry.get("skipped", False)),
            steps=line.field("steps", int),
            total_steps=line.field("total_steps", int),
            sample_rate=float(line.field("sample_rate", NUMBER)),
            noise_multiplier=float(line.field("noise_multiplier", NUMBER)),
            max_grad_norm=float(line.field("max_grad_norm", NUMBER)),
            delta=float(line.field("delta", NUMBER)),
            reported=float(line.field("epsilon", NUMBER)),
            target=float(line.field("target_epsilon", NUMBER)),
            accountant=line.field("accountant", str),
            privacy_unit=line.field("privacy_unit", str),
            adjacency=line.field("adjacency", str),
        )
        spend._validate()
        return spend

    def _validate(self) -> None:
        """Parameters outside these ranges have no finite guarantee to recompute."""
        problems = []
        if not 0 < self.sample_rate <= 1:
            problems.append(f"sample_rate {self.sample_rate} is not in (0, 1]")
        if not self.noise_multiplier > 0:
            problems.append(f"noise_multiplier {self.noise_multiplier} is not positive")
        if not 0 < self.delta < 1:
            problems.append(f"delta {self.delta} is not in (0, 1)")
        if self.steps < 0:
            problems.append(f"steps {self.steps} is negative")
        if self.skipped and self.steps:
            problems.append(f"a skipped round records {self.steps} steps")
        relation = Adjacency.ADD_REMOVE_ONE  # what both accountants are run with
        if not self.adjacency.startswith(relation):
            problems.append(f"adjacency {self.adjacency!r}: the recomputation covers {relation} adjacency")
        if problems:
            raise AuditDataError(Finding(self.where, f"{LedgerKind.DP_ROUND} entry: " + "; ".join(problems)))


@dataclass(frozen=True)
class Recomputed:
    spend: Spend
    pld: float  # independent PLD epsilon after this round (cumulative)
    reference: float  # what the trainer's kind of accountant should have reported
    reference_name: str  # "PLD" or "RDP"

    @property
    def matches(self) -> bool:
        return abs(self.spend.reported - self.reference) <= tolerance(self.reference)

    @property
    def within_target(self) -> bool:
        return self.pld <= self.spend.target * (1 + TARGET_SLACK)


@functools.lru_cache(maxsize=64)
def recompute(spends: tuple[Spend, ...]) -> tuple[Recomputed, ...]:
    """One client's entries in ledger order -> cumulative epsilon after each of them.

    Cached because check 2 and the report both ask, and PLD composition is the slow part
    of an audit (a few tenths of a second per round).
    """
    import dp_accounting  # imported here: it pulls in scipy, which only this needs
    from dp_accounting import pld, rdp

    relation = dp_accounting.NeighboringRelation.ADD_OR_REMOVE_ONE
    pld_accountant = pld.PLDAccountant(relation, value_discretization_interval=PLD_DISCRETIZATION)
    rdp_accountant = rdp.RdpAccountant(list(OPACUS_RDP_ORDERS), relation)
    with_rdp = any(spend.accountant_family == "rdp" for spend in spends)
    results, composed = [], False
    for spend in spends:
        if not spend.skipped and spend.steps > 0:
            event = dp_accounting.SelfComposedDpEvent(
                dp_accounting.PoissonSampledDpEvent(
                    spend.sample_rate, dp_accounting.GaussianDpEvent(spend.noise_multiplier)
                ),
                spend.steps,
            )
            pld_accountant.compose(event)
            if with_rdp:
                rdp_accountant.compose(event)
            composed = True
        pld_epsilon = pld_accountant.get_epsilon(spend.delta) if composed else 0.0
        if spend.accountant_family == "rdp":
            reference = rdp_accountant.get_epsilon(spend.delta) if composed else 0.0
            results.append(Recomputed(spend, pld_epsilon, reference, "RDP"))
        else:
            results.append(Recomputed(spend, pld_epsilon, pld_epsilon, "PLD"))
    return tuple(results)


def spends_by_client(lines: list[LedgerEntry]) -> tuple[dict[int, tuple[Spend, ...]], list[Finding]]:
    """``dp_round`` entries grouped per client, in ledger order, and the unreadable ones."""
    grouped: dict[int, list[Spend]] = {}
    problems = []
    for line in lines:
        try:
            spend = Spend.from_line(line)
        except AuditDataError as err:
            problems.append(err.finding)
            continue
        grouped.setdefault(spend.client, []).append(spend)
    return {client: tuple(spends) for client, spends in sorted(grouped.items())}, problems
