"""Finding client-private vectors inside what the server holds.

Two forms are searched, because a leak could take either:
- as numbers: a contiguous run of a float vector (a decoded sum, a plaintext upload)
  equal to the needle within ``RTOL``/``ATOL``, which absorb a fixed-point round trip
  (quantization is ~1e-12 at the default encoding) but not any real arithmetic on it;
- as bytes: the needle's little-endian float64 or float32 encoding anywhere inside a raw
  protocol message, at any offset.

:class:`Needles` searches for all needles at once: an explanation adds thousands of
representations to the projection's few dozen vectors, and one pass per needle over every
file of the server's view would take minutes. A haystack is indexed once (its values
sorted, or its bytes keyed by the 8 or 4 bytes at every offset) and only the positions
where a needle's first value or first bytes occur are compared in full.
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

    def __len__(self) -> int:
        return len(self.vectors)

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
        data = np.frombuffer(payload, dtype=np.uint8)
        for dtype, encodings in zip(BYTE_ORDERS, self._encodings):
            width = dtype.itemsize
            pending = {i: raw for i, raw in encodings.items() if i not in found and len(raw) <= len(payload)}
            if not pending or len(data) < width:
                continue
            keys = np.lib.stride_tricks.sliding_window_view(data, width).copy().view(_KEY_TYPES[width]).reshape(-1)
            by_key: dict[int, list[int]] = {}
            for i, raw in pending.items():
                by_key.setdefault(int(np.frombuffer(raw[:width], dtype=_KEY_TYPES[width])[0]), []).append(i)
            wanted = np.fromiter(by_key, dtype=_KEY_TYPES[width], count=len(by_key))
            for offset in np.flatnonzero(np.isin(keys, wanted)).tolist():
                for i in by_key[int(keys[offset])]:
                    if i not in found and payload.startswith(pending[i], offset):
                        found[i] = (offset, dtype.name)
        return found
