"""Building blocks of secure aggregation: Shamir, fixed point, graph, PRG, identity keys, wire format."""

from __future__ import annotations

import hashlib
import math
import random
import secrets

import numpy as np
import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes
from hypothesis import given, settings
from hypothesis import strategies as st

from privacy.secagg import SecAggParams, shamir, simulate
from privacy.secagg.constants import SERVER, SESSION_ID_BYTES, VERSION
from privacy.secagg.crypto import (
    MaskExpander,
    fingerprint,
    identity_from_pem,
    identity_to_pem,
    new_agreement_key,
    new_identity_key,
    public_bytes,
    random_bytes,
)
from privacy.secagg.encoding import FixedPoint
from privacy.secagg.errors import (
    ConfigurationError,
    InputError,
    MalformedMessage,
    SecAggError,
    UnsupportedVersion,
    WrapAroundError,
)
from privacy.secagg.graph import (
    check_graph,
    complete_graph,
    default_degree,
    derive_graph,
    prune,
    random_regular_graph,
)
from privacy.secagg.messages import (
    SHARE_CIPHERTEXT_BYTES,
    AdvertiseKeys,
    KeyDirectory,
    KeyEntry,
    ListSignature,
    MaskedInput,
    RevealedShare,
    SealedShares,
    ShareBundle,
    SignatureEntry,
    SurvivorList,
    UnmaskRequest,
    UnmaskResponse,
    decode,
)
from privacy.secagg.wire import HEADER

# -- Shamir ---------------------------------------------------------------------------


def _is_probable_prime(n: int, rounds: int = 64) -> bool:
    d, s = n - 1, 0
    while d % 2 == 0:
        d, s = d // 2, s + 1
    rng = random.Random(0)
    for _ in range(rounds):
        x = pow(rng.randrange(2, n - 1), d, n)
        if x in (1, n - 1):
            continue
        for _ in range(s - 1):
            x = x * x % n
            if x == n - 1:
                break
        else:
            return False
    return True


def test_field_is_the_smallest_prime_above_2_256():
    assert _is_probable_prime(shamir.PRIME)
    assert not any(_is_probable_prime(2**256 + k) for k in range(1, 297, 2))
    assert shamir.PRIME.bit_length() == 257 and shamir.ELEMENT_BYTES == 33


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 40), data=st.data())
def test_any_threshold_subset_reconstructs_every_secret(n, data):
    t = data.draw(st.integers(1, n))
    values = [secrets.randbelow(2**256), secrets.randbelow(2**256)]
    xs = list(range(1, n + 1))
    shares = shamir.split(values, xs, t)
    subset = sorted(data.draw(st.permutations(range(n)))[:t])
    for value, row in zip(values, shares):
        assert shamir.reconstruct([xs[i] for i in subset], [row[i] for i in subset]) == value


def test_fewer_than_threshold_shares_do_not_reconstruct():
    value = secrets.randbelow(2**256)
    shares = shamir.split([value], [1, 2, 3, 4, 5], 3)[0]
    assert shamir.reconstruct([1, 2], shares[:2]) != value


def test_n_1000_sharing_reconstructs_from_any_threshold_subset():
    xs = list(range(1, 1001))
    secret = secrets.randbelow(2**256)
    shares = shamir.split([secret, secret ^ 1], xs, 667)
    assert shamir.reconstruct(xs[333:], shares[0][333:]) == secret
    assert shamir.reconstruct(xs[:667], shares[1][:667]) == secret ^ 1


def test_secret_bytes_round_trip_and_range_checks():
    secret = random_bytes(32)
    assert shamir.element_to_secret(shamir.secret_to_element(secret)) == secret
    with pytest.raises(MalformedMessage):
        shamir.element_from_bytes(shamir.PRIME.to_bytes(33, "big"))
    with pytest.raises(SecAggError):
        shamir.element_to_secret(2**256)


