"""The byte format of every message: framing, and a bounds-checked writer and reader.

Every message is a 31-byte big-endian header followed by a type-specific body:

    magic "FSSA" (4) | version u8 | type u8 | stage u8 | session id (16) | sender u32 | recipient u32

Bodies are built from u8/u32 integers, fixed-size byte strings, u32-counted lists of
fixed-size records, u32-counted id lists and little-endian word arrays. Each fixed-size
part is one :class:`Layout`, whose struct codes are the only place its field sizes are
written; the writer checks every byte string against them. Lists keyed by client id must
be strictly increasing (one canonical encoding, no duplicates). The reader checks every
length before reading and :meth:`Reader.finish` refuses trailing bytes, so any byte
string either decodes to exactly one message or raises :class:`MalformedMessage` (or
:class:`UnsupportedVersion`).

This module knows bytes only; which fields make up which message is
:mod:`privacy.secagg.messages`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import cached_property
from typing import Any, NamedTuple, Sequence

import numpy as np

from .constants import MAGIC, SESSION_ID_BYTES, VERSION
from .errors import MalformedMessage, UnsupportedVersion

U8 = "B"
U32 = "I"


def fixed(size: int) -> str:
    """The struct code of a byte string of exactly ``size`` bytes."""
    return f"{size}s"


@dataclass(frozen=True)
class Layout:
    """A fixed-size run of big-endian fields, given by their struct codes (``U8``, ``U32``, ``fixed(n)``)."""

    codes: tuple[str, ...]

    @cached_property
    def _struct(self) -> struct.Struct:
        return struct.Struct(">" + "".join(self.codes))

    @cached_property
    def _strings(self) -> tuple[tuple[int, int], ...]:
        """(position, size) of each byte-string field."""
        return tuple((i, struct.calcsize(code)) for i, code in enumerate(self.codes) if code.endswith("s"))

    @property
    def size(self) -> int:
        return self._struct.size

    def pack(self, rows: Sequence[Sequence[Any]]) -> bytes:
        """Consecutive records, one per row; a byte string of the wrong size is a ``ValueError``, never padded."""
        if not rows:
            return b""
        columns = list(zip(*rows, strict=True))  # column-wise, so that the checks and packing run in C
        for position, size in self._strings:
            lengths = set(map(len, columns[position]))
            if lengths != {size}:
                raise ValueError(f"field must be {size} bytes, got {min(lengths - {size})}")
        return b"".join(map(self._struct.pack, *columns))

    def unpack(self, data: bytes) -> list[tuple[Any, ...]]:
        """Consecutive records from ``data``, whose length is a multiple of :attr:`size`."""
        return list(self._struct.iter_unpack(data))


HEADER = Layout(("4s", U8, U8, U8, fixed(SESSION_ID_BYTES), U32, U32))
_U32 = Layout((U32,))  # a count, or one client id


class Header(NamedTuple):
    """The header fields after magic and version."""

    type: int
    stage: int
    session_id: bytes
    sender: int
    recipient: int


def pack_ids(ids: Sequence[int]) -> bytes:
    """Client ids as consecutive u32s (no count)."""
    return struct.pack(f">{len(ids)}{U32}", *ids)


class Writer:
    """Collects the parts of one message (or, without a header, of another record such as a client snapshot)."""

    def __init__(self, header: Header | None = None) -> None:
        self._parts: list[bytes | memoryview] = [] if header is None else [HEADER.pack([(MAGIC, VERSION, *header)])]

    def getvalue(self) -> bytes:
        return b"".join(self._parts)

    def u8(self, value: int) -> None:
        self._parts.append(bytes([value]))

    def u32(self, value: int) -> None:
        self.fields(_U32, value)

    def fields(self, layout: Layout, *values: Any) -> None:
        self._parts.append(layout.pack([values]))

    def records(self, layout: Layout, rows: Sequence[Sequence[Any]]) -> None:
        """A u32 count, then each row packed by ``layout`` (its first field the increasing id)."""
        self.u32(len(rows))
        self._parts.append(layout.pack(rows))

    def ids(self, ids: Sequence[int]) -> None:
        self.u32(len(ids))
        self._parts.append(pack_ids(ids))

    def words(self, vector: np.ndarray) -> None:
        """The vector's little-endian words, without a count (the caller writes the shape)."""
        itemsize = vector.dtype.itemsize
        self._parts.append(np.ascontiguousarray(vector, dtype=f"<u{itemsize}").data.cast("B"))


class Reader:
    """Bounds-checked cursor over one message; every failure is a :class:`MalformedMessage`."""

    def __init__(self, data: bytes) -> None:
        self._data = data
        self._offset = 0

    def _remaining(self) -> int:
        return len(self._data) - self._offset

    def _take(self, size: int) -> bytes:
        if size > self._remaining():
            raise MalformedMessage("message is truncated")
        chunk = self._data[self._offset : self._offset + size]
        self._offset += size
        return chunk

    def u8(self) -> int:
        return self._take(1)[0]

    def u32(self) -> int:
        (value,) = self.fields(_U32)
        return value

    def fields(self, layout: Layout) -> tuple[Any, ...]:
        (values,) = layout.unpack(self._take(layout.size))
        return values

    def records(self, layout: Layout) -> list[tuple[Any, ...]]:
        """A u32-counted list of ``layout`` records, keyed by a strictly increasing first field."""
        count = self.u32()
        if count * layout.size > self._remaining():
            raise MalformedMessage("record count exceeds message length")
        rows = layout.unpack(self._take(count * layout.size))
        _require_increasing([row[0] for row in rows])
        return rows

    def ids(self) -> tuple[int, ...]:
        count = self.u32()
        if count * _U32.size > self._remaining():
            raise MalformedMessage("id count exceeds message length")
        ids: tuple[int, ...] = struct.unpack(f">{count}{U32}", self._take(count * _U32.size))
        _require_increasing(ids)
        return ids

    def words(self, dtype: np.dtype, count: int) -> np.ndarray:
        """A read-only view of ``count`` words; no copy of the (large) payload."""
        if count * dtype.itemsize > self._remaining():
            raise MalformedMessage("message is truncated")
        words = np.frombuffer(self._data, dtype=dtype, count=count, offset=self._offset)
        self._offset += count * dtype.itemsize
        return words

    def finish(self) -> None:
        if self._remaining():
            raise MalformedMessage(f"{self._remaining()} trailing bytes")


def read_header(raw: bytes) -> tuple[Header, Reader]:
    """The header of ``raw``, after checking magic and version, and a reader positioned on the body."""
    if len(raw) < HEADER.size:
        raise MalformedMessage(f"{len(raw)} bytes is shorter than the header")
    reader = Reader(bytes(raw))
    magic, version, *fields = reader.fields(HEADER)
    if magic != MAGIC:
        raise MalformedMessage("not a secure aggregation message (bad magic)")
    if version != VERSION:
        raise UnsupportedVersion(f"protocol version {version}, expected {VERSION}")
    return Header(*fields), reader


def _require_increasing(ids: Sequence[int]) -> None:
    if any(a >= b for a, b in zip(ids, ids[1:])):
        raise MalformedMessage("ids must be strictly increasing")
