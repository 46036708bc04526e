"""White-box canary audits of DP-SGD as the trainer runs it; prints one JSON object.

    python benchmarks/dp_audit.py                         # the plan: default grid-world, epsilon 8, both audits
    python benchmarks/dp_audit.py --white-box-only --white-box-trials 30000000 [--rounds 40]
    python benchmarks/dp_audit.py RUN_DIR                 # every DP client of a run
    python benchmarks/dp_audit.py RUN_DIR --white-box     # and the white-box audit of each mechanism
    python benchmarks/dp_audit.py RUN_DIR --client 0 --trials 100000
    python benchmarks/dp_audit.py --sample-rate 0.09 --noise-multiplier 2.0 --steps 1440 \\
        --delta 1e-4 [--epsilon 8]                        # explicit settings, no run

With RUN_DIR the settings are read from the run's ledger (``dp_round`` entries, per
client: ``sample_rate`` q, ``noise_multiplier`` sigma, ``max_grad_norm`` C, the last
entry's ``total_steps`` T, ``delta`` and the claimed cumulative ``epsilon``) and the JSON
is also written to RUN_DIR/dp_audit.json, which ``fedskill-secure report`` shows. Clients
with the same (q, sigma, C, T, delta) run one identical mechanism and share one audit.

What is audited. One canary unit whose clipped gradient is C along one coordinate that no
other unit's gradient touches (or that the adversary knows and subtracts: the white-box,
"Dirac canary" setting). Over T steps the adversary sees that coordinate of the noised
gradient sum, y_t. World 0 (canary absent): y_t = noise. World 1 (canary present):
y_t = C * b_t + noise, b_t ~ Bernoulli(q). The randomness is the trainer's own code on
the project's CSPRNG, not a re-implementation: b_t is drawn by
``PrivacyEngine.sample_units`` (one ``SecureRandom.bernoulli`` per unit and step) and y_t
is ``p.grad`` after ``SecureDPOptimizer.add_noise`` (``SecureRandom.gaussian_noise`` with
std sigma * C, added to a float32 sum), in blocks of many (trial, step) pairs at a time.
The optimizer's later division by the expected batch size is a known constant
(post-processing) and is left out.

The test. The exact log-likelihood ratio of world 1 to world 0,
    S = sum_t log((1 - q) + q * exp((2 y_t C - C^2) / (2 sigma^2 C^2))),
is the most powerful statistic (Neyman-Pearson); the guess is "present" when S > tau.
(eps, delta)-DP implies FPR + e^eps FNR >= 1 - delta and FNR + e^eps FPR >= 1 - delta, so
    eps >= log((1 - delta - FNR) / FPR)   and   eps >= log((1 - delta - FPR) / FNR).
Honest thresholding: each world's trials are split in two halves. The direction and tau
are chosen on the first half only (the most conservative tau, i.e. furthest into the
tail, whose first-half bound is within ``MARGIN`` of the best there: a tau at the very
edge of the first half's tail lets false positives in on the second), and the bound is
computed on the second half alone, with the 95% two-sided Clopper-Pearson upper ends of
FPR and FNR (each a one-sided 97.5% bound, so both hold at once with probability at least
95%). The first half's own, optimistically biased, bound is printed beside it.

The power check runs the same audit with sigma scaled by 0.4, a mechanism far weaker
than the claim: its lower bound must exceed the claimed epsilon, or the audit could not
have failed. With n evaluation trials and no errors the Clopper-Pearson upper FPR is
about 3.69 / n, so no bound can exceed about log(n / 3.69) (``max_measurable_epsilon``).

``passed``: the bound is at most the claimed epsilon and the power check exceeds it.
What a pass shows: this implementation of Poisson sampling and noise (CSPRNG, float32)
leaks no more than the accountant says, as far as this canary and this test at this
trial count can tell. It is a lower bound, not a proof, and it does not test the
per-unit gradients and clipping of a real model (the canary is clipped by construction).

The white-box audit (``white_box_audit``; the default with no RUN_DIR, with ``--white-box``
beside the above). The same canary, observation, statistic and bound, measured where the
bound is decided: for an epsilon-8 claim the useful tests have FPR near 1e-7, so the
split-half audit's tens of thousands of trials cannot resolve them. Here the thresholds
are fixed before any trial is drawn, from the exact distribution of S computed from
(q, sigma, T) alone (one step's law of the per-step log-likelihood ratio, raised to the T-th
convolution power by FFT, ``llr_distribution``; its tradeoff reproduces the accountant's
epsilon, a test checks it), so every trial measures; world 0 gets ten times the trials of
world 1 (its rare false positives decide the bound); and 5 thresholds around the planned
best are each bounded at Clopper-Pearson confidence 1 - 0.05 / 5, so the largest of the
five is a 95% lower bound (union bound). The trials are drawn by the same ``CanarySteps``
(the trainer's sampling and ``add_noise``), ``--white-box-trials`` of them without the
canary (100 million by default: about 10 minutes at 72 steps on 2 cores), in ``--jobs``
processes with fresh CSPRNG keys; only counts and moments are kept. Beside the bound, and
labelled as resting on an assumption the mechanism does not meet exactly, a Gaussian-DP
estimate: mu from S's means and pooled standard deviation, converted to epsilon at delta.

With no RUN_DIR and no explicit settings the audited mechanism is the project's plan
(``fedskill.config.dp_plan.training_plan`` of the default grid-world configuration with
``federation.rounds`` = ``--rounds``, 2 by default: 72 steps; sigma from
``privacy.dp.calibration.calibrate_noise_multiplier`` at ``--target-epsilon`` 8).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from audit.schema import DP_AUDIT_FILE, LEDGER_FILE, LedgerKind
from privacy.dp.engine import poisson_sample
from privacy.dp.noise import SecureRandom
from privacy.dp.optimizer import SecureDPOptimizer

DEFAULT_TRIALS = 60_000  # per world; half choose the threshold, half measure
CONFIDENCE = 0.95
POWER_SCALE = 0.4
MARGIN = 0.1  # threshold choice: the most conservative tau within this of the best first-half bound
BLOCK_VALUES = 1 << 19  # (trial, step) pairs drawn per CSPRNG call


class AuditError(Exception):
    """A one-line reason the audit cannot run (printed without a traceback, exit code 2)."""


@dataclass(frozen=True)
class Mechanism:
    """T steps of the Poisson-subsampled Gaussian mechanism on one unit's clipped gradient."""

    sample_rate: float  # q
    noise_multiplier: float  # sigma: the noise std is sigma * max_grad_norm
    max_grad_norm: float  # C, and the canary's clipped gradient norm
    steps: int  # T

    def scaled(self, factor: float) -> "Mechanism":
        return Mechanism(self.sample_rate, self.noise_multiplier * factor, self.max_grad_norm, self.steps)