# -- fixed point ----------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 10_000),
    clip=st.floats(1e-3, 1e6),
    bits=st.sampled_from([32, 64]),
)
def test_automatic_scale_is_the_finest_that_cannot_wrap(n, clip, bits):
    limit = 2 ** (bits - 1) - 1
    if n * math.ceil(clip) > limit:  # wraps even at integer resolution
        with pytest.raises(WrapAroundError):
            FixedPoint.for_clients(n, clip=clip, bits=bits)
        return
    encoding = FixedPoint.for_clients(n, clip=clip, bits=bits)
    assert n * encoding.max_abs_encoded <= limit
    assert n * math.ceil(math.ldexp(clip, encoding.frac_bits + 1)) > limit


def test_wrapping_configuration_is_refused_with_a_clear_message():
    with pytest.raises(WrapAroundError, match="wraps around"):
        FixedPoint.for_clients(200, clip=1000.0, bits=32, frac_bits=24)
    FixedPoint.for_clients(100, clip=1.0, bits=32, frac_bits=24)  # 100 * 2^24 < 2^31: fine
    with pytest.raises(WrapAroundError):
        FixedPoint.for_clients(10**12, clip=2.0**40, bits=32)  # too big even without fractional bits
    with pytest.raises(ConfigurationError):
        FixedPoint.for_clients(10, clip=1.0, bits=16)


@settings(max_examples=50, deadline=None)
@given(
    values=st.lists(st.floats(-100, 100), min_size=1, max_size=50),
    clip=st.floats(0.5, 50),
    bits=st.sampled_from([32, 64]),
    seed=st.integers(0, 2**32),
)
def test_encoding_error_is_below_one_unit_and_clipping_is_counted(values, clip, bits, seed):
    x = np.array(values)
    encoding = FixedPoint.for_clients(8, clip=clip, bits=bits)
    ring, clipped = encoding.encode(x, np.random.default_rng(seed))
    assert ring.dtype == encoding.dtype
    assert clipped == int(np.sum(np.abs(x) > clip))
    error = np.abs(encoding.decode(ring) - np.clip(x, -clip, clip))
    assert np.all(error <= encoding.quantization_bound(1))


def test_stochastic_rounding_is_unbiased_and_reproducible():
    encoding = FixedPoint.for_clients(1, clip=1.0, bits=32, frac_bits=4)
    x = np.full(200_000, 0.3)  # 0.3 * 16 = 4.8: rounds to 4 or 5
    ring, _ = encoding.encode(x, np.random.default_rng(1))
    mean = encoding.decode(ring).mean()
    assert abs(mean - 0.3) < 5 * (0.4 / 16) / math.sqrt(x.size)
    again, _ = encoding.encode(x, np.random.default_rng(1))
    assert np.array_equal(ring, again)


def test_negative_values_wrap_and_decode():
    encoding = FixedPoint.for_clients(3, clip=4.0, bits=64, frac_bits=10)
    parts = [encoding.encode(np.array([v]), np.random.default_rng(0))[0] for v in (-3.0, 1.0, -0.5)]
    total = parts[0] + parts[1] + parts[2]
    assert encoding.decode(total)[0] == -2.5


def test_non_finite_inputs_are_refused():
    encoding = FixedPoint.for_clients(2, clip=1.0)
    for bad in (np.array([np.nan]), np.array([np.inf]), np.zeros((2, 2))):
        with pytest.raises(InputError):
            encoding.encode(bad, np.random.default_rng(0))


# -- graph ----------------------------------------------------------------------------


def _seed(i: int) -> bytes:
    return i.to_bytes(32, "big")


@pytest.mark.slow  # about 10 s
@settings(max_examples=40, deadline=None)
@given(n=st.integers(3, 200), data=st.data(), seed=st.integers(0, 1000))
def test_random_graph_is_regular_symmetric_and_loop_free(n, data, seed):
    degree = data.draw(st.integers(1, n - 2).filter(lambda k: k * n % 2 == 0))
    graph = random_regular_graph(n, degree, _seed(seed))
    assert graph.neighbourhood_size == degree + 1
    for u in range(n):
        assert u in graph.holders(u) and len(graph.holders(u)) == degree + 1
        assert all(u in graph.neighbours(v) for v in graph.neighbours(u))
    again = random_regular_graph(n, degree, _seed(seed))
    assert again == graph


