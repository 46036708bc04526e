"""Fixed-point encoding of float vectors into Z_(2^bits), and back.

A client's vector x is clipped to [-clip, clip], scaled by 2^frac_bits and rounded
stochastically (up with probability equal to the fractional part), so the encoding is
unbiased: E[encode(x)] = clip(x) * 2^frac_bits. Negative values are stored in two's
complement; sums wrap around natively in numpy's uint32/uint64.

Why the sum decodes exactly: every encoded value lies in [-M, M] with
M = ceil(clip * 2^frac_bits), so the true integer sum of n clients lies in [-nM, nM].
Set-up refuses any configuration with n*M > 2^(bits-1) - 1 (:class:`WrapAroundError`);
then reading the ring sum as a signed integer gives the true integer sum.

Quantization bound, per coordinate, for a sum over n clients:

    |decode(sum) - sum_i clip(x_i)|  <=  n * 2^-f * (1 + M * 2^-53)

The first term is the rounding (each client is off by less than one unit 2^-f); the
second is float64's rounding when the exact integer sum is converted back (relative
error 2^-53 on at most n*M units). :meth:`FixedPoint.quantization_bound` returns it.

Stochastic rounding needs randomness that is not secret (it hides nothing; the masks do),
so it is drawn from a ``numpy.random.Generator`` the caller passes in. Production callers
pass an OS-seeded generator; tests pass a seeded one to recompute encodings exactly.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, replace
from fractions import Fraction

import numpy as np

from .errors import ConfigurationError, InputError, WrapAroundError

SUPPORTED_BITS = (32, 64)
MAX_FRAC_BITS = sys.float_info.max_exp - 1  # 2^1023 is the largest power of two in float64
_FLOAT64_MANTISSA_BITS = 53


@dataclass(frozen=True)
class FixedPoint:
    """Encoding parameters of one instance.

    Construction checks the parameters themselves (bits, a positive finite clip, a scale
    float64 can represent); :meth:`check_capacity` checks them against a number of
    clients, and :meth:`for_clients` does both.
    """

    bits: int
    clip: float
    frac_bits: int

    def __post_init__(self) -> None:
        if self.bits not in SUPPORTED_BITS:
            raise ConfigurationError(f"bits must be one of {SUPPORTED_BITS}, not {self.bits}")
        if not (math.isfinite(self.clip) and self.clip > 0):
            raise ConfigurationError(f"clip must be a positive finite number, not {self.clip}")
        if not 0 <= self.frac_bits <= MAX_FRAC_BITS:
            raise ConfigurationError(
                f"frac_bits must be in [0, {MAX_FRAC_BITS}] (a scale float64 can represent), not {self.frac_bits}"
            )

    @classmethod
    def for_clients(
        cls, num_clients: int, *, clip: float, bits: int = 64, frac_bits: int | None = None
    ) -> "FixedPoint":
        """Parameters for summing ``num_clients`` vectors; refuses any that could wrap.

        ``frac_bits=None`` picks the finest scale at which the sum of ``num_clients``
        clipped values cannot wrap.
        """
        if num_clients < 1:
            raise ConfigurationError("at least one client is needed")
        coarsest = cls(bits=bits, clip=float(clip), frac_bits=0)  # checks bits and clip
        if frac_bits is None:
            frac_bits = _finest_frac_bits(num_clients, coarsest.clip, bits)
        encoding = replace(coarsest, frac_bits=frac_bits)
        encoding.check_capacity(num_clients)
        return encoding

    def check_capacity(self, num_clients: int) -> None:
        """Raise :class:`WrapAroundError` if ``num_clients`` clipped values can wrap around."""
        limit = (1 << (self.bits - 1)) - 1
        largest = num_clients * self.max_abs_encoded
        if largest > limit:
            raise WrapAroundError(
                f"{num_clients} clients with values clipped to +-{self.clip} and {self.frac_bits} "
                f"fractional bits can sum to {_readable(largest)}, which wraps around the signed range of "
                f"a {self.bits}-bit modulus (limit {limit}); use fewer fractional bits, a smaller "
                f"clip or bits=64"
            )

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(f"<u{self.bits // 8}")

    @property
    def scale(self) -> float:
        return math.ldexp(1.0, self.frac_bits)

    @property
    def max_abs_encoded(self) -> int:
        """M: the largest absolute value one client's coordinate can encode to."""
        return _max_encoded(self.clip, self.frac_bits)

    def encode(self, x: np.ndarray, rounding: np.random.Generator) -> tuple[np.ndarray, int]:
        """Ring elements for ``x`` and the number of coordinates that were clipped.

        Draws exactly ``len(x)`` uniforms from ``rounding`` (one ``random`` call), so a
        test holding an identically seeded generator reproduces the encoding.
        """
        values = check_vector(x)
        scaled = np.clip(values, -self.clip, self.clip)
        clipped_count = values.shape[0] - int(np.count_nonzero(scaled == values))
        scaled *= self.scale  # exact: a power of two
        rounded = np.floor(scaled)
        scaled -= rounded  # now the fractional part, in [0, 1)
        rounded += rounding.random(values.shape[0]) < scaled
        # int64 -> unsigned is two's complement, i.e. reduction mod 2^bits.
        return rounded.astype(np.int64).astype(self.dtype), clipped_count

    def decode(self, ring_sum: np.ndarray) -> np.ndarray:
        """Float64 sum from the ring sum (valid because set-up excluded wrap-around)."""
        signed = np.asarray(ring_sum, dtype=self.dtype).view(f"<i{self.bits // 8}")
        return signed.astype(np.float64) / self.scale

    def quantization_bound(self, num_clients: int) -> float:
        """Max |decoded sum - sum of clipped inputs| per coordinate, for ``num_clients`` inputs."""
        unit = math.ldexp(1.0, -self.frac_bits)
        return num_clients * unit * (1 + math.ldexp(self.max_abs_encoded, -_FLOAT64_MANTISSA_BITS))


