"""Choosing the noise once for the whole planned training, and guarding the budget.

For a target (epsilon, delta) the noise multiplier is chosen once, for
all the DP-SGD steps the client is planned to take (rounds x local epochs x steps per
epoch), so that the target is reached at the end of the plan and not before. Before each
round the client asks the guard whether that round's planned steps would take it past
the target; if so it does not train and sends nothing.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from functools import lru_cache

from opacus.accountants.utils import get_noise_multiplier

from privacy.dp.accountant import PrivacyAccountant


def default_delta(public_units: int) -> float:
    """1 / (10 public_units), rounded down to one significant digit (3e-5 for 2900 units).

    A delta near 1/N would allow a mechanism that publishes one of the N units outright;
    a tenth of that leaves delta * N <= 0.1 for a site of the declared size.
    """
    if public_units < 1:
        raise ValueError(f"need at least one privacy unit, got {public_units}")
    bound = 1.0 / (10 * public_units)
    exponent = math.floor(math.log10(bound))
    digit = math.floor(bound / 10.0**exponent * (1 + 1e-12))  # 1e-12: 0.1 / 10^-1 is 0.99999...
    return min(float(f"{digit}e{exponent}"), bound)  # via text: 3e-05, not 3.0000000000000004e-05


@dataclass(frozen=True)
class TrainingPlan:
    """How many DP-SGD steps a client will take, fixed before training starts.

    The plan is a function of public figures only: ``public_units`` is the site's declared
    size, not its data's count, so neither the sampling rate nor the number of steps
    reveals how many units the site holds. One epoch is ``ceil(public_units /
    expected_batch_units)`` Poisson-sampled steps: in expectation it visits every unit of
    a site of the declared size once.
    """

    public_units: int
    expected_batch_units: float
    rounds: int
    local_epochs: int

    @property
    def sample_rate(self) -> float:
        return min(1.0, self.expected_batch_units / self.public_units)

    @property
    def steps_per_epoch(self) -> int:
        return math.ceil(self.public_units / self.expected_batch_units)

    @property
    def steps_per_round(self) -> int:
        return self.local_epochs * self.steps_per_epoch

    @property
    def total_steps(self) -> int:
        return self.rounds * self.steps_per_round


# A pure function of its arguments, and a few seconds per call: clients with the same
# number of units share one calibration.
@lru_cache(maxsize=64)
def calibrate_noise_multiplier(
    target_epsilon: float, delta: float, sample_rate: float, steps: int, mechanism: str = "prv"
) -> float:
    """The smallest noise multiplier (to within 0.5% of the target epsilon) that keeps
    ``steps`` steps at ``sample_rate`` within (target_epsilon, delta)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Optimal order is the")  # see accountant.epsilon_of
        sigma = get_noise_multiplier(
            target_epsilon=target_epsilon,
            target_delta=delta,
            sample_rate=sample_rate,
            steps=steps,
            accountant=mechanism,
            epsilon_tolerance=0.005 * target_epsilon,
        )
    return float(sigma)


@dataclass(frozen=True)
class GuardDecision:
    allowed: bool
    epsilon_after: float  # the cumulative epsilon if the round's planned steps were taken
    reason: str


@dataclass(frozen=True)
class BudgetGuard:
    target_epsilon: float
    delta: float

    def check(
        self, accountant: PrivacyAccountant, noise_multiplier: float, sample_rate: float, steps: int
    ) -> GuardDecision:
        """May the client take ``steps`` more steps without exceeding the target?"""
        after = accountant.epsilon_after(self.delta, noise_multiplier, sample_rate, steps)
        if after <= self.target_epsilon:
            return GuardDecision(True, after, "within budget")
        return GuardDecision(
            False,
            after,
            f"budget guard: {steps} more steps would reach epsilon {after:.4f} "
            f"> target {self.target_epsilon:g} at delta {self.delta:g}",
        )
