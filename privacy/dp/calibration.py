"""Choosing the noise once for the whole planned training, and guarding the budget.

For a target (epsilon, delta) the noise multiplier is chosen once, for
all the DP-SGD steps the client is planned to take (rounds x local epochs x steps per
epoch), so that the target is reached at the end of the plan and not before. Before each
round the client asks the guard whether that round's planned steps would take it past
the target; if so it does not train and sends nothing.

The search for the noise multiplier is this module's own, not Opacus's
``get_noise_multiplier``: that one bisects sigma linearly up from 0, so its trial noise
halves until epsilon passes the target, and the PRV accountant's work grows with the
epsilon it is asked for (its discretisation domain is as wide as an RDP bound on epsilon,
its mesh as fine as 0.01 / sqrt(steps)): trials at several times a large target took
gigabytes and minutes, and a target of 1e9 never finished. Here sigma is searched in
[SIGMA_MIN, SIGMA_MAX] with at most MAX_TRIALS trials, and PRV is asked only where the
cheap RDP bound (whose cost does not grow with epsilon) puts epsilon within
GUARD x max(target, 1): no trial costs more than one at 1.5 x the target (docs/dp.md,
"Accepted epsilon and delta", and ``benchmarks/calibration.py`` for the measured times).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from functools import lru_cache, partial

from privacy.dp.accountant import PrivacyAccountant, epsilon_of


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


# The largest target: above it a DP guarantee means nothing (docs/dp.md, "Accepted epsilon
# and delta"). A membership test's true-positive rate is at most e^epsilon times its
# false-positive rate plus delta, which above 100 constrains only tests whose false-positive
# rate is below e^-100 = 4e-44. It also bounds the search's cost, which grows with the target.
MAX_EPSILON = 100.0
SIGMA_MAX = 1e6  # the most noise calibration adds (Opacus's own ceiling, MAX_SIGMA)
# The least: at 0.05 a plan's epsilon is in the hundreds, far above MAX_EPSILON (an epoch
# samples each unit with probability about 1 - 1/e, and one step of a sampled unit is
# about 1 / (2 x 0.05^2) = 200 already; PRV: 261 for one full-batch step at delta 1e-3).
SIGMA_MIN = 0.05
TOLERANCE = 0.005  # the calibrated plan ends with epsilon in [(1 - TOLERANCE) target, target]
MAX_TRIALS = 40  # typically 8 to 12 are used; the cap bounds the time whatever the accountant does
# PRV is asked only where RDP, an upper bound 3-20% above it (measured), is within this
# factor of the target, or of 1 for smaller targets: below 1 PRV is cheap whatever its
# ratio to the target, and there RDP's floor (about log(1/delta)/62) is far above PRV's.
GUARD = 1.5


def _excess(sigma: float, target_epsilon: float, delta: float, sample_rate: float, steps: int, mechanism: str) -> float:
    """log(epsilon / target) of the plan at ``sigma``; positive above the target.

    Where the RDP bound exceeds the guard it stands in for the costly PRV epsilon: the
    search then takes that sigma for too small, which can only make the result noisier.
    """
    history = [(sigma, sample_rate, steps)]
    bound = epsilon_of(history, delta, "rdp")
    if bound > GUARD * max(target_epsilon, 1.0):
        return math.log(bound / target_epsilon)
    return math.log(epsilon_of(history, delta, mechanism) / target_epsilon)


def least_epsilon(delta: float, sample_rate: float, steps: int, mechanism: str = "prv") -> float:
    """The smallest target ``calibrate_noise_multiplier`` reaches: the plan's epsilon at
    SIGMA_MAX. Below it lies the accountant's resolution, not privacy: PRV reports an upper
    bound with an error of up to 0.01, and RDP's conversion to (epsilon, delta) costs about
    log(1/delta)/62 whatever the noise."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Optimal order is the")  # see accountant.epsilon_of
        return epsilon_of([(SIGMA_MAX, sample_rate, steps)], delta, mechanism)


# A pure function of its arguments, and seconds per call: clients with the same number of
# units share one calibration.
@lru_cache(maxsize=64)
def calibrate_noise_multiplier(
    target_epsilon: float, delta: float, sample_rate: float, steps: int, mechanism: str = "prv"
) -> float:
    """The smallest noise multiplier, to within TOLERANCE of the target epsilon (or
    SIGMA_MIN), that keeps ``steps`` steps at ``sample_rate`` within (target_epsilon, delta).

    The accountant has computed the returned sigma's epsilon to be at most the target.
    Raises ValueError for a target above MAX_EPSILON or below ``least_epsilon``.
    """
    if not target_epsilon <= MAX_EPSILON:
        raise ValueError(f"target epsilon {target_epsilon:g} is above {MAX_EPSILON:g}: no meaningful privacy")
    floor = least_epsilon(delta, sample_rate, steps, mechanism)
    if not floor <= target_epsilon:
        raise ValueError(
            f"target epsilon {target_epsilon:g} is below {floor:.3g}, the least the {mechanism} accountant "
            f"certifies for {steps} steps at sample rate {sample_rate:.3g} and delta {delta:g}"
        )
    excess = partial(
        _excess, target_epsilon=target_epsilon, delta=delta, sample_rate=sample_rate, steps=steps, mechanism=mechanism
    )
    # The bracket of log sigma: epsilon above the target at low, within it at high, where
    # sigma is the noise to return (exp(log(x)) need not be x).
    low, high, sigma = math.log(SIGMA_MIN), math.log(SIGMA_MAX), SIGMA_MAX
    f_high = math.log(floor / target_epsilon)
    # The secant aims at the middle of the tolerance window, not at its edge, the target:
    # it then lands inside rather than just above the target as often as just below.
    aim = math.log1p(-TOLERANCE / 2)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Optimal order is the")  # see accountant.epsilon_of
        f_low = excess(SIGMA_MIN)
        if f_low <= 0:
            return SIGMA_MIN
        # The ends' heights above the aim, as the secant weighs them (Illinois-halved).
        w_low, w_high, last_moved = f_low - aim, f_high - aim, ""
        for _ in range(MAX_TRIALS):
            if f_high >= math.log1p(-TOLERANCE) or high - low < 1e-9:  # within tolerance, or sigma known to 1 ppb
                break
            # Near the target log epsilon is close to linear in log sigma: once sigma is
            # bracketed within a factor 2, the secant lands next to it (regula falsi). Before,
            # bisect: a secant across decades would try sigmas far below the target's.
            if high - low > math.log(2) or not math.isfinite(w_low):
                trial = (low + high) / 2
            else:
                trial = high - w_high * (high - low) / (w_high - w_low)
            trial_sigma = math.exp(trial)
            f_trial = excess(trial_sigma)
            moved = "low" if f_trial > 0 else "high"
            # Illinois: an end kept twice running has its weight halved, so that the secant
            # stops creeping towards the root from one side only.
            if moved == "low":
                low, f_low, w_low = trial, f_trial, f_trial - aim
                w_high = w_high / 2 if last_moved == "low" else f_high - aim
            else:
                high, f_high, w_high, sigma = trial, f_trial, f_trial - aim, trial_sigma
                w_low = w_low / 2 if last_moved == "high" else f_low - aim
            last_moved = moved
    return sigma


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