# -- the trainer's randomness on the canary's coordinate ---------------------------------


class CanarySteps:
    """``n`` (trial, step) observations of the canary's coordinate at once, drawn by the
    trainer's own sampling (``PrivacyEngine.sample_units``, i.e. ``poisson_sample``) and noising
    (``SecureDPOptimizer.add_noise``) code on ``random``."""

    def __init__(self, mechanism: Mechanism, random: SecureRandom) -> None:
        self.mechanism = mechanism
        self.random = random

    def included(self, n: int) -> np.ndarray:
        """b: whether the canary is in each step's Poisson sample. ``sample_units`` draws one
        Bernoulli(q) per unit of a step with ``poisson_sample``; here the n "units" are n
        independent (trial, step) draws for the canary, from the same call on the same CSPRNG."""
        included = np.zeros(n, dtype=bool)
        included[poisson_sample(self.random, n, self.mechanism.sample_rate)] = True
        return included

    def noised(self, summed: torch.Tensor) -> torch.Tensor:
        """``p.grad`` after the DP optimizer's noise step, for a float32 parameter whose
        clipped-gradient sum is ``summed`` (one entry per (trial, step))."""
        param = torch.nn.Parameter(torch.zeros(len(summed), dtype=torch.float32))
        optimizer = SecureDPOptimizer(
            torch.optim.SGD([param], lr=0.0),
            noise_multiplier=self.mechanism.noise_multiplier,
            max_grad_norm=self.mechanism.max_grad_norm,
            expected_batch_size=1.0,
            random=self.random,
        )
        setattr(param, "summed_grad", summed.to(torch.float32))  # Opacus's attribute, not torch's
        optimizer.add_noise()
        noised = param.grad
        assert noised is not None, "add_noise sets p.grad"
        return noised

    def observe(self, n: int, present: bool) -> torch.Tensor:
        """y for n (trial, step) pairs: noise alone (world 0) or C * b + noise (world 1)."""
        summed = torch.zeros(n, dtype=torch.float32)
        if present:
            summed = torch.from_numpy(self.included(n)).to(torch.float32) * self.mechanism.max_grad_norm
        return self.noised(summed)


def log_likelihood_ratio(y: torch.Tensor, mechanism: Mechanism) -> torch.Tensor:
    """Per row of ``y`` (trials x steps): sum_t log((1-q) + q exp((2 y C - C^2) / (2 sigma^2 C^2)))."""
    q, c, std = mechanism.sample_rate, mechanism.max_grad_norm, mechanism.noise_multiplier * mechanism.max_grad_norm
    exponent = (2.0 * y.to(torch.float64) * c - c * c) / (2.0 * std * std)
    log_absent = torch.tensor(math.log1p(-q) if q < 1.0 else -math.inf, dtype=torch.float64)
    return torch.logaddexp(log_absent, math.log(q) + exponent).sum(dim=1)