def check_vector(x: np.ndarray, length: int | None = None) -> np.ndarray:
    """``x`` as a 1-D float64 array of finite values (and of ``length``, if given)."""
    values = np.asarray(x, dtype=np.float64)
    if values.ndim != 1 or (length is not None and values.shape[0] != length):
        expected = "a 1-D vector" if length is None else f"a 1-D vector of length {length}"
        raise InputError(f"inputs must be {expected}, got shape {values.shape}")
    if not np.all(np.isfinite(values)):
        raise InputError("inputs must be finite (no NaN or infinity)")
    return values


def _finest_frac_bits(num_clients: int, clip: float, bits: int) -> int:
    """The largest frac_bits at which ``num_clients`` values clipped to ``clip`` cannot wrap."""
    limit = (1 << (bits - 1)) - 1
    # log2 gives the answer up to rounding of the ceil; step down until it fits.
    frac_bits = max(0, math.floor(math.log2(limit) - math.log2(num_clients) - math.log2(clip)) + 1)
    while frac_bits > 0 and num_clients * _max_encoded(clip, frac_bits) > limit:
        frac_bits -= 1
    if frac_bits > MAX_FRAC_BITS:
        raise ConfigurationError(
            f"clip {clip} is too small: its finest scale needs {frac_bits} fractional bits, "
            f"more than the {MAX_FRAC_BITS} a float64 scale allows; use a larger clip"
        )
    return frac_bits


def _readable(value: int) -> str:
    return str(value) if value.bit_length() <= 64 else f"about 2^{value.bit_length() - 1}"


def _max_encoded(clip: float, frac_bits: int) -> int:
    """ceil(clip * 2^frac_bits), exactly (no float overflow for any clip and frac_bits)."""
    return math.ceil(Fraction(clip) * (1 << frac_bits))