@settings(max_examples=30, deadline=None)
@given(n=st.integers(4, 60), data=st.data(), seed=st.integers(0, 1000))
def test_derived_graph_is_connected_checked_and_a_function_of_the_digest(n, data, seed):
    degree = data.draw(st.integers(2, n - 2).filter(lambda k: k * n % 2 == 0))
    graph = derive_graph(n, degree, _seed(seed))
    check_graph(graph)  # symmetric, regular, connected
    assert not graph.complete and graph == derive_graph(n, degree, _seed(seed))


def test_the_seed_decides_the_graph():
    graphs = {random_regular_graph(40, 6, _seed(i)) for i in range(5)}
    assert len(graphs) == 5


def test_sparse_graph_is_not_the_ring_it_starts_from():
    graph = random_regular_graph(1000, 30, _seed(0))
    # Neighbours in the ring lattice share ~3/4 of their neighbours (~22); in a random
    # 30-regular graph on 1000 clients they share k^2/n ~ 0.9 on average.
    common = [len(graph.neighbours(u) & graph.neighbours(v)) for u in range(100) for v in graph.neighbours(u)]
    assert np.mean(common) < 2


def test_default_degree_is_logarithmic_and_graph_kinds():
    assert default_degree(100) == 20 and default_degree(1000) == 30 and default_degree(5) == 4
    assert derive_graph(5, 4, _seed(0)) == complete_graph(5)
    assert simulate([np.ones(2)] * 5, SecAggParams(threshold=3, graph="sparse")).graph.complete
    for options in ({"graph": "complete", "degree": 2}, {"graph": "star"}, {"graph": "sparse", "degree": 1}):
        with pytest.raises(ConfigurationError):
            simulate([np.ones(2)] * 6, SecAggParams(threshold=0.6, **options))
    with pytest.raises(ConfigurationError):
        random_regular_graph(9, 3, _seed(0))  # 9 * 3 is odd


def test_prune_removes_clients_below_threshold_transitively():
    graph = random_regular_graph(12, 4, _seed(3))
    alive = set(range(12)) - set(graph.neighbours(0)) - {1}
    kept = prune(graph, alive, 3)
    assert all(len(graph.holders(u) & kept) >= 3 for u in kept)
    assert 0 not in kept
    assert prune(complete_graph(5), {0, 1}, 3) == frozenset()


# -- PRG ------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.dtype("<u4"), np.dtype("<u8")])
def test_mask_is_aes_ctr_keystream_and_subtract_undoes_add(dtype):
    seed = random_bytes(32)
    expander = MaskExpander(1000, dtype)
    accumulator = np.arange(1000, dtype=dtype)
    expander.add(accumulator, seed)
    keystream = Cipher(algorithms.AES(seed), modes.CTR(bytes(16))).encryptor().update(bytes(1000 * dtype.itemsize))
    assert np.array_equal(accumulator, np.arange(1000, dtype=dtype) + np.frombuffer(keystream, dtype))
    expander.subtract(accumulator, seed)
    assert np.array_equal(accumulator, np.arange(1000, dtype=dtype))
    assert expander.bytes_generated == 2 * 1000 * dtype.itemsize


# -- identity keys --------------------------------------------------------------------


def test_identity_pem_round_trips_and_refuses_other_keys():
    key = new_identity_key()
    pem = identity_to_pem(key)
    assert pem.startswith(b"-----BEGIN PRIVATE KEY-----\n")
    assert public_bytes(identity_from_pem(pem)) == public_bytes(key)
    x25519_pem = new_agreement_key().private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    with pytest.raises(ValueError, match="not an Ed25519 key"):
        identity_from_pem(x25519_pem)
    with pytest.raises(ValueError, match="not an unencrypted PEM private key"):
        identity_from_pem(pem[:40])


