"""Typed protocol messages and their explicit, versioned byte encoding (no pickle).

Every message is a 31-byte big-endian header followed by a type-specific body:

    magic "FSSA" (4) | version u8 | type u8 | stage u8 | session id (16) | sender u32 | recipient u32

The server's address is ``SERVER`` (0xFFFFFFFF); clients are 0..n-1. Bodies are built
from u8/u32 integers, fixed-size byte strings and u32-counted lists of fixed-size records.
Lists keyed by client id must be strictly increasing (one canonical encoding, no
duplicates). Decoding checks every length before reading and refuses trailing bytes, so
any byte string either decodes to exactly one message or raises
:class:`MalformedMessage` (or :class:`UnsupportedVersion`).

Masked vectors are sent as little-endian uint32/uint64 words and decoded without a copy.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Callable, ClassVar, NamedTuple, Sequence, TypeVar

import numpy as np

from .constants import (
    DIGEST_BYTES,
    KEY_BYTES,
    LABEL_ADVERTISE,
    LABEL_KEY_SET,
    LABEL_SHARE_AD,
    LABEL_SURVIVORS,
    MAGIC,
    NONCE_BYTES,
    SIGNATURE_BYTES,
    TAG_BYTES,
    VERSION,
    Stage,
)
from .errors import MalformedMessage, UnsupportedVersion
from .shamir import ELEMENT_BYTES, element_from_bytes, element_to_bytes

HEADER = struct.Struct(">4sBBB16sII")
_U32 = struct.Struct(">I")
SHARE_PLAINTEXT_BYTES = 2 * ELEMENT_BYTES  # self-mask share || mask-key share
SHARE_CIPHERTEXT_BYTES = NONCE_BYTES + SHARE_PLAINTEXT_BYTES + TAG_BYTES
# Fixed-size records of the u32-counted lists, each led by its u32 client id.
_KEY_ENTRY = struct.Struct(f">I{KEY_BYTES}s{KEY_BYTES}s{DIGEST_BYTES}s{SIGNATURE_BYTES}s")
_SEALED = struct.Struct(f">I{SHARE_CIPHERTEXT_BYTES}s")
_SIGNATURE_ENTRY = struct.Struct(f">I{SIGNATURE_BYTES}s")
_REVEALED = struct.Struct(f">I{ELEMENT_BYTES}s")


class MessageType(IntEnum):
    ADVERTISE_KEYS = 1
    KEY_DIRECTORY = 2
    ENCRYPTED_SHARES = 3
    SHARE_BUNDLE = 4
    MASKED_INPUT = 5
    SURVIVOR_LIST = 6
    LIST_SIGNATURE = 7
    UNMASK_REQUEST = 8
    UNMASK_RESPONSE = 9


class KeyEntry(NamedTuple):
    """One client's advertised public keys, its commitment to b_u, and its identity signature over them."""

    client: int
    cipher_key: bytes  # X25519 public key for share encryption
    mask_key: bytes  # X25519 public key for pairwise mask seeds
    seed_commitment: bytes  # crypto.seed_commitment of its self-mask seed b_u
    signature: bytes


class SealedShares(NamedTuple):
    """AES-GCM ciphertext of one (self-mask share, mask-key share) pair; ``peer`` is the other end."""

    peer: int
    ciphertext: bytes


class RevealedShare(NamedTuple):
    peer: int  # whose secret this is a share of
    share: int  # field element


class SignatureEntry(NamedTuple):
    signer: int
    signature: bytes


# -- signed payloads and associated data: what exactly is bound to what ---------------


def advertise_payload(
    session_id: bytes, client: int, cipher_key: bytes, mask_key: bytes, seed_commitment: bytes
) -> bytes:
    return LABEL_ADVERTISE + session_id + _U32.pack(client) + cipher_key + mask_key + seed_commitment


def key_set_digest(session_id: bytes, entries: Sequence[KeyEntry]) -> bytes:
    """SHA-256 over the session id and every advertised key, in client order: the graph's seed.

    The keys are fresh for the instance and drawn by the clients after the session id
    was fixed, so nobody can choose the digest.
    """
    keys = b"".join(_U32.pack(e.client) + e.cipher_key + e.mask_key + e.seed_commitment for e in sorted(entries))
    return hashlib.sha256(LABEL_KEY_SET + session_id + keys).digest()


