"""Does a masked vector look like masking output, i.e. uniform words modulo 2^bits?

A correctly masked input y = x + PRG(b_u) + pairwise masks (mod 2^bits) is uniformly
distributed whatever x is, because the self-mask PRG(b_u) alone is. An input sent
without its masks is a fixed-point encoding (``privacy.secagg.encoding``): small
values in two's complement, so each word starts with a long run of equal bits (all 0
or all 1). Two tests, each rejecting a uniform vector with probability at most
``ALPHA``:

1. Sign extension (any length): per word, count how many bits after the top bit equal
   it. For a uniform word this excess is geometric, P(excess >= j) = 2^-j, so over n
   words the total S has mean n. The Chernoff bound (for s > n)

       P(S >= s) <= exp(-s ln(2s/(s+n)) - n ln 2 + n ln((s+n)/n))

   is the p-value used. Fixed-point encodings of typical weights have excess ~20 per
   word, so two words suffice; one word cannot be judged at ALPHA = 1e-9.
2. Byte histogram (at least 1280 bytes, 5 expected per byte value, where the
   chi-square approximation holds): Pearson's chi-square of the 256 byte counts against
   uniform, 255 degrees of freedom. This catches any other structure, e.g. raw floats.

With ALPHA = 1e-9 per test, a run with ten thousand masked vectors flags an honest one
with probability below 2e-5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

ALPHA = 1e-9
BYTE_VALUES = 256
CHI_SQUARE_MIN_BYTES = 5 * BYTE_VALUES


def _chi_square_threshold(dof: int, alpha: float) -> float:
    """Upper ``alpha`` quantile of chi-square(dof), by Wilson-Hilferty (ample at dof 255)."""
    z = NormalDist().inv_cdf(1 - alpha)
    c = 2 / (9 * dof)
    return dof * (1 - c + z * math.sqrt(c)) ** 3


CHI_SQUARE_THRESHOLD = _chi_square_threshold(BYTE_VALUES - 1, ALPHA)


@dataclass(frozen=True)
class TestOutcome:
    rejected: bool  # True: the vector does not look uniform
    description: str


@dataclass(frozen=True)
class UniformityVerdict:
    outcomes: tuple[TestOutcome, ...]

    @property
    def uniform(self) -> bool:
        return not any(outcome.rejected for outcome in self.outcomes)

    def explain(self) -> str:
        return "; ".join(outcome.description for outcome in self.outcomes)


def assess(words: np.ndarray) -> UniformityVerdict:
    """Run every test that applies to this many words (little-endian uint32 or uint64)."""
    words = np.ascontiguousarray(words)
    outcomes = [sign_extension_test(words)]
    payload = words.view(np.uint8)
    if payload.size >= CHI_SQUARE_MIN_BYTES:
        outcomes.append(byte_histogram_test(payload))
    return UniformityVerdict(tuple(outcomes))


def sign_extension_test(words: np.ndarray) -> TestOutcome:
    n = int(words.size)
    if n == 0:
        return TestOutcome(False, "empty vector")
    total = int(leading_excess(words).sum())
    log_p = _log_chernoff_tail(total, n)
    rejected = log_p < math.log(ALPHA)
    relation = "<" if rejected else ">="
    return TestOutcome(
        rejected,
        f"sign-extension excess {total} over {n} words (uniform: about {n}), "
        f"p <= 1e{log_p / math.log(10):.1f} {relation} {ALPHA:g}",
    )


def byte_histogram_test(payload: np.ndarray) -> TestOutcome:
    counts = np.bincount(payload, minlength=BYTE_VALUES)
    expected = payload.size / BYTE_VALUES
    statistic = float(((counts - expected) ** 2).sum() / expected)
    rejected = statistic > CHI_SQUARE_THRESHOLD
    relation = ">" if rejected else "<="
    return TestOutcome(
        rejected,
        f"byte chi-square {statistic:.1f} {relation} {CHI_SQUARE_THRESHOLD:.1f} "
        f"(255 dof, alpha {ALPHA:g}, {payload.size} bytes)",
    )


def leading_excess(words: np.ndarray) -> np.ndarray:
    """Per word: how many bits after the most significant one are equal to it."""
    bits = words.dtype.itemsize * 8
    top = words >> np.array(bits - 1, dtype=words.dtype)
    # Flip negative words so that the run to measure is always a run of leading zeros.
    flipped = np.where(top == 1, ~words, words)
    return (bits - 1 - _bit_length(flipped)).astype(np.int64)


def _bit_length(values: np.ndarray) -> np.ndarray:
    """Vectorised int.bit_length for unsigned words (binary search over shifts)."""
    remaining = values.copy()
    length = np.zeros(values.shape, dtype=np.int64)
    shift = values.dtype.itemsize * 4  # half the word
    while shift:
        high = remaining >= (np.array(1, dtype=values.dtype) << np.array(shift, dtype=values.dtype))
        length[high] += shift
        remaining[high] >>= np.array(shift, dtype=values.dtype)
        shift //= 2
    return length + (remaining > 0)


def _log_chernoff_tail(total: int, n: int) -> float:
    """log of the Chernoff bound on P(S >= total), S a sum of n geometric(1/2) counts."""
    if total <= n:
        return 0.0
    s = float(total)
    return -s * math.log(2 * s / (s + n)) - n * math.log(2) + n * math.log((s + n) / n)