def statistics_of(
    mechanism: Mechanism, present: bool, trials: int, random: SecureRandom, block_values: int = BLOCK_VALUES
) -> np.ndarray:
    """The test statistic S of ``trials`` independent runs of the mechanism in one world."""
    steps = CanarySteps(mechanism, random)
    per_block = max(1, block_values // mechanism.steps)
    out = np.empty(trials)
    for start in range(0, trials, per_block):
        k = min(per_block, trials - start)
        y = steps.observe(k * mechanism.steps, present).view(k, mechanism.steps)
        out[start : start + k] = log_likelihood_ratio(y, mechanism).numpy()
    return out


# -- statistics ---------------------------------------------------------------------------


def clopper_pearson(k, n: int, confidence: float = CONFIDENCE) -> tuple[np.ndarray, np.ndarray]:
    """Two-sided exact binomial interval for k successes in n trials (arrays allowed)."""
    from scipy.special import betaincinv  # scipy comes with dp_accounting

    k = np.asarray(k, dtype=np.float64)
    alpha = 1.0 - confidence
    with np.errstate(invalid="ignore", divide="ignore"):
        lower = np.where(k <= 0, 0.0, betaincinv(np.maximum(k, 1e-300), n - k + 1, alpha / 2))
        upper = np.where(k >= n, 1.0, betaincinv(k + 1, np.maximum(n - k, 1e-300), 1 - alpha / 2))
    return lower, upper


def epsilon_bounds(
    fp, n0: int, fn, n1: int, delta: float, confidence: float = CONFIDENCE
) -> tuple[np.ndarray, np.ndarray]:
    """The two lower bounds on epsilon, log((1-delta-FNR+)/FPR+) and log((1-delta-FPR+)/FNR+),
    from the Clopper-Pearson upper ends FPR+ and FNR+ (-inf when vacuous)."""
    fpr_hi = clopper_pearson(fp, n0, confidence)[1]
    fnr_hi = clopper_pearson(fn, n1, confidence)[1]
    with np.errstate(divide="ignore"):
        present = np.log(np.maximum(1.0 - delta - fnr_hi, 0.0)) - np.log(fpr_hi)
        absent = np.log(np.maximum(1.0 - delta - fpr_hi, 0.0)) - np.log(fnr_hi)
    return present, absent


def errors(absent: np.ndarray, present: np.ndarray, tau) -> tuple[np.ndarray, np.ndarray]:
    """False positives (world-0 trials with S > tau) and false negatives (world-1, S <= tau)."""
    absent, present = np.sort(absent), np.sort(present)
    fp = len(absent) - np.searchsorted(absent, tau, side="right")
    fn = np.searchsorted(present, tau, side="right")
    return fp, fn


@dataclass(frozen=True)
class Threshold:
    direction: str  # "fpr" for log((1-delta-FNR)/FPR), "fnr" for the symmetric form
    tau: float
    selection_bound: float  # on the half it was chosen on (biased upwards)


def select_threshold(
    absent: np.ndarray, present: np.ndarray, delta: float, confidence: float = CONFIDENCE, margin: float = MARGIN
) -> Threshold:
    """The direction and tau of the best bound on these trials, moved as far into the tail
    as costs at most ``margin``: larger tau for the FPR form, smaller for the FNR form."""
    candidates = np.unique(np.concatenate([absent, present]))
    fp, fn = errors(absent, present, candidates)
    by_fpr, by_fnr = epsilon_bounds(fp, len(absent), fn, len(present), delta, confidence)
    if by_fpr.max() >= by_fnr.max():
        best = by_fpr.max()
        return Threshold("fpr", float(candidates[by_fpr >= best - margin].max()), float(best))
    best = by_fnr.max()
    return Threshold("fnr", float(candidates[by_fnr >= best - margin].min()), float(best))


def evaluate(
    absent: np.ndarray, present: np.ndarray, threshold: Threshold, delta: float, confidence: float = CONFIDENCE
) -> dict:
    fp, fn = errors(absent, present, threshold.tau)
    n0, n1 = len(absent), len(present)
    by_fpr, by_fnr = epsilon_bounds(fp, n0, fn, n1, delta, confidence)
    bound = float(by_fpr if threshold.direction == "fpr" else by_fnr)
    return {
        "epsilon_lower_bound": max(0.0, bound),
        "form": "log((1-delta-FNR_upper)/FPR_upper)"
        if threshold.direction == "fpr"
        else "log((1-delta-FPR_upper)/FNR_upper)",
        "threshold": threshold.tau,
        "false_positives": int(fp),
        "false_negatives": int(fn),
        "evaluation_trials_per_world": n0,
        "fpr": fp / n0,
        "fpr_upper": float(clopper_pearson(fp, n0, confidence)[1]),
        "fnr": fn / n1,
        "fnr_upper": float(clopper_pearson(fn, n1, confidence)[1]),
        "selection_half_bound": max(0.0, threshold.selection_bound),
    }


def max_measurable_epsilon(n: int, delta: float, confidence: float = CONFIDENCE) -> float:
    """The bound with no errors at all in n evaluation trials per world: the ceiling."""
    return float(epsilon_bounds(0, n, 0, n, delta, confidence)[0])


def bound_of(absent: np.ndarray, present: np.ndarray, delta: float, confidence: float = CONFIDENCE) -> dict:
    """Both worlds' statistics: the threshold from the first half of each, the bound from the second."""
    half = len(absent) // 2
    threshold = select_threshold(absent[:half], present[:half], delta, confidence)
    return evaluate(absent[half:], present[half:], threshold, delta, confidence)


def _worker_statistics(task: tuple[Mechanism, bool, int]) -> np.ndarray:
    """In a worker process, with its own CSPRNG key: never a copy of the parent's stream."""
    torch.set_num_threads(1)
    mechanism, present, trials = task
    return statistics_of(mechanism, present, trials, SecureRandom())


def audit_claim(
    mechanism: Mechanism,
    claimed_epsilon: float,
    delta: float,
    trials: int,
    power_scale: float = POWER_SCALE,
    random: SecureRandom | None = None,
    confidence: float = CONFIDENCE,
    jobs: int = 1,
) -> dict:
    """The audit of the mechanism, its power check (sigma x ``power_scale``), and whether
    the claim passes. ``jobs`` > 1 draws the four (mechanism, world) sets of trials in that
    many processes, each with a fresh CSPRNG key; ``random`` (a fixed key, for tests) only
    in this process."""
    if trials < 4:
        raise AuditError(f"--trials must be at least 4, got {trials}")
    start = time.perf_counter()
    weak = mechanism.scaled(power_scale)
    tasks = [(m, present, trials) for m in (mechanism, weak) for present in (False, True)]
    if jobs > 1 and random is None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # fork: the parent has run no torch kernel yet, and the workers inherit the imports
        with ProcessPoolExecutor(min(jobs, len(tasks)), mp_context=multiprocessing.get_context("fork")) as pool:
            stats = list(pool.map(_worker_statistics, tasks))
    else:
        random = random or SecureRandom()
        stats = [statistics_of(m, present, n, random) for m, present, n in tasks]
    measured = bound_of(stats[0], stats[1], delta, confidence)
    power = bound_of(stats[2], stats[3], delta, confidence)
    bound, power_bound = measured["epsilon_lower_bound"], power["epsilon_lower_bound"]
    ceiling = max_measurable_epsilon(trials - trials // 2, delta, confidence)
    result = {
        "claimed_epsilon": claimed_epsilon,
        "delta": delta,
        "sample_rate": mechanism.sample_rate,
        "noise_multiplier": mechanism.noise_multiplier,
        "max_grad_norm": mechanism.max_grad_norm,
        "steps": mechanism.steps,
        "trials_per_world": trials,
        "epsilon_lower_bound": bound,
        "confidence": confidence,
        "lower_bound_within_claim": bound <= claimed_epsilon,
        "test": measured,
        "power_check_scale": power_scale,
        "power_check_noise_multiplier": weak.noise_multiplier,
        "power_check_lower_bound": power_bound,
        "power_check_exceeds_claim": power_bound > claimed_epsilon,
        "power_check_test": power,
        "max_measurable_epsilon": ceiling,
        "passed": bound <= claimed_epsilon and power_bound > claimed_epsilon,
        "seconds": round(time.perf_counter() - start, 1),
    }
    if ceiling <= claimed_epsilon:
        result["note"] = (
            f"with {trials} trials per world no bound can exceed {ceiling:.2f} <= the claim, so the power check "
            f"cannot pass: use --trials {trials_needed(claimed_epsilon, delta, confidence)} or more"
        )
    return result


def trials_needed(epsilon: float, delta: float, confidence: float = CONFIDENCE) -> int:
    """Trials per world (both halves) whose evaluation half could measure more than ``epsilon``."""
    n = 2
    while max_measurable_epsilon(n, delta, confidence) <= epsilon + 0.5:  # 0.5: room for a few errors
        n = math.ceil(n * 1.1)
    return 2 * n


# -- the white-box audit: every trial evaluates, thresholds fixed before any draw ----------
#
# The auditor sees the canary coordinate of every step's released (clipped, summed, noised)
# gradient, as above. What differs from ``audit_claim``: the thresholds are not chosen on
# half of the trials but in advance, from the exact distribution of S computed numerically
# from (q, sigma, T) alone (``llr_distribution``), so they are independent of every trial
# and all trials measure; world 0 (whose rare false positives decide the bound) gets more
# trials than world 1; and a few thresholds are tried with a union bound (each
# Clopper-Pearson interval at confidence 1 - 0.05 / K), so a model error in the planning
# costs a little, not the soundness.

WHITE_BOX_THRESHOLDS = 5  # tried at once, each at confidence 1 - (1 - CONFIDENCE) / this
WHITE_BOX_SPACING = 0.25  # between the planned thresholds, in units of S
WHITE_BOX_BLOCK_VALUES = 1 << 20
WHITE_BOX_PRESENT_FRACTION = 0.1  # world-1 trials per world-0 trial
FFT_POINTS = 1 << 21  # the grid of the numerical distribution of S
WHITE_BOX_TRIALS = 100_000_000  # without the canary; ~10 minutes at 72 steps on 2 cores
PLAN_ROUNDS = 2  # the audited plan: 2 rounds x 3 local epochs x 12 steps = 72 steps


def llr_distribution(mechanism: Mechanism, points: int = FFT_POINTS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The distribution of S = sum_t f(y_t) in both worlds on a grid, computed (not sampled):
    one step's f(y) under N(0, s^2) binned, its world-1 law the same bins tilted by e^f
    (f is the exact per-step log-likelihood ratio, so p1 = e^f p0), each raised to the T-th
    convolution power by FFT. Returns the grid of S and the two probability vectors."""
    from scipy.stats import norm

    c, steps = mechanism.max_grad_norm, mechanism.steps
    std = mechanism.noise_multiplier * c
    y = np.linspace(-10.0 * std, 10.0 * std + c, 400_001)
    weight = norm.pdf(y, 0.0, std)
    f = log_likelihood_ratio(torch.from_numpy(y).view(-1, 1), mechanism).numpy()
    width = max((f.max() - f.min()) * steps / (points - 1), 1e-4)
    bins = np.round((f - f.min()) / width).astype(np.int64)
    p0 = np.bincount(bins, weights=weight).astype(np.float64)
    p0 /= p0.sum()
    grid = f.min() + width * np.arange(len(p0))
    log_p1 = np.where(p0 > 0, np.log(np.maximum(p0, 1e-300)) + grid, -np.inf)
    p1 = np.exp(log_p1 - log_p1.max())
    p1 /= p1.sum()
    length = (len(p0) - 1) * steps + 1
    size = 1 << math.ceil(math.log2(length))
    out = []
    for step in (p0, p1):
        total = np.maximum(np.fft.irfft(np.fft.rfft(step, size) ** steps, size)[:length], 0.0)
        out.append(total / total.sum())
    return steps * f.min() + width * np.arange(length), out[0], out[1]


@dataclass(frozen=True)
class WhiteBoxPlan:
    thresholds: tuple[float, ...]
    predicted_bound: float  # expected bound at the planned counts, from the computed distribution
    predicted_fpr: float
    predicted_power: float
    exact_epsilon: float  # sup over thresholds of the computed tradeoff: what the test could reach


def plan_white_box(
    mechanism: Mechanism, delta: float, absent: int, present: int, confidence: float = CONFIDENCE
) -> WhiteBoxPlan:
    """Thresholds for ``absent`` and ``present`` trials, from (q, sigma, T, delta) alone."""
    grid, p0, p1 = llr_distribution(mechanism)
    fpr = np.concatenate([np.cumsum(p0[::-1])[::-1][1:], [0.0]])  # P0(S > grid)
    fnr = np.minimum(np.cumsum(p1), 1.0)  # P1(S <= grid)
    resolved = fpr > 1e-12  # below, the FFT's rounding dominates
    with np.errstate(divide="ignore", invalid="ignore"):
        exact = np.where(resolved, np.log(np.maximum(1 - delta - fnr, 0.0)) - np.log(fpr), -np.inf)
    level = 1.0 - (1.0 - confidence) / WHITE_BOX_THRESHOLDS
    # The expected bound where it can be large: thresholds whose FPR is measurable at all.
    where = np.flatnonzero(resolved & (fpr < 0.1))
    if len(where) == 0:  # world 0's S is (nearly) a point, as with almost no noise: any gap above it
        where = np.flatnonzero(fpr < 0.1)
    where = where[:: max(1, len(where) // 20_000)]
    expected, _ = epsilon_bounds(fpr[where] * absent, absent, fnr[where] * present, present, delta, level)
    best = int(where[np.nanargmax(expected)])
    expected_best = float(np.nanmax(expected))
    offsets = (np.arange(WHITE_BOX_THRESHOLDS) - WHITE_BOX_THRESHOLDS // 2) * WHITE_BOX_SPACING
    return WhiteBoxPlan(
        tuple(float(grid[best] + o) for o in offsets),
        expected_best,
        float(fpr[best]),
        float(1.0 - fnr[best]),
        float(np.nanmax(exact)),
    )


def gdp_epsilon(mu: float, delta: float) -> float:
    """The epsilon at ``delta`` of mu-Gaussian DP (Dong, Roth and Su 2019):
    delta(eps) = Phi(-eps/mu + mu/2) - e^eps Phi(-eps/mu - mu/2), solved for eps."""
    from scipy.optimize import brentq
    from scipy.stats import norm

    if not mu > 0:
        return 0.0
    if not math.isfinite(mu):
        return math.inf

    def excess(eps: float) -> float:
        return norm.cdf(-eps / mu + mu / 2) - math.exp(min(eps + norm.logcdf(-eps / mu - mu / 2), 700.0)) - delta

    if excess(0.0) <= 0:
        return 0.0
    high = 1.0
    while excess(high) > 0:
        high *= 2
        if high > 1e4:
            return math.inf
    return float(brentq(excess, 0.0, high, xtol=1e-6))


@dataclass(frozen=True)
class Tally:
    """What the white-box audit keeps of one world's trials: the count above each threshold
    and the moments of S (the trials themselves are not kept: there are tens of millions)."""

    trials: int
    above: np.ndarray  # per threshold, trials with S > tau
    total: float
    total_squares: float

    @staticmethod
    def of(statistics: np.ndarray, thresholds: np.ndarray) -> "Tally":
        ordered = np.sort(statistics)
        above = len(ordered) - np.searchsorted(ordered, thresholds, side="right")
        return Tally(len(ordered), above, float(ordered.sum()), float(np.square(ordered).sum()))

    def __add__(self, other: "Tally") -> "Tally":
        return Tally(
            self.trials + other.trials,
            self.above + other.above,
            self.total + other.total,
            self.total_squares + other.total_squares,
        )

    @property
    def mean(self) -> float:
        return self.total / self.trials

    @property
    def variance(self) -> float:
        return max(self.total_squares / self.trials - self.mean**2, 0.0)


def tally_of(mechanism: Mechanism, present: bool, trials: int, thresholds: np.ndarray, random: SecureRandom) -> Tally:
    """``trials`` runs in one world, drawn in blocks by the trainer's sampling and noise."""
    per_chunk = max(1, (64 * WHITE_BOX_BLOCK_VALUES) // mechanism.steps)
    tally = Tally(0, np.zeros(len(thresholds), dtype=np.int64), 0.0, 0.0)
    for start in range(0, trials, per_chunk):
        k = min(per_chunk, trials - start)
        tally = tally + Tally.of(statistics_of(mechanism, present, k, random, WHITE_BOX_BLOCK_VALUES), thresholds)
    return tally


def _finite(x: float) -> float | None:
    """JSON has no infinity: an unbounded estimate is printed as null."""
    return float(x) if math.isfinite(x) else None


def _worker_white_box(task: tuple[Mechanism, bool, int, np.ndarray]) -> Tally:
    """In a worker process, with its own CSPRNG key: never a copy of the parent's stream."""
    torch.set_num_threads(1)
    mechanism, present, trials, thresholds = task
    return tally_of(mechanism, present, trials, thresholds, SecureRandom())


def white_box_audit(
    mechanism: Mechanism,
    claimed_epsilon: float,
    delta: float,
    trials: int,
    present_trials: int | None = None,
    random: SecureRandom | None = None,
    confidence: float = CONFIDENCE,
    jobs: int = 1,
) -> dict:
    """The white-box audit: ``trials`` runs of the mechanism without the canary and
    ``present_trials`` (default a tenth) with it, every one evaluated at thresholds fixed
    in advance (``plan_white_box``). ``jobs`` > 1 draws them in that many processes, each
    with a fresh CSPRNG key; ``random`` (a fixed key, for tests) only in this process."""
    present_trials = present_trials or max(4, math.ceil(trials * WHITE_BOX_PRESENT_FRACTION))
    if trials < 4 or present_trials < 4:
        raise AuditError(f"the white-box audit needs at least 4 trials per world, got {trials}, {present_trials}")
    start = time.perf_counter()
    plan = plan_white_box(mechanism, delta, trials, present_trials, confidence)
    planned = time.perf_counter() - start
    thresholds = np.asarray(plan.thresholds)
    if jobs > 1 and random is None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        def chunks(n: int) -> list[int]:
            parts = max(1, min(8 * jobs, n // 1000))
            return [n // parts + (i < n % parts) for i in range(parts)]

        tasks = [(mechanism, False, k, thresholds) for k in chunks(trials)]
        tasks += [(mechanism, True, k, thresholds) for k in chunks(present_trials)]
        with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("fork")) as pool:
            drawn = list(pool.map(_worker_white_box, tasks))
        split = len(chunks(trials))
        absent, present = sum(drawn[1:split], drawn[0]), sum(drawn[split + 1 :], drawn[split])
    else:
        random = random or SecureRandom()
        absent = tally_of(mechanism, False, trials, thresholds, random)
        present = tally_of(mechanism, True, present_trials, thresholds, random)
    drawn_seconds = time.perf_counter() - start - planned
    level = 1.0 - (1.0 - confidence) / len(plan.thresholds)
    fp, fn = absent.above, present.trials - present.above
    by_fpr, _ = epsilon_bounds(fp, trials, fn, present_trials, delta, level)
    best = int(np.argmax(by_fpr))
    bound = max(0.0, float(by_fpr[best]))
    per_threshold = [
        {
            "threshold": tau,
            "false_positives": int(fp[i]),
            "fpr": fp[i] / trials,
            "fpr_upper": float(clopper_pearson(fp[i], trials, level)[1]),
            "true_positives": int(present.above[i]),
            "power": 1.0 - fn[i] / present_trials,
            "fnr_upper": float(clopper_pearson(fn[i], present_trials, level)[1]),
            "epsilon_lower_bound": max(0.0, float(by_fpr[i])),
        }
        for i, tau in enumerate(plan.thresholds)
    ]
    # The Gaussian-DP estimate: under mu-GDP, S is N(-mu^2/2, mu^2) without the canary and
    # N(mu^2/2, mu^2) with it, so mu = (mean1 - mean0) / std.
    std = math.sqrt((absent.variance + present.variance) / 2.0)
    mu = (present.mean - absent.mean) / std if std > 0 else math.inf
    gdp = gdp_epsilon(mu, delta)
    # The same assumption read at the best threshold instead (Nasr et al. 2023): under mu-GDP
    # FPR = 1 - Phi(t) and FNR = Phi(t - mu), so mu = Phi^-1(1 - FPR) - Phi^-1(FNR).
    from scipy.stats import norm

    chosen = per_threshold[best]
    fpr_hat, fnr_hat = max(chosen["fpr"], 0.5 / trials), min(1.0 - chosen["power"], 1.0 - 0.5 / present_trials)
    mu_tail = float(norm.isf(fpr_hat) - norm.ppf(fnr_hat))
    return {
        "audit": "white-box",
        "observes": (
            "the canary coordinate of every step's released gradient (clipped, summed, noised), with the other "
            "units' contribution to it zero (Dirac canary, Nasr et al. 2023)"
        ),
        "claimed_epsilon": claimed_epsilon,
        "delta": delta,
        "sample_rate": mechanism.sample_rate,
        "noise_multiplier": mechanism.noise_multiplier,
        "max_grad_norm": mechanism.max_grad_norm,
        "steps": mechanism.steps,
        "trials_without_canary": trials,
        "trials_with_canary": present_trials,
        "epsilon_lower_bound": bound,
        "ratio_to_claim": bound / claimed_epsilon if claimed_epsilon > 0 else math.inf,
        "lower_bound_within_claim": bound <= claimed_epsilon,
        "confidence": confidence,
        "bound": (
            f"max over {len(plan.thresholds)} thresholds fixed before any draw of log((1-delta-FNR_upper)/FPR_upper), "
            f"each Clopper-Pearson two-sided at {level:.4f} "
            f"(union bound: all hold with probability >= {confidence:.0%})"
        ),
        "best_threshold": per_threshold[best],
        "thresholds": per_threshold,
        "planned": {
            "predicted_bound": plan.predicted_bound,
            "predicted_fpr": plan.predicted_fpr,
            "predicted_power": plan.predicted_power,
            "exact_epsilon_of_the_test": plan.exact_epsilon,
            "source": "the exact distribution of S from (q, sigma, T) by FFT, no trial read",
        },
        "gdp_estimate": {
            "assumption": (
                "NOT a sound bound: assumes the mechanism is mu-Gaussian-DP, so that S is normal in both worlds; "
                "mu = (mean of S with the canary - mean without) / pooled std, converted to epsilon at delta"
            ),
            "mu": _finite(mu),
            "epsilon": _finite(gdp),
            "mean_without": absent.mean,
            "mean_with": present.mean,
            "std_without": math.sqrt(absent.variance),
            "std_with": math.sqrt(present.variance),
            "mu_at_best_threshold": _finite(mu_tail),
            "epsilon_at_best_threshold": _finite(gdp_epsilon(mu_tail, delta)),
        },
        "max_measurable_epsilon": float(epsilon_bounds(0, trials, 0, present_trials, delta, level)[0]),
        "seconds": round(time.perf_counter() - start, 1),
        "seconds_drawing": round(drawn_seconds, 1),
    }


# -- the run directory --------------------------------------------------------------------


@dataclass(frozen=True)
class Claim:
    client: int
    mechanism: Mechanism
    delta: float
    epsilon: float  # the trainer's reported cumulative epsilon after its last round
    accountant: str


def claims_of_run(run_dir: Path) -> list[Claim]:
    """Each DP client's mechanism and claim, from the ledger's ``dp_round`` entries."""
    from audit.epsilon import spends_by_client
    from audit.ledger import scan_ledger

    if not run_dir.is_dir():
        raise AuditError(f"{run_dir} is not a directory")
    ledger = run_dir / LEDGER_FILE
    if not ledger.is_file():
        raise AuditError(f"{run_dir} has no {LEDGER_FILE}, so no {LedgerKind.DP_ROUND} entries to audit")
    lines = [line for line in scan_ledger(ledger).entries if line.kind == LedgerKind.DP_ROUND]
    if not lines:
        raise AuditError(f"{ledger} has no {LedgerKind.DP_ROUND} entries: a non-DP run has no epsilon to audit")
    by_client, problems = spends_by_client(lines)
    if problems:
        raise AuditError(
            f"unreadable {LedgerKind.DP_ROUND} entry: {problems[0]} (run `fedskill-secure audit {run_dir}`)"
        )
    claims = []
    for client, spends in by_client.items():
        trained = [s for s in spends if not s.skipped and s.steps > 0]
        if not trained:
            continue  # no DP-SGD step, nothing released by DP-SGD to audit
        settings = {(s.sample_rate, s.noise_multiplier, s.max_grad_norm) for s in trained}
        if len(settings) > 1:
            raise AuditError(
                f"client {client} changed (sample_rate, noise_multiplier, max_grad_norm) mid-run; "
                "this audit covers one mechanism per client"
            )
        last = spends[-1]
        if last.total_steps != sum(s.steps for s in trained):
            raise AuditError(
                f"client {client}: total_steps {last.total_steps} is not the sum of its rounds' steps "
                f"(run `fedskill-secure audit {run_dir}`)"
            )
        ((q, sigma, clip),) = settings
        claims.append(
            Claim(client, Mechanism(q, sigma, clip, last.total_steps), last.delta, last.reported, last.accountant)
        )
    if not claims:
        raise AuditError(f"{ledger}: no client took a DP-SGD step")
    return claims


def audit_claims(claims: list[Claim], trials: int, power_scale: float = POWER_SCALE, jobs: int = 1) -> list[dict]:
    """One audit per distinct (mechanism, delta), each client compared with its own claim."""
    shared: dict[tuple, dict] = {}
    results = []
    for claim in claims:
        key = (claim.mechanism, claim.delta)
        if key not in shared:
            shared[key] = audit_claim(claim.mechanism, claim.epsilon, claim.delta, trials, power_scale, jobs=jobs)
        result = dict(shared[key])
        bound, power = result["epsilon_lower_bound"], result["power_check_lower_bound"]
        result.update(
            claimed_epsilon=claim.epsilon,
            lower_bound_within_claim=bound <= claim.epsilon,
            power_check_exceeds_claim=power > claim.epsilon,
            passed=bound <= claim.epsilon and power > claim.epsilon,
            audited_with=[c.client for c in claims if (c.mechanism, c.delta) == key],
        )
        results.append({"client": claim.client, "accountant": claim.accountant, **result})
    return results


# -- command line -------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path, nargs="?", metavar="RUN_DIR", help="a DP run directory")
    parser.add_argument(
        "--trials", type=int, default=DEFAULT_TRIALS, help=f"trials per world (default {DEFAULT_TRIALS})"
    )
    parser.add_argument("--client", type=int, help="audit this client only (default: every DP client)")
    parser.add_argument("--power-scale", type=float, default=POWER_SCALE, help="sigma factor of the power check")
    parser.add_argument(
        "--jobs",
        type=int,
        default=min(4, os.cpu_count() or 1),
        help="processes drawing trials (default: up to 4, one per core)",
    )
    which = parser.add_argument_group("which audits (default: both for the plan, the split-half one otherwise)")
    which.add_argument("--white-box", action="store_true", help="add the white-box audit to a RUN_DIR or explicit one")
    which.add_argument("--white-box-only", action="store_true", help="only the white-box audit")
    which.add_argument(
        "--split-half-only", "--black-box-only", action="store_true", help="only the split-half audit (as before)"
    )
    which.add_argument(
        "--white-box-trials",
        type=int,
        default=WHITE_BOX_TRIALS,
        help=f"white-box trials without the canary (default {WHITE_BOX_TRIALS:,}; a tenth as many with it)",
    )
    plan = parser.add_argument_group("neither RUN_DIR nor explicit settings: the project's DP plan")
    plan.add_argument("--target-epsilon", type=float, default=8.0, help="the plan's target epsilon (default 8)")
    plan.add_argument(
        "--rounds",
        type=int,
        default=PLAN_ROUNDS,
        help=f"federation.rounds of the default grid-world config (default {PLAN_ROUNDS}: 72 steps)",
    )
    explicit = parser.add_argument_group("without a run directory")
    explicit.add_argument("--sample-rate", type=float, help="Poisson rate q")
    explicit.add_argument("--noise-multiplier", type=float, help="sigma")
    explicit.add_argument("--steps", type=int, help="DP-SGD steps T")
    explicit.add_argument("--delta", type=float, help="delta of the claim")
    explicit.add_argument("--epsilon", type=float, help="claimed epsilon (default: the PRV accountant's)")
    explicit.add_argument("--max-grad-norm", type=float, default=1.0, help="clipping norm C (default 1)")
    return parser


def plan_claim(target_epsilon: float, rounds: int) -> tuple[Claim, dict]:
    """The mechanism of the default grid-world configuration at ``target_epsilon`` with
    ``rounds`` rounds, as a DP run would calibrate it (``fedskill.config.dp_plan``)."""
    from fedskill.config import load_config, override
    from fedskill.config.dp_plan import run_delta, training_plan
    from privacy.dp.accountant import epsilon_of
    from privacy.dp.calibration import calibrate_noise_multiplier

    config = override(load_config(None), {"federation.rounds": rounds, "dp.epsilon": target_epsilon})
    plan, delta = training_plan(config), run_delta(config)
    sigma = calibrate_noise_multiplier(target_epsilon, delta, plan.sample_rate, plan.total_steps)
    mechanism = Mechanism(plan.sample_rate, sigma, config.dp.max_grad_norm, plan.total_steps)
    epsilon = epsilon_of([(sigma, plan.sample_rate, plan.total_steps)], delta)
    source = {
        "source": (
            f"fedskill.config.dp_plan.training_plan of the default grid-world config with federation.rounds={rounds}, "
            f"sigma from privacy.dp.calibration.calibrate_noise_multiplier({target_epsilon}, delta)"
        ),
        "public_units": plan.public_units,
        "expected_batch_units": plan.expected_batch_units,
        "rounds": plan.rounds,
        "local_epochs": plan.local_epochs,
        "target_epsilon": target_epsilon,
    }
    return Claim(0, mechanism, delta, epsilon, "opacus.prv"), source


def _explicit_claim(args: argparse.Namespace, parser: argparse.ArgumentParser) -> Claim:
    missing = [name for name in ("sample_rate", "noise_multiplier", "steps", "delta") if getattr(args, name) is None]
    if missing:
        parser.error("without RUN_DIR, give " + ", ".join("--" + name.replace("_", "-") for name in missing))
    if not (
        0 < args.sample_rate <= 1
        and args.noise_multiplier > 0
        and args.steps >= 1
        and 0 < args.delta < 1
        and args.max_grad_norm > 0
    ):
        raise AuditError("need 0 < q <= 1, sigma > 0, steps >= 1, 0 < delta < 1 and C > 0")
    mechanism = Mechanism(args.sample_rate, args.noise_multiplier, args.max_grad_norm, args.steps)
    epsilon, accountant = args.epsilon, "given"
    if epsilon is None:
        from privacy.dp.accountant import epsilon_of

        epsilon = epsilon_of([(mechanism.noise_multiplier, mechanism.sample_rate, mechanism.steps)], args.delta)
        accountant = "opacus.prv"
    return Claim(0, mechanism, args.delta, epsilon, accountant)


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.white_box_only and args.split_half_only:
        parser.error("--white-box-only and --split-half-only exclude each other")
    start = time.perf_counter()
    load_before = os.getloadavg()
    explicit = any(getattr(args, name) is not None for name in ("sample_rate", "noise_multiplier", "steps", "delta"))
    try:
        if args.trials < 4:
            raise AuditError(f"--trials must be at least 4, got {args.trials}")
        if args.run_dir is None and not explicit:
            return _audit_plan(args, start, load_before)
        if args.run_dir is None:
            claims = [_explicit_claim(args, parser)]
        else:
            claims = claims_of_run(args.run_dir)
            if args.client is not None:
                claims = [c for c in claims if c.client == args.client]
                if not claims:
                    raise AuditError(f"client {args.client} has no DP-SGD steps in {args.run_dir}")
        clients = [] if args.white_box_only else audit_claims(claims, args.trials, args.power_scale, args.jobs)
        white_box = []
        if args.white_box or args.white_box_only:
            seen: dict[tuple, dict] = {}
            for claim in claims:
                key = (claim.mechanism, claim.delta)
                if key not in seen:
                    seen[key] = white_box_audit(
                        claim.mechanism, claim.epsilon, claim.delta, args.white_box_trials, jobs=args.jobs
                    )
                white_box.append({"client": claim.client, **seen[key], "claimed_epsilon": claim.epsilon})
    except AuditError as err:
        print(f"dp_audit: error: {err}", file=sys.stderr)
        return 2
    half = args.trials // 2
    result: dict[str, object] = {
        "audit": "white-box canary, exact likelihood-ratio test, the trainer's CSPRNG sampling and noise",
        "run_dir": None if args.run_dir is None else str(args.run_dir),
        "threshold_selection": (
            f"chosen on the first {half} trials of each world, the bound computed on the other "
            f"{args.trials - half} alone (selection_half_bound is the first half's own, biased, value)"
        ),
        "confidence": (
            f"{CONFIDENCE:.0%}: two-sided {CONFIDENCE:.0%} Clopper-Pearson upper ends of FPR and FNR, "
            "each one-sided 97.5%, jointly at least 95%"
        ),
        "clients": clients,
        "passed": all(c["passed"] for c in clients),
    }
    if white_box:
        result["white_box"] = white_box
    result["machine"] = _machine(load_before)
    result["runtime_seconds"] = round(time.perf_counter() - start, 1)
    text = json.dumps(result, indent=2)
    if args.run_dir is not None:
        (args.run_dir / DP_AUDIT_FILE).write_text(text + "\n")
    print(text)
    return 0


def _machine(load_before: tuple[float, float, float]) -> dict:
    import platform

    return {
        "cpus": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "load_average_1_5_15_min_at_start": [round(x, 2) for x in load_before],
        "load_average_1_5_15_min_at_end": [round(x, 2) for x in os.getloadavg()],
    }


def _audit_plan(args: argparse.Namespace, start: float, load_before: tuple[float, float, float]) -> int:
    """Both audits of the project's plan: the default grid-world at ``--target-epsilon``."""
    claim, source = plan_claim(args.target_epsilon, args.rounds)
    m = claim.mechanism
    result: dict = {
        "mechanism": {
            **source,
            "sample_rate": m.sample_rate,
            "noise_multiplier": m.noise_multiplier,
            "max_grad_norm": m.max_grad_norm,
            "steps": m.steps,
            "delta": claim.delta,
        },
        "claimed_epsilon": claim.epsilon,
        "accountant": claim.accountant,
    }
    if not args.white_box_only:
        split = audit_claim(m, claim.epsilon, claim.delta, args.trials, args.power_scale, jobs=args.jobs)
        result["split_half"] = {
            "audit": (
                "split-half (the earlier audit): the same canary coordinate, thresholds chosen on half of each "
                "world's trials, bound on the other half"
            ),
            "epsilon_lower_bound": split["epsilon_lower_bound"],
            "trials_per_world": split["trials_per_world"],
            "clopper_pearson": split["test"],
            "passed": split["passed"],
            "details": split,
        }
    if not args.split_half_only:
        white = white_box_audit(m, claim.epsilon, claim.delta, args.white_box_trials, jobs=args.jobs)
        result["white_box"] = {
            "epsilon_lower_bound": white["epsilon_lower_bound"],
            "ratio_to_claim": white["ratio_to_claim"],
            "trials_without_canary": white["trials_without_canary"],
            "trials_with_canary": white["trials_with_canary"],
            "clopper_pearson": white["best_threshold"],
            "gdp_estimate_epsilon": white["gdp_estimate"]["epsilon"],
            "details": white,
        }
    result["machine"] = _machine(load_before)
    result["runtime_seconds"] = round(time.perf_counter() - start, 1)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