def survivors_payload(session_id: bytes, key_digest: bytes, survivors: Sequence[int]) -> bytes:
    """What a client signs at ConsistencyCheck: the survivor list and the key set it saw."""
    digest = hashlib.sha256(_pack_ids(survivors)).digest()
    return LABEL_SURVIVORS + session_id + key_digest + digest


def share_associated_data(session_id: bytes, sender: int, recipient: int) -> bytes:
    return LABEL_SHARE_AD + session_id + _U32.pack(sender) + _U32.pack(recipient) + bytes([Stage.SHARE])


# -- messages ---------------------------------------------------------------------------

M = TypeVar("M", bound="Message")


@dataclass(frozen=True)
class Message:
    """Header fields shared by every message. Subclasses add the body."""

    session_id: bytes
    sender: int
    recipient: int

    TYPE: ClassVar[MessageType]
    STAGE: ClassVar[Stage]

    def encode(self) -> bytes:
        writer = _Writer()
        header = (MAGIC, VERSION, self.TYPE, self.STAGE, self.session_id, self.sender, self.recipient)
        writer.raw(HEADER.pack(*header))
        self._write_body(writer)
        return writer.getvalue()

    def _write_body(self, writer: "_Writer") -> None:
        raise NotImplementedError

    @classmethod
    def _read_body(cls: type[M], reader: "_Reader", header: dict) -> M:
        raise NotImplementedError


@dataclass(frozen=True)
class AdvertiseKeys(Message):
    """Client -> server, AdvertiseKeys: two fresh X25519 public keys and a commitment to b_u,
    signed with the session id."""

    TYPE = MessageType.ADVERTISE_KEYS
    STAGE = Stage.ADVERTISE
    cipher_key: bytes
    mask_key: bytes
    seed_commitment: bytes
    signature: bytes

    def entry(self) -> KeyEntry:
        return KeyEntry(self.sender, self.cipher_key, self.mask_key, self.seed_commitment, self.signature)

    def _write_body(self, writer):
        writer.raw(self.cipher_key, KEY_BYTES)
        writer.raw(self.mask_key, KEY_BYTES)
        writer.raw(self.seed_commitment, DIGEST_BYTES)
        writer.raw(self.signature, SIGNATURE_BYTES)

    @classmethod
    def _read_body(cls, reader, header):
        return cls(
            **header,
            cipher_key=reader.raw(KEY_BYTES),
            mask_key=reader.raw(KEY_BYTES),
            seed_commitment=reader.raw(DIGEST_BYTES),
            signature=reader.raw(SIGNATURE_BYTES),
        )


@dataclass(frozen=True)
class KeyDirectory(Message):
    """Server -> client, opens ShareKeys: the advertised keys of every client that advertised.

    The recipient hashes all of them into the key-set digest that seeds the graph, and
    checks the signatures of its live holders, the keys it will use.
    """

    TYPE = MessageType.KEY_DIRECTORY
    STAGE = Stage.SHARE
    entries: tuple[KeyEntry, ...]

    def _write_body(self, writer):
        writer.records(self.entries, writer.key_entry)

    @classmethod
    def _read_body(cls, reader, header):
        entries = reader.records(_KEY_ENTRY, KeyEntry._make)
        return cls(**header, entries=tuple(entries))


@dataclass(frozen=True)
class _SealedSharesMessage(Message):
    shares: tuple[SealedShares, ...]

    def _write_body(self, writer):
        writer.records(self.shares, writer.sealed)

    @classmethod
    def _read_body(cls, reader, header):
        return cls(**header, shares=tuple(reader.records(_SEALED, SealedShares._make)))


@dataclass(frozen=True)
class EncryptedShares(_SealedSharesMessage):
    """Client -> server, ShareKeys: one sealed share pair per holder (``peer`` = recipient)."""

    TYPE = MessageType.ENCRYPTED_SHARES
    STAGE = Stage.SHARE


@dataclass(frozen=True)
class ShareBundle(_SealedSharesMessage):
    """Server -> client, opens MaskedInput: the share pairs addressed to it (``peer`` = sender)."""

    TYPE = MessageType.SHARE_BUNDLE
    STAGE = Stage.MASKED_INPUT


