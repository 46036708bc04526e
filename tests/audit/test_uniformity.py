"""The masking tests: uniform words pass, unmasked fixed-point encodings and raw floats fail."""

import secrets

import numpy as np
import pytest

from audit.uniformity import CHI_SQUARE_MIN_BYTES, CHI_SQUARE_THRESHOLD, assess, leading_excess
from privacy.secagg.encoding import FixedPoint


@pytest.mark.parametrize("dtype", ["<u4", "<u8"])
@pytest.mark.parametrize("words", [1, 2, 27, 300, 5000])
def test_uniform_words_look_uniform(dtype, words):
    vector = np.frombuffer(secrets.token_bytes(words * np.dtype(dtype).itemsize), dtype=dtype)
    verdict = assess(vector)
    assert verdict.uniform, verdict.explain()
    assert len(verdict.outcomes) == (2 if vector.nbytes >= CHI_SQUARE_MIN_BYTES else 1)


# Two 64-bit words suffice; 32-bit words have fewer spare bits, so it takes a few more.
@pytest.mark.parametrize("bits, words", [(64, 2), (64, 27), (64, 300), (32, 4), (32, 27), (32, 300)])
def test_unmasked_fixed_point_encodings_do_not(bits, words):
    encoding = FixedPoint.for_clients(3, clip=1e6 if bits == 64 else 100.0, bits=bits)
    rng = np.random.default_rng(0)
    encoded, _ = encoding.encode(rng.normal(scale=0.3, size=words), rng)
    verdict = assess(encoded)
    assert not verdict.uniform and "sign-extension" in verdict.explain()


def test_raw_floats_fail_the_byte_histogram():
    floats = np.random.default_rng(0).random(400)  # full mantissas: only the exponent bytes repeat
    verdict = assess(floats.view("<u8"))
    assert not verdict.uniform
    assert verdict.outcomes[0].rejected is False and verdict.outcomes[1].rejected is True


def test_leading_excess_counts_the_bits_equal_to_the_top_bit():
    words = np.array([0, 2**64 - 1, 2**63, 2**63 - 1, 1, 2**62], dtype=np.uint64)
    assert leading_excess(words).tolist() == [63, 63, 0, 0, 62, 0]


def test_false_positive_rate_is_negligible():
    """Many honest masked vectors, none flagged (the bound is 2e-9 per vector)."""
    vectors = np.frombuffer(secrets.token_bytes(2000 * 27 * 8), dtype="<u8").reshape(2000, 27)
    assert all(assess(row).uniform for row in vectors)
    assert 400 < CHI_SQUARE_THRESHOLD < 430  # the 1 - 1e-9 quantile of chi-square(255)
