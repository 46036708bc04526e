"""Accountant, calibration and budget guard; epsilon recomputed by independent accountants."""

import json

import dp_accounting
import pytest
from dp_accounting import pld, rdp

from privacy.dp.accountant import PrivacyAccountant, epsilon_of, merged
from privacy.dp.calibration import BudgetGuard, TrainingPlan, calibrate_noise_multiplier, default_delta

PLAN = TrainingPlan(public_units=400, expected_batch_units=20, rounds=4, local_epochs=1)  # 20 steps a round
DELTA = 1e-3


def _dp_accounting_epsilon(accountant, sample_rate: float, sigma: float, steps: int, delta: float) -> float:
    event = dp_accounting.PoissonSampledDpEvent(sample_rate, dp_accounting.GaussianDpEvent(sigma))
    accountant.compose(dp_accounting.SelfComposedDpEvent(event, steps))
    return accountant.get_epsilon(delta)


def test_default_delta_is_a_tenth_of_one_over_n_rounded_down_to_one_digit():
    assert default_delta(2900) == 3e-5  # 1 / 29000 = 3.45e-5
    assert default_delta(1000) == 1e-4  # exactly 1 / (10 n)
    assert default_delta(999) == 1e-4
    assert default_delta(1001) == 9e-5
    with pytest.raises(ValueError):
        default_delta(0)


def test_plan_counts_poisson_steps_so_an_epoch_visits_each_unit_once_in_expectation():
    assert PLAN.sample_rate == 0.05 and PLAN.steps_per_epoch == 20
    assert PLAN.steps_per_round == 20 and PLAN.total_steps == 80


@pytest.mark.slow
def test_a_calibrated_plan_ends_within_five_percent_below_the_target(target=1.0):
    sigma = calibrate_noise_multiplier(target, DELTA, PLAN.sample_rate, PLAN.total_steps)
    accountant = PrivacyAccountant()
    guard = BudgetGuard(target, DELTA)
    for _ in range(PLAN.rounds):
        assert guard.check(accountant, sigma, PLAN.sample_rate, PLAN.steps_per_round).allowed
        accountant.spend(sigma, PLAN.sample_rate, PLAN.steps_per_round)
    assert 0.95 * target <= accountant.epsilon(DELTA) <= target
    refused = guard.check(accountant, sigma, PLAN.sample_rate, PLAN.steps_per_round)
    assert not refused.allowed and refused.epsilon_after > target
    assert "budget guard" in refused.reason


def test_steps_of_one_mechanism_merge_so_a_split_history_equals_the_calibrated_one():
    history = [(1.1, 0.05, 40), (0.9, 0.05, 3), (1.1, 0.05, 40), (1.1, 0.05, 0)]
    assert merged(history) == [(1.1, 0.05, 80), (0.9, 0.05, 3)]
    split = PrivacyAccountant()
    for sigma, q, steps in history:
        split.spend(sigma, q, steps)
    assert split.epsilon(DELTA) == epsilon_of([(1.1, 0.05, 80), (0.9, 0.05, 3)], DELTA)
    assert PrivacyAccountant().epsilon(DELTA) == 0.0


def test_state_round_trips_through_json_and_continues():
    a = PrivacyAccountant()
    a.spend(1.0, 0.05, 40)
    b = PrivacyAccountant("rdp")
    b.load_state_dict(json.loads(json.dumps(a.state_dict())))
    assert b.mechanism == "prv" and b.epsilon(DELTA) == a.epsilon(DELTA)
    a.spend(1.0, 0.05, 40)
    b.spend(1.0, 0.05, 40)
    assert b.state_dict() == a.state_dict() and b.total_steps == 80
    with pytest.raises(ValueError):
        PrivacyAccountant("gdp")


@pytest.mark.parametrize("sigma, q, steps", [(0.8, 0.02, 600), (3.0, 0.05, 200)])
@pytest.mark.slow
def test_prv_agrees_with_dp_accounting_pld_and_rdp_bounds_it_from_above(sigma, q, steps):
    ours = epsilon_of([(sigma, q, steps)], 1e-4)
    tight = _dp_accounting_epsilon(pld.PLDAccountant(), q, sigma, steps, 1e-4)
    loose = _dp_accounting_epsilon(rdp.RdpAccountant(), q, sigma, steps, 1e-4)
    # Opacus returns PRV's upper bound, within eps_error = 0.01 of the true value; PLD's
    # default discretisation is pessimistic by about 1e-4 per composition's worth.
    assert ours == pytest.approx(tight, abs=0.03)
    assert loose >= ours
    assert epsilon_of([(sigma, q, steps)], 1e-4, "rdp") == pytest.approx(loose, rel=0.02)