@dataclass(frozen=True, eq=False)
class MaskedInput(Message):
    """Client -> server, MaskedInput: y_u, the masked encoded vector."""

    TYPE = MessageType.MASKED_INPUT
    STAGE = Stage.MASKED_INPUT
    vector: np.ndarray  # little-endian uint32 or uint64

    def _write_body(self, writer):
        itemsize = self.vector.dtype.itemsize
        writer.u8(itemsize)
        writer.u32(self.vector.shape[0])
        writer.raw(memoryview(np.ascontiguousarray(self.vector, dtype=f"<u{itemsize}")).cast("B"))

    @classmethod
    def _read_body(cls, reader, header):
        itemsize = reader.u8()
        if itemsize not in (4, 8):
            raise MalformedMessage(f"masked vector words must be 4 or 8 bytes, not {itemsize}")
        return cls(**header, vector=reader.array(np.dtype(f"<u{itemsize}"), reader.u32()))


@dataclass(frozen=True)
class SurvivorList(Message):
    """Server -> client, opens ConsistencyCheck: the clients whose masked inputs arrived."""

    TYPE = MessageType.SURVIVOR_LIST
    STAGE = Stage.CONSISTENCY
    survivors: tuple[int, ...]

    def _write_body(self, writer):
        writer.ids(self.survivors)

    @classmethod
    def _read_body(cls, reader, header):
        return cls(**header, survivors=reader.ids())


@dataclass(frozen=True)
class ListSignature(Message):
    """Client -> server, ConsistencyCheck: the client's signature on the survivor list."""

    TYPE = MessageType.LIST_SIGNATURE
    STAGE = Stage.CONSISTENCY
    signature: bytes

    def _write_body(self, writer):
        writer.raw(self.signature, SIGNATURE_BYTES)

    @classmethod
    def _read_body(cls, reader, header):
        return cls(**header, signature=reader.raw(SIGNATURE_BYTES))


@dataclass(frozen=True)
class UnmaskRequest(Message):
    """Server -> client, opens Unmask: >= t signatures on the survivor list, and what to reveal.

    ``self_mask_peers`` are survivors (reveal their self-mask share), ``mask_key_peers``
    dropped after ShareKeys (reveal their mask-key share).
    """

    TYPE = MessageType.UNMASK_REQUEST
    STAGE = Stage.UNMASK
    signatures: tuple[SignatureEntry, ...]
    self_mask_peers: tuple[int, ...]
    mask_key_peers: tuple[int, ...]

    def _write_body(self, writer):
        writer.records(self.signatures, writer.list_signature)
        writer.ids(self.self_mask_peers)
        writer.ids(self.mask_key_peers)

    @classmethod
    def _read_body(cls, reader, header):
        signatures = tuple(reader.records(_SIGNATURE_ENTRY, SignatureEntry._make))
        return cls(
            **header,
            signatures=signatures,
            self_mask_peers=reader.ids(),
            mask_key_peers=reader.ids(),
        )


@dataclass(frozen=True)
class UnmaskResponse(Message):
    """Client -> server, Unmask: exactly the shares that were requested."""

    TYPE = MessageType.UNMASK_RESPONSE
    STAGE = Stage.UNMASK
    self_mask_shares: tuple[RevealedShare, ...]
    mask_key_shares: tuple[RevealedShare, ...]

    def _write_body(self, writer):
        writer.records(self.self_mask_shares, writer.revealed)
        writer.records(self.mask_key_shares, writer.revealed)

    @classmethod
    def _read_body(cls, reader, header):
        return cls(
            **header,
            self_mask_shares=tuple(reader.records(_REVEALED, _revealed)),
            mask_key_shares=tuple(reader.records(_REVEALED, _revealed)),
        )


_BY_TYPE: dict[int, type[Message]] = {
    cls.TYPE: cls
    for cls in (
        AdvertiseKeys,
        KeyDirectory,
        EncryptedShares,
        ShareBundle,
        MaskedInput,
        SurvivorList,
        ListSignature,
        UnmaskRequest,
        UnmaskResponse,
    )
}


def decode(raw: bytes) -> Message:
    """Parse one message; raises :class:`MalformedMessage` unless ``raw`` is exactly one."""
    if len(raw) < HEADER.size:
        raise MalformedMessage(f"{len(raw)} bytes is shorter than the header")
    magic, version, type_, stage, session_id, sender, recipient = HEADER.unpack_from(raw)
    if magic != MAGIC:
        raise MalformedMessage("not a secure aggregation message (bad magic)")
    if version != VERSION:
        raise UnsupportedVersion(f"protocol version {version}, expected {VERSION}")
    cls = _BY_TYPE.get(type_)
    if cls is None:
        raise MalformedMessage(f"unknown message type {type_}")
    if stage != cls.STAGE:
        raise MalformedMessage(f"{cls.__name__} belongs to stage {cls.STAGE.label}, header says {stage}")
    reader = _Reader(bytes(raw), HEADER.size)
    header = {"session_id": session_id, "sender": sender, "recipient": recipient}
    message = cls._read_body(reader, header)
    reader.finish()
    return message


