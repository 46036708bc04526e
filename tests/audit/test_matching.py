"""``audit.matching.Needles`` finds exactly what a search of every needle at every offset
finds: the first run equal within tolerance, the first float64 encoding, else the first
float32 one."""

from __future__ import annotations

import numpy as np
import pytest

from audit.matching import ATOL, RTOL, Needles


def _first_run(haystack: np.ndarray, needle: np.ndarray) -> int | None:
    for start in range(haystack.size - needle.size + 1):
        if needle.size and np.allclose(haystack[start : start + needle.size], needle, rtol=RTOL, atol=ATOL):
            return start
    return None


def _first_bytes(payload: bytes, needle: np.ndarray) -> tuple[int, str] | None:
    for dtype in ("<f8", "<f4"):
        offset = payload.find(needle.astype(dtype).tobytes()) if needle.size else -1
        if offset >= 0:
            return offset, np.dtype(dtype).name
    return None


@pytest.mark.parametrize("seed", range(6))
def test_runs_are_found_as_a_search_at_every_offset_finds_them(seed):
    rng = np.random.default_rng(seed)
    haystack = rng.normal(size=300)
    needles = [rng.normal(size=rng.integers(1, 6)) for _ in range(40)]
    for i in range(0, 40, 3):  # planted, some twice, some with fixed-point noise, some across a later copy
        start = int(rng.integers(0, 300 - needles[i].size))
        haystack[start : start + needles[i].size] = needles[i] + rng.normal(scale=1e-12, size=needles[i].size)
    needles[5] = haystack[10:14].copy()
    needles[6] = haystack[10:12] + 1e-3  # off by far more than the tolerance: not a match
    needles.append(np.zeros(0))  # empty: found nowhere
    found = Needles(needles).find_runs(haystack)
    expected = {i: start for i, needle in enumerate(needles) if (start := _first_run(haystack, needle)) is not None}
    assert found == expected and 5 in found and 6 not in found


@pytest.mark.parametrize("seed", range(6))
def test_bytes_are_found_as_a_search_at_every_offset_finds_them(seed):
    rng = np.random.default_rng(seed)
    payload = bytearray(rng.integers(0, 256, size=4000, dtype=np.uint8).tobytes())
    needles = [rng.normal(size=rng.integers(1, 5)) for _ in range(30)]
    for i in range(0, 30, 2):
        encoded = needles[i].astype("<f8" if i % 4 else "<f4").tobytes()
        offset = int(rng.integers(0, len(payload) - len(encoded)))
        payload[offset : offset + len(encoded)] = encoded
    found = Needles(needles).find_bytes(bytes(payload))
    expected = {i: hit for i, needle in enumerate(needles) if (hit := _first_bytes(bytes(payload), needle)) is not None}
    assert found == expected and len(found) >= 10
    assert {dtype for _, dtype in found.values()} == {"float64", "float32"}


def test_a_needle_in_both_encodings_is_reported_as_float64_at_its_first_offset():
    needle = np.array([0.25, -1.5])
    payload = b"x" * 3 + needle.astype("<f4").tobytes() + needle.astype("<f8").tobytes() * 2
    assert Needles([needle]).find_bytes(payload) == {0: (11, "float64")}
    assert Needles([needle]).find_bytes(b"short") == {}
