"""The privacy ledger: an append-only, hash-chained JSON-lines file in the run directory.

Each line is one JSON object:
    {"seq": n, "kind": "...", "time": ..., <fields>, "prev": <hash of line n-1>, "hash": <hash>}
where ``hash`` is the SHA-256 (hex) of the canonical JSON of the entry without ``hash``
(so it covers ``prev``, chaining every entry to all before it). The first entry's ``prev``
is 64 zeros. Entries are written with one ``write`` each, flushed and fsynced, so a crash
loses at most the entry being written, and a torn last line is detectable and never
corrupts the ones before it.

Writing: :class:`PrivacyLedger`, which refuses an entry whose fields are not those of its
kind's record in ``audit.schema``. Reading: :func:`scan_ledger` (every line, with its line
number, for the audit), :func:`read_entries` (the complete entries, for resuming).
Verifying: :func:`verify_chain`.

What the chain proves: any edit, deletion, insertion or reordering of lines that does not
also rewrite every later hash. SHA-256 is unkeyed, so someone who rewrites the whole tail
consistently is caught only by comparing the final hash (:attr:`ChainStatus.head`, which
the audit prints) with a copy kept elsewhere.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from .findings import AuditDataError, Finding
from .schema import ENVELOPE_FIELDS, LEDGER_FILE, LedgerRecord, entry_problem, kind_of

GENESIS = "0" * 64
NUMBER = (int, float)  # JSON writes the float 1.0 as 1 when the writer had an int


def canonical(entry: dict[str, Any]) -> bytes:
    return json.dumps(entry, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def entry_hash(entry: dict[str, Any]) -> str:
    return hashlib.sha256(canonical({k: v for k, v in entry.items() if k != "hash"})).hexdigest()


class LedgerSchemaError(ValueError):
    """An entry that is not a record of its kind: a bug in the writer, never written."""


class PrivacyLedger:
    """Appends entries; on opening an existing ledger it continues its chain (resume)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._seq, self._prev = 0, GENESIS
        self._drop_torn_tail()
        for entry in read_entries(self.path):
            self._seq, self._prev = entry["seq"] + 1, entry["hash"]

    def _drop_torn_tail(self) -> None:
        """A crash mid-write leaves an unterminated last line; cut it before appending."""
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            with open(self.path, "r+b") as handle:
                handle.truncate(data.rfind(b"\n") + 1)

    def append_record(self, record: LedgerRecord) -> dict[str, Any]:
        """Write ``record`` as an entry of its kind; returns the entry as written."""
        return self.append(kind_of(record), **dataclasses.asdict(record))

    def append(self, kind: str, **fields: Any) -> dict[str, Any]:
        """Write one entry of ``kind`` (a ``LedgerKind``); its fields must be exactly those of
        the kind's record (``audit.schema.RECORDS``), or :class:`LedgerSchemaError`."""
        problem = entry_problem(kind, fields)
        if problem is not None:
            raise LedgerSchemaError(f"refusing to write to {self.path}: {problem}")
        entry = {"seq": self._seq, "kind": kind, "time": time.time(), **fields, "prev": self._prev}
        entry["hash"] = entry_hash(entry)
        line = canonical(entry) + b"\n"
        with open(self.path, "ab") as handle:
            handle.write(line)
            handle.flush()
            os.fsync(handle.fileno())
        self._seq, self._prev = self._seq + 1, entry["hash"]
        return entry


# -- reading ------------------------------------------------------------------------------


@dataclass(frozen=True)
class LedgerEntry:
    """A line of the ledger that holds a JSON object (not yet judged: see ``problem``)."""

    number: int  # 1-based, as an editor shows it
    entry: dict[str, Any]
    file: str = LEDGER_FILE  # the ledger as findings name it: with its directory when an audit reads two

    @property
    def where(self) -> str:
        return f"{self.file}:{self.number}"

    @property
    def kind(self) -> str | None:
        kind = self.entry.get("kind")
        return kind if isinstance(kind, str) else None

    @property
    def problem(self) -> str | None:
        """Why the entry is not a record of its kind (``audit.schema``), or None."""
        return entry_problem(self.entry.get("kind"), (name for name in self.entry if name not in ENVELOPE_FIELDS))

    def field(self, name: str, kind: type | tuple[type, ...] = object) -> Any:
        """``entry[name]``, or an :class:`AuditDataError` naming this line if absent or mistyped."""
        value = self.entry.get(name)
        kinds = kind if isinstance(kind, tuple) else (kind,)
        # bool is an int subclass in Python, but JSON's true is not a count or a client id.
        if value is None or not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
            expected = " or ".join(k.__name__ for k in kinds)
            raise AuditDataError(Finding(self.where, f"{self.kind} entry: field {name!r} is missing or not {expected}"))
        return value


