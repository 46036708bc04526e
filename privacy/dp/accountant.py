"""One client's privacy accountant for the whole federation, as plain JSON-able state.

The state is the client's history of DP-SGD compositions: (noise multiplier, sample
rate, steps) triples, one per distinct mechanism. Epsilon is computed from it on demand
by an Opacus accountant, so the history is the only thing to save and restore; it is
never reset by a round or by resuming a run.

Which Opacus accountant: PRV (Gopi et al. 2021, numerical composition of privacy loss
random variables) by default. It is tight, like the PLD accountant of Google's
``dp_accounting`` that the audit uses to recompute epsilon from the ledger, and Opacus
returns its upper bound (error at most ``eps_error`` = 0.01 by default): measured at the
grid-world's settings, PRV exceeds PLD by at most 0.011 at epsilon 1 and 8. RDP is
available, but it is a looser upper bound, about 12% above PLD there, so it would disagree
with a PLD audit by that much (in the safe direction).

Steps of the same mechanism are merged into one triple whatever the order, because
composition is commutative: the history of a finished run is then exactly the one its
noise multiplier was calibrated on, and both give the same epsilon, bit for bit.
"""

from __future__ import annotations

import warnings
from functools import lru_cache
from typing import Any

import numpy as np
from opacus.accountants import PRVAccountant, RDPAccountant
from opacus.accountants.accountant import IAccountant

ACCOUNTANTS: dict[str, type[IAccountant]] = {"prv": PRVAccountant, "rdp": RDPAccountant}

Composition = tuple[float, float, int]  # (noise_multiplier, sample_rate, steps)


def merged(history: list[Composition]) -> list[Composition]:
    """Sum the steps of identical (noise_multiplier, sample_rate) pairs, first-seen order."""
    steps: dict[tuple[float, float], int] = {}
    for noise_multiplier, sample_rate, count in history:
        if count > 0:
            key = (float(noise_multiplier), float(sample_rate))
            steps[key] = steps.get(key, 0) + int(count)
    return [(sigma, q, count) for (sigma, q), count in steps.items()]


def epsilon_of(history: list[Composition], delta: float, mechanism: str = "prv") -> float:
    """Epsilon at ``delta`` of composing ``history`` (0 for an empty history)."""
    return _epsilon(tuple(merged(history)), delta, mechanism)


# Pure, and up to a second per call: the guard's "epsilon after this round" is the same
# number as the record's "epsilon after this round", and identical clients share both.
@lru_cache(maxsize=256)
def _epsilon(history: tuple[Composition, ...], delta: float, mechanism: str) -> float:
    if not history:
        return 0.0
    accountant = ACCOUNTANTS[mechanism]()
    accountant.history = list(history)
    # At sample rate 1 PRV takes log(1 - q) = log 0 = -inf, which its np.where then sets
    # aside: numpy's divide-by-zero warning there is about nothing, and would be printed.
    with warnings.catch_warnings(), np.errstate(divide="ignore"):
        if mechanism == "prv":
            # PRV sizes its discretisation domain with an RDP bound; when that bound's best
            # order is at the edge of Opacus's grid, the domain is only larger (safe).
            warnings.filterwarnings("ignore", message="Optimal order is the")
        return float(accountant.get_epsilon(delta=delta))


class PrivacyAccountant:
    """The (noise_multiplier, sample_rate, steps) history of one client, and its epsilon."""

    def __init__(self, mechanism: str = "prv") -> None:
        if mechanism not in ACCOUNTANTS:
            raise ValueError(f"unknown accountant {mechanism!r}; one of {sorted(ACCOUNTANTS)}")
        self.mechanism = mechanism
        self.history: list[Composition] = []

    @property
    def total_steps(self) -> int:
        return sum(steps for _, _, steps in self.history)

    def spend(self, noise_multiplier: float, sample_rate: float, steps: int) -> None:
        """Record ``steps`` DP-SGD steps of one Poisson-subsampled Gaussian mechanism."""
        if steps < 0:
            raise ValueError(f"steps must be non-negative, got {steps}")
        self.history = merged([*self.history, (noise_multiplier, sample_rate, steps)])

    def epsilon(self, delta: float) -> float:
        return epsilon_of(self.history, delta, self.mechanism)

    def epsilon_after(self, delta: float, noise_multiplier: float, sample_rate: float, steps: int) -> float:
        """Epsilon if ``steps`` more steps were taken (the budget guard's question)."""
        return epsilon_of([*self.history, (noise_multiplier, sample_rate, steps)], delta, self.mechanism)

    def state_dict(self) -> dict[str, Any]:
        return {
            "mechanism": self.mechanism,
            "history": [[sigma, q, steps] for sigma, q, steps in self.history],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["mechanism"] not in ACCOUNTANTS:
            raise ValueError(f"unknown accountant {state['mechanism']!r} in saved state")
        self.mechanism = state["mechanism"]
        self.history = merged([(float(s), float(q), int(n)) for s, q, n in state["history"]])
