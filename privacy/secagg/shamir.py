"""Shamir t-of-n secret sharing over GF(P), P = 2^256 + 297, written for speed.

P is the smallest prime above 2^256 (the test suite re-checks primality), so any 32-byte
secret is one field element and a share is 33 bytes. The share of holder ``i`` is the
polynomial's value at ``x = i + 1``.

Speed, with plain Python integers:
- :func:`split` runs Horner's rule for all evaluation points and all secrets at once on
  numpy object arrays (the loop over points runs in C), reducing mod P only every few
  steps because evaluation points are small and intermediate values grow slowly.
- :func:`reconstruct` interpolates at 0 with Lagrange coefficients cached per set of
  holders; the server reconstructs many secrets from the same holders, so it pays the
  O(t^2) coefficient computation once.

Polynomial coefficients come from ``secrets.randbelow`` (the OS CSPRNG).
"""

from __future__ import annotations

import math
import secrets
from functools import lru_cache
from typing import Callable, Sequence

import numpy as np

from .errors import MalformedMessage, ReconstructionError

PRIME = 2**256 + 297
ELEMENT_BYTES = 33
SECRET_BYTES = 32
_REDUCE_EVERY = 8  # Horner steps between reductions mod P


def split(secret_values: Sequence[int], xs: Sequence[int], threshold: int) -> list[list[int]]:
    """Share each secret among the points ``xs``; any ``threshold`` shares recover it.

    Returns ``shares[k][i]``, the share of ``secret_values[k]`` at ``xs[i]``.
    """
    if not 1 <= threshold <= len(xs):
        raise ValueError(f"threshold {threshold} impossible with {len(xs)} holders")
    if len(set(xs)) != len(xs) or any(not 0 < x < PRIME for x in xs):
        raise ValueError("evaluation points must be distinct and non-zero")
    # Highest-degree coefficient first; the constant term is the secret.
    coefficients = np.empty((len(secret_values), threshold), dtype=object)
    for k, secret in enumerate(secret_values):
        coefficients[k, :-1] = [secrets.randbelow(PRIME) for _ in range(threshold - 1)]
        coefficients[k, -1] = secret
    points = np.array(list(xs), dtype=object)
    accumulator = np.zeros((len(secret_values), len(points)), dtype=object)
    for degree in range(threshold):
        accumulator = accumulator * points + coefficients[:, degree : degree + 1]
        if degree % _REDUCE_EVERY == _REDUCE_EVERY - 1:
            accumulator %= PRIME
    accumulator %= PRIME
    return [list(map(int, row)) for row in accumulator]


@lru_cache(maxsize=256)
def lagrange_at_zero(xs: tuple[int, ...]) -> tuple[int, ...]:
    """Coefficients l_i with f(0) = sum_i l_i f(x_i) for every polynomial of degree < len(xs)."""
    numerator = math.prod(xs) % PRIME
    coefficients = []
    for i, xi in enumerate(xs):
        denominator = xi * math.prod(xj - xi for j, xj in enumerate(xs) if j != i) % PRIME
        coefficients.append(numerator * pow(denominator, -1, PRIME) % PRIME)
    return tuple(coefficients)


def reconstruct(xs: Sequence[int], ys: Sequence[int]) -> int:
    """The secret shared at points ``xs``; exactly ``threshold`` shares should be passed."""
    weights = lagrange_at_zero(tuple(xs))
    return sum(w * y for w, y in zip(weights, ys, strict=True)) % PRIME


Share = tuple[int, int]  # (x, y): the polynomial's value y at x


def recover(shares: Sequence[Share]) -> bytes | None:
    """The 32-byte secret ``shares`` interpolate to, or None if they give no 32-byte value."""
    xs, ys = zip(*shares)
    element = reconstruct(xs, ys)
    return None if element >> (8 * SECRET_BYTES) else element_to_secret(element)


def corrupted_points(shares: Sequence[Share], threshold: int, valid: Callable[[bytes], bool]) -> list[int] | None:
    """The x of every share off the polynomial of the valid secret, or None if undecidable.

    For when the first ``threshold`` shares give a secret that ``valid`` rejects: each
    subset of ``threshold`` of the first ``threshold + 1`` shares is tried; one that gives
    a valid secret fixes the true polynomial, and a share (x, y) lies on it exactly when
    it and ``threshold - 1`` shares of that subset interpolate to the same secret. None
    when there are only ``threshold`` shares, or more than one of the first
    ``threshold + 1`` is wrong.
    """
    candidates = list(shares[: threshold + 1])
    if len(candidates) <= threshold:
        return None
    for left_out in range(len(candidates)):
        subset = candidates[:left_out] + candidates[left_out + 1 :]
        secret = recover(subset)
        if secret is not None and valid(secret):
            anchors = subset[: threshold - 1]
            return [x for x, y in shares if (x, y) not in subset and recover(anchors + [(x, y)]) != secret]
    return None


def secret_to_element(secret: bytes) -> int:
    if len(secret) != SECRET_BYTES:
        raise ValueError(f"secrets are {SECRET_BYTES} bytes")
    return int.from_bytes(secret, "big")


def element_to_secret(element: int) -> bytes:
    """Inverse of :func:`secret_to_element`; a value >= 2^256 means the shares were wrong."""
    if element >> (8 * SECRET_BYTES):
        raise ReconstructionError("reconstructed value is not a 32-byte secret")
    return element.to_bytes(SECRET_BYTES, "big")


def element_to_bytes(element: int) -> bytes:
    return element.to_bytes(ELEMENT_BYTES, "big")


def element_from_bytes(data: bytes) -> int:
    element = int.from_bytes(data, "big")
    if element >= PRIME:
        raise MalformedMessage("share is not a field element")
    return element
