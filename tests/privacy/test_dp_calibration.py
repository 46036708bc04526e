"""The noise calibration is bounded: it never asks the PRV accountant for an epsilon far
above the target (the cost of one PRV epsilon grows with it), and it refuses a target
below what the accountant can certify instead of searching for one."""

import pytest
from opacus.accountants import PRVAccountant

from privacy.dp import accountant
from privacy.dp.accountant import epsilon_of
from privacy.dp.calibration import (
    GUARD,
    MAX_EPSILON,
    MAX_TRIALS,
    SIGMA_MAX,
    TOLERANCE,
    TrainingPlan,
    calibrate_noise_multiplier,
    least_epsilon,
)

PLAN = TrainingPlan(public_units=400, expected_batch_units=20, rounds=1, local_epochs=1)  # q 0.05, 20 steps
DELTA = 1e-3


@pytest.fixture
def prv_trials(monkeypatch):
    """``limit(x)``: from then on every PRV epsilon asked for is recorded (its RDP bound),
    and one whose RDP bound is above x fails the test before it is computed, so that a
    search that would spend minutes and gigabytes there fails at once instead."""
    calibrate_noise_multiplier.cache_clear()
    accountant._epsilon.cache_clear()
    compute = PRVAccountant.get_epsilon
    asked: list[float] = []

    def limit(most: float) -> list[float]:
        def spy(self, delta, **kwargs):
            ((sigma, q, steps),) = self.history
            bound = epsilon_of([(sigma, q, steps)], delta, "rdp")
            assert bound <= most, f"PRV asked for epsilon at sigma {sigma:.4g}, where RDP bounds it by {bound:.4g}"
            asked.append(bound)
            return compute(self, delta, **kwargs)

        monkeypatch.setattr(PRVAccountant, "get_epsilon", spy)
        return asked

    yield limit
    calibrate_noise_multiplier.cache_clear()
    accountant._epsilon.cache_clear()


def test_the_largest_accepted_target_is_reached_without_trials_far_above_it(prv_trials):
    asked = prv_trials(GUARD * MAX_EPSILON)
    sigma = calibrate_noise_multiplier(MAX_EPSILON, DELTA, PLAN.sample_rate, PLAN.total_steps)
    reached = epsilon_of([(sigma, PLAN.sample_rate, PLAN.total_steps)], DELTA)
    assert (1 - TOLERANCE) * MAX_EPSILON <= reached <= MAX_EPSILON
    assert 1 <= len(asked) <= MAX_TRIALS + 1  # the floor, then the trials


def test_a_target_above_the_largest_accepted_is_refused_before_any_trial(prv_trials):
    asked = prv_trials(1.0)
    with pytest.raises(ValueError, match="target epsilon 1e\\+09 is above 100: no meaningful privacy"):
        calibrate_noise_multiplier(1e9, DELTA, PLAN.sample_rate, PLAN.total_steps)
    assert asked == []


def test_a_target_below_the_accountants_resolution_is_refused_and_one_just_above_is_met(prv_trials):
    prv_trials(1.0)
    floor = least_epsilon(DELTA, PLAN.sample_rate, PLAN.total_steps)
    # PRV's upper bound carries its error, up to 0.01, even where the mechanism leaks nothing.
    assert floor == epsilon_of([(SIGMA_MAX, PLAN.sample_rate, PLAN.total_steps)], DELTA)
    assert 0.005 < floor < 0.011
    with pytest.raises(ValueError, match=f"target epsilon 1e-06 is below {floor:.3g}, the least the prv accountant"):
        calibrate_noise_multiplier(1e-6, DELTA, PLAN.sample_rate, PLAN.total_steps)
    # At the floor itself, the answer is the very sigma whose epsilon the floor is.
    assert calibrate_noise_multiplier(floor, DELTA, PLAN.sample_rate, PLAN.total_steps) == SIGMA_MAX
    target = 1.01 * floor
    sigma = calibrate_noise_multiplier(target, DELTA, PLAN.sample_rate, PLAN.total_steps)
    assert sigma <= SIGMA_MAX
    assert epsilon_of([(sigma, PLAN.sample_rate, PLAN.total_steps)], DELTA) <= target
