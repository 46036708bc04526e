"""White-box canary audit of DP-SGD as the trainer runs it; prints one JSON object.

    python benchmarks/dp_audit.py RUN_DIR                 # every DP client of a run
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


def statistics_of(mechanism: Mechanism, present: bool, trials: int, random: SecureRandom) -> np.ndarray:
    """The test statistic S of ``trials`` independent runs of the mechanism in one world."""
    steps = CanarySteps(mechanism, random)
    per_block = max(1, BLOCK_VALUES // mechanism.steps)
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
    explicit = parser.add_argument_group("without a run directory")
    explicit.add_argument("--sample-rate", type=float, help="Poisson rate q")
    explicit.add_argument("--noise-multiplier", type=float, help="sigma")
    explicit.add_argument("--steps", type=int, help="DP-SGD steps T")
    explicit.add_argument("--delta", type=float, help="delta of the claim")
    explicit.add_argument("--epsilon", type=float, help="claimed epsilon (default: the PRV accountant's)")
    explicit.add_argument("--max-grad-norm", type=float, default=1.0, help="clipping norm C (default 1)")
    return parser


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
    start = time.perf_counter()
    try:
        if args.trials < 4:
            raise AuditError(f"--trials must be at least 4, got {args.trials}")
        if args.run_dir is None:
            claims = [_explicit_claim(args, parser)]
        else:
            claims = claims_of_run(args.run_dir)
            if args.client is not None:
                claims = [c for c in claims if c.client == args.client]
                if not claims:
                    raise AuditError(f"client {args.client} has no DP-SGD steps in {args.run_dir}")
        clients = audit_claims(claims, args.trials, args.power_scale, args.jobs)
    except AuditError as err:
        print(f"dp_audit: error: {err}", file=sys.stderr)
        return 2
    half = args.trials // 2
    result = {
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
        "runtime_seconds": round(time.perf_counter() - start, 1),
    }
    text = json.dumps(result, indent=2)
    if args.run_dir is not None:
        (args.run_dir / DP_AUDIT_FILE).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
