"""The CSPRNG behind DP-SGD's sampling and noise: range, distribution, keying."""

import numpy as np
import pytest
from scipy import stats

from privacy.dp import noise
from privacy.dp.noise import SecureRandom


def test_uniforms_lie_strictly_inside_the_unit_interval_and_are_uniform():
    u = SecureRandom(bytes(32)).uniform(200_000)
    assert u.dtype == np.float64 and u.min() > 0.0 and u.max() < 1.0
    assert stats.kstest(u, "uniform").pvalue > 1e-4


def test_gaussian_noise_has_the_requested_standard_deviation():
    noise = SecureRandom(bytes(32)).gaussian_noise(200_000, std=3.0)
    assert stats.kstest(noise / 3.0, "norm").pvalue > 1e-4
    assert noise.std() == pytest.approx(3.0, rel=0.01)
    assert SecureRandom().gaussian_noise(5, 0.0).tolist() == [0.0] * 5


def test_standard_normals_are_normal_and_of_any_length():
    # Directly, not only through gaussian_noise, whose sum of four draws would hide a bad one.
    z = SecureRandom(bytes(32)).normal(200_000)
    assert z.dtype == np.float64 and stats.kstest(z, "norm").pvalue > 1e-4
    assert SecureRandom().normal(7).shape == (7,)


def test_bernoulli_rate():
    assert SecureRandom(bytes(32)).bernoulli(100_000, 0.03).mean() == pytest.approx(0.03, abs=0.002)


def test_a_fixed_key_reproduces_and_fresh_keys_differ():
    a, b = SecureRandom(b"k" * 32), SecureRandom(b"k" * 32)
    assert np.array_equal(a.normal(10), b.normal(10))
    assert not np.array_equal(SecureRandom().uniform(4), SecureRandom().uniform(4))
    with pytest.raises(ValueError):
        SecureRandom(b"short")


def test_the_stream_rekeys_itself_before_its_block_counter_could_wrap(monkeypatch):
    plain = SecureRandom(bytes(32))
    blocks = [plain.random_bytes(64), plain.random_bytes(64)]
    monkeypatch.setattr(noise, "REKEY_AFTER_BYTES", 64)
    rekeyed = SecureRandom(bytes(32))
    assert rekeyed.random_bytes(64) == blocks[0]
    assert rekeyed.random_bytes(64) not in blocks  # a new key, drawn from the old stream