def test_fingerprint_is_the_grouped_sha256_of_the_raw_public_key():
    key = public_bytes(new_identity_key())
    shown = fingerprint(key)
    groups = shown.split(":")
    assert len(groups) == 16 and all(len(group) == 4 for group in groups)
    assert "".join(groups) == hashlib.sha256(key).hexdigest()
    assert fingerprint(public_bytes(new_identity_key())) != shown


# -- wire format ----------------------------------------------------------------------

_SESSION = bytes(range(SESSION_ID_BYTES))


def _examples() -> list:
    key, sig = bytes(range(32)), bytes(range(64))
    return [
        AdvertiseKeys(_SESSION, 3, SERVER, cipher_key=key, mask_key=key[::-1], seed_commitment=key, signature=sig),
        KeyDirectory(_SESSION, SERVER, 3, entries=(KeyEntry(1, key, key, key, sig), KeyEntry(3, key, key, key, sig))),
        ShareBundle(_SESSION, SERVER, 3, shares=(SealedShares(0, bytes(SHARE_CIPHERTEXT_BYTES)),)),
        MaskedInput(_SESSION, 3, SERVER, vector=np.arange(5, dtype="<u8")),
        SurvivorList(_SESSION, SERVER, 3, survivors=(0, 3, 9)),
        ListSignature(_SESSION, 3, SERVER, signature=sig),
        UnmaskRequest(
            _SESSION, SERVER, 3, signatures=(SignatureEntry(0, sig),), self_mask_peers=(0, 3), mask_key_peers=(1,)
        ),
        UnmaskResponse(
            _SESSION,
            3,
            SERVER,
            self_mask_shares=(RevealedShare(0, 5), RevealedShare(3, shamir.PRIME - 1)),
            mask_key_shares=(),
        ),
    ]


@pytest.mark.parametrize("message", _examples(), ids=lambda m: type(m).__name__)
def test_every_message_round_trips_and_every_truncation_is_malformed(message):
    raw = message.encode()
    decoded = decode(raw)
    if isinstance(message, MaskedInput):
        assert np.array_equal(decoded.vector, message.vector) and decoded.sender == message.sender
    else:
        assert decoded == message
    for cut in range(len(raw)):
        with pytest.raises(MalformedMessage):
            decode(raw[:cut])
    with pytest.raises(MalformedMessage, match="trailing"):
        decode(raw + b"\0")


def test_header_fields_are_checked():
    raw = bytearray(_examples()[5].encode())
    with pytest.raises(MalformedMessage, match="magic"):
        decode(b"XXXX" + bytes(raw[4:]))
    with pytest.raises(UnsupportedVersion):
        decode(bytes(raw[:4]) + bytes([VERSION + 1]) + bytes(raw[5:]))
    with pytest.raises(MalformedMessage, match="unknown message type"):
        decode(bytes(raw[:5]) + b"\x63" + bytes(raw[6:]))
    with pytest.raises(MalformedMessage, match="belongs to stage"):
        decode(bytes(raw[:6]) + b"\x01" + bytes(raw[7:]))
    assert HEADER.size == 31


def test_duplicate_or_unsorted_ids_are_malformed():
    raw = SurvivorList(_SESSION, SERVER, 3, survivors=(0, 3, 9)).encode()
    unsorted = raw[: HEADER.size + 4] + (9).to_bytes(4, "big") + (3).to_bytes(4, "big") + (0).to_bytes(4, "big")
    with pytest.raises(MalformedMessage, match="increasing"):
        decode(unsorted)


def test_huge_counts_are_refused_before_allocating():
    raw = SurvivorList(_SESSION, SERVER, 3, survivors=()).encode()
    with pytest.raises(MalformedMessage):
        decode(raw[:-4] + (2**32 - 1).to_bytes(4, "big"))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_never_escape_as_other_exceptions(data):
    for candidate in (data, _examples()[1].encode()[: len(data)] + data):
        try:
            decode(candidate)
        except SecAggError:
            pass