# -- byte-level helpers ---------------------------------------------------------------

R = TypeVar("R")


def _pack_ids(ids: Sequence[int]) -> bytes:
    return struct.pack(f">{len(ids)}I", *ids)


class _Writer:
    def __init__(self) -> None:
        self._parts: list[bytes] = []

    def getvalue(self) -> bytes:
        return b"".join(self._parts)

    def u8(self, value: int) -> None:
        self._parts.append(bytes([value]))

    def u32(self, value: int) -> None:
        self._parts.append(_U32.pack(value))

    def raw(self, data: bytes | memoryview, size: int | None = None) -> None:
        if size is not None and len(data) != size:
            raise ValueError(f"field must be {size} bytes, got {len(data)}")
        self._parts.append(data)

    def records(self, items: Sequence[R], write: Callable[[R], None]) -> None:
        self.u32(len(items))
        for item in items:
            write(item)

    def ids(self, ids: Sequence[int]) -> None:
        self.u32(len(ids))
        self._parts.append(_pack_ids(ids))

    def key_entry(self, entry: KeyEntry) -> None:
        self.u32(entry.client)
        self.raw(entry.cipher_key, KEY_BYTES)
        self.raw(entry.mask_key, KEY_BYTES)
        self.raw(entry.seed_commitment, DIGEST_BYTES)
        self.raw(entry.signature, SIGNATURE_BYTES)

    def sealed(self, item: SealedShares) -> None:
        self.u32(item.peer)
        self.raw(item.ciphertext, SHARE_CIPHERTEXT_BYTES)

    def revealed(self, item: RevealedShare) -> None:
        self.u32(item.peer)
        self.raw(element_to_bytes(item.share), ELEMENT_BYTES)

    def list_signature(self, item: SignatureEntry) -> None:
        self.u32(item.signer)
        self.raw(item.signature, SIGNATURE_BYTES)


class _Reader:
    """Bounds-checked cursor over a message; every failure is a :class:`MalformedMessage`."""

    def __init__(self, data: bytes, offset: int) -> None:
        self._data = data
        self._offset = offset

    def _remaining(self) -> int:
        return len(self._data) - self._offset

    def raw(self, size: int) -> bytes:
        if size > self._remaining():
            raise MalformedMessage("message is truncated")
        chunk = self._data[self._offset : self._offset + size]
        self._offset += size
        return chunk

    def u8(self) -> int:
        return self.raw(1)[0]

    def u32(self) -> int:
        return _U32.unpack(self.raw(4))[0]

    def array(self, dtype: np.dtype, count: int) -> np.ndarray:
        """A read-only view of ``count`` words; no copy of the (large) payload."""
        if count * dtype.itemsize > self._remaining():
            raise MalformedMessage("message is truncated")
        words = np.frombuffer(self._data, dtype=dtype, count=count, offset=self._offset)
        self._offset += count * dtype.itemsize
        return words

    def records(self, layout: struct.Struct, make: Callable[[tuple], R]) -> list[R]:
        """A u32-counted list of fixed-size records, keyed by a strictly increasing id."""
        count = self.u32()
        if count * layout.size > self._remaining():
            raise MalformedMessage("record count exceeds message length")
        items = [make(fields) for fields in layout.iter_unpack(self.raw(count * layout.size))]
        _require_increasing([item[0] for item in items])
        return items

    def ids(self) -> tuple[int, ...]:
        count = self.u32()
        if 4 * count > self._remaining():
            raise MalformedMessage("id count exceeds message length")
        ids = struct.unpack(f">{count}I", self.raw(4 * count))
        _require_increasing(ids)
        return ids

    def finish(self) -> None:
        if self._remaining():
            raise MalformedMessage(f"{self._remaining()} trailing bytes")


def _revealed(fields: tuple[int, bytes]) -> RevealedShare:
    return RevealedShare(fields[0], element_from_bytes(fields[1]))


def _require_increasing(ids: Sequence[int]) -> None:
    if any(a >= b for a, b in zip(ids, ids[1:])):
        raise MalformedMessage("ids must be strictly increasing")
