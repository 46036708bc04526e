"""Finding client-private vectors inside what the server holds.

Two forms are searched, because a leak could take either:
- as numbers: a contiguous run of a float vector (a decoded sum, a plaintext upload)
  equal to the needle within ``RTOL``/``ATOL``, which absorb a fixed-point round trip
  (quantization is ~1e-12 at the default encoding) but not any real arithmetic on it;
- as bytes: the needle's little-endian float64 or float32 encoding anywhere inside a raw
  protocol message, at any offset.

:class:`Needles` searches for all needles at once: an explanation adds more than a thousand
vectors to the projection's few dozen per client, and one pass per needle over every file
of the server's view grows with their number (on a default grid-world run, 22 s instead of
1.6 s for the projections and one explanation). A haystack is read once per search (its
values sorted; its bytes read as 8- or 4-byte integers at each alignment and looked up
among the needles' first bytes), and only the positions where a needle's first value or
first bytes occur are compared in full.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

RTOL = 1e-6
ATOL = 1e-9
# float64 first: a needle found in both encodings is reported as float64.
BYTE_ORDERS: tuple[np.dtype, ...] = (np.dtype("<f8"), np.dtype("<f4"))
_KEY_TYPES: dict[int, np.dtype] = {8: np.dtype("<u8"), 4: np.dtype("<u4")}  # a needle's first bytes as one integer


class Needles:
    """Vectors to look for, each searched as a run of numbers and as bytes."""

    def __init__(self, vectors: Sequence[np.ndarray]) -> None:
        self.vectors = [np.asarray(v, dtype=np.float64).reshape(-1) for v in vectors]
        searchable = [i for i, v in enumerate(self.vectors) if v.size]  # an empty vector is found nowhere
        self._searchable = np.array(searchable, dtype=np.int64)
        self._firsts = np.array([self.vectors[i][0] for i in searchable])
        self._encodings = [{i: self.vectors[i].astype(dtype).tobytes() for i in searchable} for dtype in BYTE_ORDERS]
        # Per byte order: each needle's first bytes as an integer -> the needles that start so.
        self._by_key: list[dict[int, list[int]]] = []
        for dtype, encodings in zip(BYTE_ORDERS, self._encodings):
            by_key: dict[int, list[int]] = {}
            for i, raw in encodings.items():
                by_key.setdefault(_first_key(raw, dtype.itemsize), []).append(i)
            self._by_key.append(by_key)
        self._keys = [
            np.array(sorted(by_key), dtype=_KEY_TYPES[dtype.itemsize])
            for dtype, by_key in zip(BYTE_ORDERS, self._by_key)
        ]

    def find_runs(self, haystack: np.ndarray) -> dict[int, int]:
        """Needle index -> start of its first run in ``haystack`` equal to it within tolerance."""
        values = np.asarray(haystack, dtype=np.float64).reshape(-1)
        if not values.size or not self._firsts.size:
            return {}
        order = np.argsort(values, kind="stable")
        ordered = values[order]
        # np.isclose(value, first) holds where |value - first| <= ATOL + RTOL |first|; the window
        # is widened by a hair so that rounding in first +- tolerance never drops a candidate.
        tolerance = (ATOL + RTOL * np.abs(self._firsts)) * (1 + 1e-9) + 1e-300
        low = np.searchsorted(ordered, self._firsts - tolerance, side="left")
        high = np.searchsorted(ordered, self._firsts + tolerance, side="right")
        found = {}
        for j in np.flatnonzero(high > low).tolist():
            index = int(self._searchable[j])
            needle = self.vectors[index]
            starts = np.sort(order[low[j] : high[j]])
            for start in starts[starts <= values.size - needle.size].tolist():
                if np.allclose(values[start : start + needle.size], needle, rtol=RTOL, atol=ATOL):
                    found[index] = start
                    break
        return found

    def find_bytes(self, payload: bytes) -> dict[int, tuple[int, str]]:
        """Needle index -> (offset, dtype name) of its first float64 encoding in ``payload``,
        or else of its first float32 encoding."""
        found: dict[int, tuple[int, str]] = {}
        for dtype, encodings, by_key, keys in zip(BYTE_ORDERS, self._encodings, self._by_key, self._keys):
            if not keys.size:
                continue
            for offset in _offsets_of(payload, keys).tolist():
                for i in by_key[_first_key(payload[offset : offset + dtype.itemsize], dtype.itemsize)]:
                    if i not in found and payload.startswith(encodings[i], offset):
                        found[i] = (offset, dtype.name)
        return found


def _first_key(raw: bytes, width: int) -> int:
    """The first ``width`` bytes of ``raw`` as a little-endian integer."""
    return int.from_bytes(raw[:width], "little")


def _offsets_of(payload: bytes, keys: np.ndarray) -> np.ndarray:
    """Ascending offsets at which ``payload`` holds one of ``keys`` (sorted integers of one
    width), read as that many little-endian bytes: one read of the payload per alignment."""
    width = keys.dtype.itemsize
    hits = []
    for shift in range(min(width, len(payload))):
        words = np.frombuffer(payload, dtype=keys.dtype, count=(len(payload) - shift) // width, offset=shift)
        place = np.minimum(np.searchsorted(keys, words), len(keys) - 1)
        hits.append(np.flatnonzero(keys[place] == words) * width + shift)
    return np.sort(np.concatenate(hits)) if hits else np.zeros(0, dtype=np.int64)
