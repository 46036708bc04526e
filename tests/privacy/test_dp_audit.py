"""benchmarks/dp_audit.py: the canary audit's statistics, its power to fail, and the report.

Every audit here draws from a SecureRandom with a fixed key, so the numbers are the same
on every run (a fixed key is for tests only: it makes the stream predictable).
"""

import importlib.util
import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from audit.ledger import PrivacyLedger
from audit.report import write_report
from audit.run_dir import open_run
from privacy.dp.accountant import epsilon_of
from privacy.dp.calibration import TrainingPlan
from privacy.dp.engine import PrivacyEngine
from privacy.dp.noise import SecureRandom

REPO = Path(__file__).resolve().parents[2]


def _load_dp_audit():
    # By path: site-packages holds an unrelated top-level "benchmarks" package.
    spec = importlib.util.spec_from_file_location("dp_audit", REPO / "benchmarks" / "dp_audit.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


dp_audit = _load_dp_audit()
TRIALS = 4000


def key(n: int) -> SecureRandom:
    return SecureRandom(bytes([n]) * 32)


def accountant_epsilon(q: float, sigma: float, steps: int, delta: float) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # PRV's log(1 - q) at q = 1
        return epsilon_of([(sigma, q, steps)], delta)


# -- (c) Clopper-Pearson ------------------------------------------------------------------


def test_clopper_pearson_matches_known_values():
    # No successes: the upper end solves (1 - p)^n = alpha / 2, about 3.69 / n at n = 20000.
    lower, upper = dp_audit.clopper_pearson(0, 20_000)
    assert lower == 0.0 and upper == pytest.approx(1 - 0.025 ** (1 / 20_000), rel=1e-10)
    assert 20_000 * upper == pytest.approx(3.689, abs=1e-3)
    lower, upper = dp_audit.clopper_pearson(20, 20)
    assert upper == 1.0 and lower == pytest.approx(0.025 ** (1 / 20), rel=1e-10)
    # 5 of 20: the textbook exact interval (0.0866, 0.4910).
    lower, upper = dp_audit.clopper_pearson(5, 20)
    assert (round(float(lower), 4), round(float(upper), 4)) == (0.0866, 0.4910)
    # The ceiling of a bound from 10000 evaluation trials with no errors: log(n / 3.69).
    assert dp_audit.max_measurable_epsilon(10_000, 1e-5) == pytest.approx(math.log(10_000 / 3.689), abs=2e-3)


def test_the_bound_is_the_dp_inequality_at_the_upper_ends():
    fp, fn, n, delta = 3, 500, 1000, 1e-5
    by_fpr, by_fnr = dp_audit.epsilon_bounds(fp, n, fn, n, delta)
    fpr_hi = dp_audit.clopper_pearson(fp, n)[1]
    fnr_hi = dp_audit.clopper_pearson(fn, n)[1]
    assert by_fpr == pytest.approx(math.log((1 - delta - fnr_hi) / fpr_hi))
    assert by_fnr == pytest.approx(math.log((1 - delta - fpr_hi) / fnr_hi))


# -- the mechanism is the trainer's -------------------------------------------------------


def test_the_canary_is_sampled_and_noised_by_the_trainers_own_code(monkeypatch):
    # The calibration (seconds of PRV) has no part in the sampling compared here.
    monkeypatch.setattr("privacy.dp.engine.calibrate_noise_multiplier", lambda *args: 1.5)
    mechanism = dp_audit.Mechanism(sample_rate=0.1, noise_multiplier=1.5, max_grad_norm=0.7, steps=1)
    plan = TrainingPlan(public_units=500, expected_batch_units=50, rounds=1, local_epochs=1)
    engine = PrivacyEngine(
        target_epsilon=5.0, delta=1e-5, max_grad_norm=0.7, plan=plan, privacy_unit="trajectory", random=key(1)
    )
    assert engine.sample_rate == mechanism.sample_rate
    included = dp_audit.CanarySteps(mechanism, key(1)).included(500)
    np.testing.assert_array_equal(np.flatnonzero(included), engine.sample_units(500))
    # The noise: SecureRandom.gaussian_noise with std sigma * C, added to a float32 sum.
    summed = torch.from_numpy(included).float() * 0.7
    observed = dp_audit.CanarySteps(mechanism, key(2)).noised(summed)
    expected = summed + torch.from_numpy(key(2).gaussian_noise(500, 1.5 * 0.7)).float()
    assert observed.dtype == torch.float32
    torch.testing.assert_close(observed, expected, rtol=0, atol=0)


def test_the_statistic_is_the_exact_log_likelihood_ratio():
    mechanism = dp_audit.Mechanism(0.3, 2.0, 1.5, 2)
    y = torch.tensor([[0.4, -1.0]], dtype=torch.float32)
    std = 2.0 * 1.5
    density = lambda v, mean: math.exp(-((v - mean) ** 2) / (2 * std**2))  # noqa: E731
    expected = sum(math.log((0.7 * density(v, 0) + 0.3 * density(v, 1.5)) / density(v, 0)) for v in y[0].tolist())
    assert float(dp_audit.log_likelihood_ratio(y, mechanism)[0]) == pytest.approx(expected, rel=1e-12)


# -- (a) an honest mechanism stays below the accountant ------------------------------------


@pytest.mark.parametrize("q, sigma, steps", [(0.2, 3.0, 10), (0.3, 2.0, 10), (1.0, 1.0, 1)])
def test_the_bound_of_an_honest_mechanism_is_within_the_accountants_epsilon(q, sigma, steps):
    delta = 1e-5
    claimed = accountant_epsilon(q, sigma, steps, delta)
    result = dp_audit.audit_claim(dp_audit.Mechanism(q, sigma, 1.0, steps), claimed, delta, TRIALS, random=key(0))
    assert 0.0 <= result["epsilon_lower_bound"] <= claimed
    assert result["lower_bound_within_claim"]
    test = result["test"]
    assert test["evaluation_trials_per_world"] == TRIALS // 2  # the other half chose the threshold
    assert test["fpr_upper"] >= test["fpr"] and test["fnr_upper"] >= test["fnr"]


# -- (b) the audit can fail ---------------------------------------------------------------


def test_a_claim_far_below_the_mechanisms_leakage_fails():
    # sigma 0.2 at q 0.5 over 5 steps is epsilon ~ 96; claiming 1 must fail the audit.
    result = dp_audit.audit_claim(dp_audit.Mechanism(0.5, 0.2, 1.0, 5), 1.0, 1e-5, TRIALS, random=key(0))
    assert result["epsilon_lower_bound"] > 3.0
    assert result["power_check_exceeds_claim"]
    assert not result["lower_bound_within_claim"] and not result["passed"]


def test_an_honest_claim_passes_and_its_power_check_exceeds_it():
    delta = 1e-5
    claimed = accountant_epsilon(0.3, 2.0, 10, delta)  # about 2.43
    result = dp_audit.audit_claim(dp_audit.Mechanism(0.3, 2.0, 1.0, 10), claimed, delta, TRIALS, random=key(0))
    assert result["power_check_noise_multiplier"] == pytest.approx(0.8)
    assert result["power_check_lower_bound"] > claimed > result["epsilon_lower_bound"]
    assert result["passed"]


def test_too_few_trials_to_exceed_the_claim_cannot_pass():
    # 200 trials: 100 to evaluate, so no bound exceeds log(100 / 3.69) ~ 3.3 < the claim 5.
    result = dp_audit.audit_claim(dp_audit.Mechanism(0.5, 0.2, 1.0, 5), 5.0, 1e-5, 200, random=key(0))
    assert result["max_measurable_epsilon"] < 5.0
    assert not result["power_check_exceeds_claim"] and not result["passed"]
    assert "cannot pass" in result["note"]


# -- the command line and (d) the report ----------------------------------------------------

Q, SIGMA, STEPS, DELTA = 0.3, 2.0, 10, 1e-5


def _dp_run(path: Path) -> Path:
    """A minimal DP run directory: two identical clients, one round of STEPS steps."""
    path.mkdir()
    (path / "config.yaml").write_text("seed: 0\n")
    ledger = PrivacyLedger(path / "ledger.jsonl")
    epsilon = accountant_epsilon(Q, SIGMA, STEPS, DELTA)
    privacy = {
        "unit": "trajectory",
        "adjacency": "add/remove one trajectory",
        "target_epsilon": 3.0,
        "delta": DELTA,
        "accountant": "opacus.prv",
    }
    ledger.append("run_start", config={}, secagg=True, privacy=privacy, software_version=None, git_commit=None)
    for client in (0, 1):
        ledger.append(
            "dp_round",
            client=client,
            round=1,
            privacy_unit="trajectory",
            adjacency="add/remove one trajectory",
            sample_rate=Q,
            noise_multiplier=SIGMA,
            max_grad_norm=1.0,
            steps=STEPS,
            total_steps=STEPS,
            delta=DELTA,
            epsilon=epsilon,
            target_epsilon=3.0,
            accountant="opacus.prv",
            skipped=False,
            reason="trained",
        )
    ledger.append("round", round=1, included=[0, 1], skipped=False, reason=None)
    return path


def test_the_report_says_how_to_audit_a_dp_run(tmp_path):
    run = _dp_run(tmp_path / "run")
    text = write_report(open_run(run), "md", None)
    assert f"`python benchmarks/dp_audit.py {run}`" in text


def test_a_run_directory_is_audited_and_the_report_shows_the_bound(tmp_path, capsys):
    run = _dp_run(tmp_path / "run")
    assert dp_audit.main([str(run), "--trials", str(TRIALS), "--jobs", "1"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads((run / "dp_audit.json").read_text())
    clients = printed["clients"]
    assert [c["client"] for c in clients] == [0, 1] and clients[0]["audited_with"] == [0, 1]
    for client in clients:
        assert (client["sample_rate"], client["noise_multiplier"], client["steps"]) == (Q, SIGMA, STEPS)
        assert client["trials_per_world"] == TRIALS and client["confidence"] == 0.95
        assert client["epsilon_lower_bound"] <= client["claimed_epsilon"]
        assert set(client) >= {
            "delta",
            "power_check_noise_multiplier",
            "power_check_lower_bound",
            "power_check_exceeds_claim",
            "passed",
        }
    bound = f"measured lower bound {clients[1]['epsilon_lower_bound']:.2f} (95% confidence, {TRIALS} trials per world)"
    for fmt in ("md", "html", "json"):
        text = write_report(open_run(run), fmt, None)
        assert f"client 1: claimed epsilon {clients[1]['claimed_epsilon']:.3f} at delta 1e-05, " + bound in text
    assert "STALE" not in text
    # A later resume adds steps: the audited numbers no longer describe the run.
    audited = json.loads((run / "dp_audit.json").read_text())
    audited["clients"][0]["steps"] = STEPS - 1
    (run / "dp_audit.json").write_text(json.dumps(audited))
    assert "STALE" in write_report(open_run(run), "md", None)


def test_explicit_settings_default_the_claim_to_the_accountant(capsys):
    argv = [
        "--sample-rate",
        str(Q),
        "--noise-multiplier",
        str(SIGMA),
        "--steps",
        str(STEPS),
        "--delta",
        str(DELTA),
        "--trials",
        "400",
        "--jobs",
        "1",
    ]
    assert dp_audit.main(argv) == 0
    (client,) = json.loads(capsys.readouterr().out)["clients"]
    assert client["claimed_epsilon"] == pytest.approx(accountant_epsilon(Q, SIGMA, STEPS, DELTA))


def test_errors_are_one_line_without_a_traceback(tmp_path, capsys):
    assert dp_audit.main([str(tmp_path / "missing")]) == 2
    non_dp = tmp_path / "non_dp"
    non_dp.mkdir()
    PrivacyLedger(non_dp / "ledger.jsonl").append(
        "run_start", config={}, secagg=True, privacy={"unit": None}, software_version=None, git_commit=None
    )
    assert dp_audit.main([str(non_dp)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "is not a directory" in err[0] and "no dp_round entries" in err[1]
    assert not (non_dp / "dp_audit.json").exists()


# -- the white-box audit ------------------------------------------------------------------


def test_the_computed_distribution_of_the_statistic_gives_the_accountants_epsilon():
    # The thresholds are planned from S's exact distribution; its tradeoff's best epsilon is
    # the mechanism's own, so it must agree with the accountant (PRV, an upper bound).
    q, sigma, steps, delta = 0.3, 1.0, 10, 1e-5
    plan = dp_audit.plan_white_box(dp_audit.Mechanism(q, sigma, 1.0, steps), delta, 100_000, 10_000)
    claimed = accountant_epsilon(q, sigma, steps, delta)
    assert claimed - 0.1 <= plan.exact_epsilon <= claimed + 0.02
    assert plan.predicted_bound < plan.exact_epsilon
    assert len(plan.thresholds) == dp_audit.WHITE_BOX_THRESHOLDS


def test_a_small_white_box_run_stays_below_the_claim():
    q, sigma, steps, delta = 0.3, 1.0, 10, 1e-5
    claimed = accountant_epsilon(q, sigma, steps, delta)  # about 4.2
    mechanism = dp_audit.Mechanism(q, sigma, 1.0, steps)
    result = dp_audit.white_box_audit(mechanism, claimed, delta, 40_000, random=key(3))
    assert 0.0 < result["epsilon_lower_bound"] <= claimed
    assert result["lower_bound_within_claim"]
    assert (result["trials_without_canary"], result["trials_with_canary"]) == (40_000, 4_000)
    best = result["best_threshold"]
    assert best["fpr_upper"] >= best["fpr"] and best["epsilon_lower_bound"] == result["epsilon_lower_bound"]
    # The bound is the DP inequality at the union-bounded Clopper-Pearson ends.
    level = 1 - 0.05 / dp_audit.WHITE_BOX_THRESHOLDS
    assert best["fpr_upper"] == pytest.approx(
        float(dp_audit.clopper_pearson(best["false_positives"], 40_000, level)[1])
    )
    assert result["epsilon_lower_bound"] == pytest.approx(math.log((1 - delta - best["fnr_upper"]) / best["fpr_upper"]))
    gdp = result["gdp_estimate"]
    assert "NOT a sound bound" in gdp["assumption"] and gdp["mu"] > 0 and gdp["epsilon"] > 0


def test_without_noise_the_white_box_statistic_separates_the_worlds():
    # sigma 1e-3: a step that samples the canary is unmistakable, and with q 0.5 over 20
    # steps every world-1 trial but (1/2)^20 of them samples it; no world-0 trial looks so.
    mechanism = dp_audit.Mechanism(0.5, 1e-3, 1.0, 20)
    result = dp_audit.white_box_audit(mechanism, 1.0, 1e-5, 20_000, present_trials=20_000, random=key(4))
    best = result["best_threshold"]
    assert best["false_positives"] == 0 and best["power"] == 1.0
    assert result["epsilon_lower_bound"] == pytest.approx(result["max_measurable_epsilon"])
    assert result["epsilon_lower_bound"] > 8.0 and not result["lower_bound_within_claim"]


def test_the_gdp_conversion_matches_known_values():
    # mu-GDP at delta: mu 1 gives epsilon 3.77 at delta 1e-5 (solved the other way round here).
    from scipy.stats import norm

    for mu, delta in [(1.0, 1e-5), (2.0, 3e-5)]:
        eps = dp_audit.gdp_epsilon(mu, delta)
        assert norm.cdf(-eps / mu + mu / 2) - math.exp(eps) * norm.cdf(-eps / mu - mu / 2) == pytest.approx(delta)
    assert dp_audit.gdp_epsilon(0.0, 1e-5) == 0.0


def test_the_white_box_audit_on_the_command_line(capsys):
    argv = ["--sample-rate", "0.3", "--noise-multiplier", "2", "--steps", "10", "--delta", "1e-5"]
    assert dp_audit.main(argv + ["--white-box-only", "--white-box-trials", "2000", "--jobs", "1"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["clients"] == [] and printed["machine"]["cpus"] >= 1
    (white,) = printed["white_box"]
    assert white["trials_without_canary"] == 2000 and white["epsilon_lower_bound"] <= white["claimed_epsilon"]
