"""What a client writes to the privacy ledger after each round, and the claim in words.

:class:`DPRoundRecord` is the ``dp_round`` ledger entry (``audit.schema`` names it as the
record of that kind; it lives here because ``privacy`` never imports ``audit``). Its
fields are enough to recompute the client's epsilon with any accountant for the
Poisson-subsampled Gaussian mechanism: the composition is ``total_steps`` steps (the sum
of ``steps`` over the client's entries) of sampling each unit with ``sample_rate`` and
adding Gaussian noise of standard deviation ``noise_multiplier * max_grad_norm`` to the
sum of per-unit gradients clipped to ``max_grad_norm``; epsilon is at ``delta``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import StrEnum
from typing import Any


class PrivacyUnit(StrEnum):
    """What one differential-privacy guarantee protects."""

    TRAJECTORY = "trajectory"
    SEGMENT = "segment"  # weaker: a stay spans several segments


class Adjacency(StrEnum):
    """The neighbouring relation, applied to one privacy unit (see :func:`adjacency`).
    Both the trainer's and the audit's accountants compose add/remove-one adjacency."""

    ADD_REMOVE_ONE = "add/remove one"


@dataclass(frozen=True)
class DPRoundRecord:
    client: int
    round: int  # the round's number, counting from 1
    privacy_unit: str  # a PrivacyUnit: "trajectory" or "segment" (the weaker guarantee)
    adjacency: str  # adjacency(privacy_unit), e.g. "add/remove one trajectory"
    sample_rate: float  # Poisson rate q: each unit is in each step's batch with probability q
    noise_multiplier: float  # sigma: noise std = sigma * max_grad_norm
    max_grad_norm: float  # clipping norm C of one unit's gradient
    steps: int  # DP-SGD steps taken in this round (0 when skipped)
    total_steps: int  # all DP-SGD steps of this client so far, this round included
    delta: float
    epsilon: float  # the client's cumulative epsilon after this round, at delta
    target_epsilon: float
    accountant: str  # the accountant that computed epsilon, e.g. "opacus.prv"
    skipped: bool  # True when the client did not train this round (budget guard, dropout)
    reason: str

    def fields(self) -> dict[str, Any]:
        """The entry's fields, as ``PrivacyLedger.append_record`` writes them."""
        return dataclasses.asdict(self)


def adjacency(privacy_unit: str) -> str:
    """The recorded adjacency of a unit, e.g. "add/remove one trajectory"."""
    return f"{Adjacency.ADD_REMOVE_ONE} {privacy_unit}"


# The claim in words, one source for the CLI's last lines and the report.


def adjacency_statement(privacy_unit: str) -> str:
    return (
        f"two versions of a client's training data are neighbours when one equals the other with one "
        f"{privacy_unit} added or removed ({adjacency(privacy_unit)} adjacency)"
    )


def count_of(n: int, privacy_unit: str) -> str:
    """``2900 trajectories``, ``1 segment``."""
    plural = {"trajectory": "trajectories"}.get(privacy_unit, f"{privacy_unit}s")
    return f"{n} {privacy_unit if n == 1 else plural}"


def public_statement(privacy_unit: str, public_units: int | None) -> str:
    size = (
        f"declared as {count_of(public_units, privacy_unit)}" if public_units is not None else "declared in the config"
    )
    return (
        f"each site's size, {size}, not its true count (it sets the FedAvg weights, the Poisson sampling "
        "rate, the number of DP-SGD steps and the default delta); the run's configuration; the number of "
        "clients and which of them took part in each round"
    )
