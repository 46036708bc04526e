"""Finding a client-private vector inside what the server holds.

Two forms are searched, because a leak could take either:
- as numbers: a contiguous run of a float vector (a decoded sum, a plaintext upload)
  equal to the needle within ``RTOL``/``ATOL``, which absorb a fixed-point round trip
  (quantization is ~1e-12 at the default encoding) but not any real arithmetic on it;
- as bytes: the needle's little-endian float64 or float32 encoding anywhere inside a raw
  protocol message, at any offset.
"""

from __future__ import annotations

import numpy as np

RTOL = 1e-6
ATOL = 1e-9


def find_run(haystack: np.ndarray, needle: np.ndarray) -> int | None:
    """Start of the first run of ``haystack`` equal to ``needle`` within tolerance, else None."""
    width = needle.size
    if width == 0 or width > haystack.size:
        return None
    # Only positions whose first value matches can start a match; verify those in full.
    starts = np.flatnonzero(np.isclose(haystack[: haystack.size - width + 1], needle[0], rtol=RTOL, atol=ATOL))
    for start in starts:
        if np.allclose(haystack[start : start + width], needle, rtol=RTOL, atol=ATOL):
            return int(start)
    return None


def find_bytes(payload: bytes, needle: np.ndarray) -> tuple[int, str] | None:
    """(offset, dtype name) of the first little-endian float64 or float32 encoding of
    ``needle`` found in ``payload``, at any offset."""
    for dtype in (np.dtype("<f8"), np.dtype("<f4")):
        offset = payload.find(needle.astype(dtype).tobytes())
        if offset >= 0:
            return offset, dtype.name
    return None