@dataclass(frozen=True)
class UnreadableLine:
    """A line of the ledger that is not a JSON object."""

    number: int
    error: str  # "not valid JSON", "empty line", "not a JSON object"


LedgerLine = LedgerEntry | UnreadableLine


@dataclass(frozen=True)
class LedgerScan:
    lines: tuple[LedgerLine, ...]  # every newline-terminated line, in file order
    torn_line: int | None  # number of an unterminated last line (a crash mid-write), else None

    @property
    def entries(self) -> tuple[LedgerEntry, ...]:
        """The lines that are JSON objects (unreadable ones are the chain check's business)."""
        return tuple(line for line in self.lines if isinstance(line, LedgerEntry))


def scan_ledger(path: str | Path, file: str = LEDGER_FILE) -> LedgerScan:
    """Classify every line; ``file`` is how each entry's ``where`` names the ledger. The
    writer ends each entry with a newline, so an unterminated last line is the entry a
    crash interrupted, whatever it contains; it is set aside, exactly as
    :class:`PrivacyLedger` drops it on resume."""
    data = Path(path).read_bytes() if Path(path).exists() else b""
    raw_lines = data.split(b"\n")
    torn = len(raw_lines) if raw_lines[-1] else None  # text after the last newline
    lines = tuple(_parse_line(number, raw, file) for number, raw in enumerate(raw_lines[:-1], start=1))
    return LedgerScan(lines, torn)


def _parse_line(number: int, raw: bytes, file: str) -> LedgerLine:
    try:
        entry = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return UnreadableLine(number, "not valid JSON" if raw else "empty line")
    if not isinstance(entry, dict):
        return UnreadableLine(number, "not a JSON object")
    return LedgerEntry(number, entry, file)


def read_entries(path: str | Path) -> Iterator[dict[str, Any]]:
    """Complete entries in file order; a torn final line (a crash mid-write) is skipped.

    Raises ``ValueError`` on any other unreadable line: resuming onto a damaged ledger
    would hide the damage.
    """
    for line in scan_ledger(path).lines:
        if isinstance(line, UnreadableLine):
            raise ValueError(f"{path}:{line.number}: {line.error}")
        yield line.entry


# -- verifying ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ChainBreak:
    line: int
    reason: str


@dataclass(frozen=True)
class ChainStatus:
    verified: int  # entries, from the first, whose seq, link and hash all check out
    head: str  # hash of the last verified entry (GENESIS if none)
    broken: ChainBreak | None  # the first line that does not verify; later lines are not judged
    torn_line: int | None  # an unterminated last line, excluded from the chain

    @property
    def intact(self) -> bool:
        return self.broken is None


def verify_chain(scan: LedgerScan) -> ChainStatus:
    """Walk the lines in order; stop at the first that does not continue the chain.

    Only the first break is reported because every later line is then unanchored: after
    a deletion, say, each following seq is off by one, which is one problem, not many.
    """
    head, verified = GENESIS, 0
    for line in scan.lines:
        if isinstance(line, UnreadableLine):
            return ChainStatus(verified, head, ChainBreak(line.number, line.error), scan.torn_line)
        reason = _link_problem(line.entry, expected_seq=verified, expected_prev=head)
        if reason is not None:
            return ChainStatus(verified, head, ChainBreak(line.number, reason), scan.torn_line)
        head, verified = line.entry["hash"], verified + 1
    return ChainStatus(verified, head, None, scan.torn_line)


def _link_problem(entry: dict[str, Any], *, expected_seq: int, expected_prev: str) -> str | None:
    missing = [name for name in ("seq", "prev", "hash") if name not in entry]
    if missing:
        return f"entry has no {', '.join(missing)}"
    if entry["seq"] != expected_seq:
        return f"seq is {entry['seq']!r}, expected {expected_seq} (a line was deleted, inserted or moved here)"
    if entry["prev"] != expected_prev:
        return "prev does not match the hash of the entry before it (the chain was spliced)"
    try:
        recomputed = entry_hash(entry)
    except ValueError:  # json.loads accepts NaN and Infinity; the writer never emits them
        return "entry holds a non-finite number, which the writer never writes"
    if entry["hash"] != recomputed:
        return "content does not match its hash (the entry was edited)"
    return None
