"""The protocol's messages as typed values, what each party signs, and which fields go on the wire.

Each message is a frozen dataclass: the header fields (session id, sender, recipient) and
its body. :meth:`Message.encode` and :func:`decode` turn it into bytes and back through
:mod:`privacy.secagg.wire` (the header, the bounds-checked reader and writer); the
fixed-size records of the bodies are :class:`wire.Layout` definitions below, one per
record, which fix every field's size. The server's address is ``SERVER`` (0xFFFFFFFF);
clients are 0..n-1. Masked vectors are sent as little-endian uint32/uint64 words and
decoded without a copy.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, ClassVar, NamedTuple, Self, Sequence

import numpy as np

from .constants import (
    DIGEST_BYTES,
    KEY_BYTES,
    LABEL_ADVERTISE,
    LABEL_KEY_SET,
    LABEL_SHARE_AD,
    LABEL_SURVIVORS,
    NONCE_BYTES,
    SIGNATURE_BYTES,
    TAG_BYTES,
    Stage,
)
from .errors import MalformedMessage
from .shamir import ELEMENT_BYTES, element_from_bytes, element_to_bytes
from .wire import U32, Header, Layout, Reader, Writer, fixed, pack_ids, read_header

SHARE_PLAINTEXT_BYTES = 2 * ELEMENT_BYTES  # self-mask share || mask-key share
SHARE_CIPHERTEXT_BYTES = NONCE_BYTES + SHARE_PLAINTEXT_BYTES + TAG_BYTES

# The fixed-size parts of the bodies. A record of a u32-counted list leads with its u32 client id.
_ADVERTISED = Layout((fixed(KEY_BYTES), fixed(KEY_BYTES), fixed(DIGEST_BYTES), fixed(SIGNATURE_BYTES)))
_KEY_ENTRY = Layout((U32, *_ADVERTISED.codes))
_SEALED = Layout((U32, fixed(SHARE_CIPHERTEXT_BYTES)))
_SIGNATURE = Layout((fixed(SIGNATURE_BYTES),))
_SIGNATURE_ENTRY = Layout((U32, *_SIGNATURE.codes))
_REVEALED = Layout((U32, fixed(ELEMENT_BYTES)))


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
    session_id: bytes, client: int, cipher_key: bytes, mask_key: bytes, seed_commitment: bytes, context: bytes = b""
) -> bytes:
    """What a client signs at AdvertiseKeys: its keys, its seed commitment, and its
    ``context`` (as in :func:`survivors_payload`): a peer's keys verify only under the same
    context, so clients given different contexts never share keys."""
    ids = pack_ids([client])
    return (
        LABEL_ADVERTISE + session_id + ids + cipher_key + mask_key + seed_commitment + hashlib.sha256(context).digest()
    )


def key_set_digest(session_id: bytes, entries: Sequence[KeyEntry]) -> bytes:
    """SHA-256 over the session id and every advertised key, in client order: the graph's seed.

    The keys are fresh for the instance and drawn by the clients after the session id
    was fixed, so nobody can choose the digest.
    """
    keys = b"".join(pack_ids([e.client]) + e.cipher_key + e.mask_key + e.seed_commitment for e in sorted(entries))
    return hashlib.sha256(LABEL_KEY_SET + session_id + keys).digest()


def survivors_payload(session_id: bytes, key_digest: bytes, survivors: Sequence[int], context: bytes = b"") -> bytes:
    """What a client signs at ConsistencyCheck: the survivor list, the key set it saw, and
    its ``context``: what the caller binds the instance to (a training round's model, as
    each site received it), so that clients given different contexts sign different
    payloads and none of them unmasks."""
    digest = hashlib.sha256(pack_ids(survivors)).digest()
    return LABEL_SURVIVORS + session_id + key_digest + digest + hashlib.sha256(context).digest()


def share_associated_data(session_id: bytes, sender: int, recipient: int) -> bytes:
    return LABEL_SHARE_AD + session_id + pack_ids([sender, recipient]) + bytes([Stage.SHARE])


# -- messages ---------------------------------------------------------------------------

Envelope = dict[str, Any]
"""The header fields every message constructor takes: session_id, sender, recipient."""


@dataclass(frozen=True)
class Message:
    """Header fields shared by every message. Subclasses add the body."""

    session_id: bytes
    sender: int
    recipient: int

    TYPE: ClassVar[MessageType]
    STAGE: ClassVar[Stage]

    def encode(self) -> bytes:
        writer = Writer(Header(self.TYPE, self.STAGE, self.session_id, self.sender, self.recipient))
        self._write_body(writer)
        return writer.getvalue()

    def _write_body(self, writer: Writer) -> None:
        raise NotImplementedError

    @classmethod
    def _read_body(cls, reader: Reader, envelope: Envelope) -> Self:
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

    def _write_body(self, writer: Writer) -> None:
        writer.fields(_ADVERTISED, self.cipher_key, self.mask_key, self.seed_commitment, self.signature)

    @classmethod
    def _read_body(cls, reader: Reader, envelope: Envelope) -> Self:
        cipher_key, mask_key, seed_commitment, signature = reader.fields(_ADVERTISED)
        return cls(
            **envelope, cipher_key=cipher_key, mask_key=mask_key, seed_commitment=seed_commitment, signature=signature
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

    def _write_body(self, writer: Writer) -> None:
        writer.records(_KEY_ENTRY, self.entries)

    @classmethod
    def _read_body(cls, reader: Reader, envelope: Envelope) -> Self:
        return cls(**envelope, entries=tuple(KeyEntry._make(row) for row in reader.records(_KEY_ENTRY)))


@dataclass(frozen=True)
class _SealedSharesMessage(Message):
    shares: tuple[SealedShares, ...]

    def _write_body(self, writer: Writer) -> None:
        writer.records(_SEALED, self.shares)

    @classmethod
    def _read_body(cls, reader: Reader, envelope: Envelope) -> Self:
        return cls(**envelope, shares=tuple(SealedShares._make(row) for row in reader.records(_SEALED)))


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
    """Client -> server, MaskedInput: y_u, the masked encoded vector (word size u8, word count u32, words)."""

    TYPE = MessageType.MASKED_INPUT
    STAGE = Stage.MASKED_INPUT
    vector: np.ndarray  # little-endian uint32 or uint64

    def _write_body(self, writer: Writer) -> None:
        writer.u8(self.vector.dtype.itemsize)
        writer.u32(self.vector.shape[0])
        writer.words(self.vector)

    @classmethod
    def _read_body(cls, reader: Reader, envelope: Envelope) -> Self:
        itemsize = reader.u8()
        if itemsize not in (4, 8):
            raise MalformedMessage(f"masked vector words must be 4 or 8 bytes, not {itemsize}")
        return cls(**envelope, vector=reader.words(np.dtype(f"<u{itemsize}"), reader.u32()))


@dataclass(frozen=True)
class SurvivorList(Message):
    """Server -> client, opens ConsistencyCheck: the clients whose masked inputs arrived."""

    TYPE = MessageType.SURVIVOR_LIST
    STAGE = Stage.CONSISTENCY
    survivors: tuple[int, ...]

    def _write_body(self, writer: Writer) -> None:
        writer.ids(self.survivors)

    @classmethod
    def _read_body(cls, reader: Reader, envelope: Envelope) -> Self:
        return cls(**envelope, survivors=reader.ids())


@dataclass(frozen=True)
class ListSignature(Message):
    """Client -> server, ConsistencyCheck: the client's signature on the survivor list."""

    TYPE = MessageType.LIST_SIGNATURE
    STAGE = Stage.CONSISTENCY
    signature: bytes

    def _write_body(self, writer: Writer) -> None:
        writer.fields(_SIGNATURE, self.signature)

    @classmethod
    def _read_body(cls, reader: Reader, envelope: Envelope) -> Self:
        (signature,) = reader.fields(_SIGNATURE)
        return cls(**envelope, signature=signature)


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

    def _write_body(self, writer: Writer) -> None:
        writer.records(_SIGNATURE_ENTRY, self.signatures)
        writer.ids(self.self_mask_peers)
        writer.ids(self.mask_key_peers)

    @classmethod
    def _read_body(cls, reader: Reader, envelope: Envelope) -> Self:
        signatures = tuple(SignatureEntry._make(row) for row in reader.records(_SIGNATURE_ENTRY))
        return cls(**envelope, signatures=signatures, self_mask_peers=reader.ids(), mask_key_peers=reader.ids())


@dataclass(frozen=True)
class UnmaskResponse(Message):
    """Client -> server, Unmask: exactly the shares that were requested."""

    TYPE = MessageType.UNMASK_RESPONSE
    STAGE = Stage.UNMASK
    self_mask_shares: tuple[RevealedShare, ...]
    mask_key_shares: tuple[RevealedShare, ...]

    def _write_body(self, writer: Writer) -> None:
        _write_revealed(writer, self.self_mask_shares)
        _write_revealed(writer, self.mask_key_shares)

    @classmethod
    def _read_body(cls, reader: Reader, envelope: Envelope) -> Self:
        self_mask_shares = _read_revealed(reader)
        return cls(**envelope, self_mask_shares=self_mask_shares, mask_key_shares=_read_revealed(reader))


def _write_revealed(writer: Writer, shares: Sequence[RevealedShare]) -> None:
    writer.records(_REVEALED, [(item.peer, element_to_bytes(item.share)) for item in shares])


def _read_revealed(reader: Reader) -> tuple[RevealedShare, ...]:
    return tuple(RevealedShare(peer, element_from_bytes(share)) for peer, share in reader.records(_REVEALED))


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
    header, reader = read_header(raw)
    cls = _BY_TYPE.get(header.type)
    if cls is None:
        raise MalformedMessage(f"unknown message type {header.type}")
    if header.stage != cls.STAGE:
        raise MalformedMessage(f"{cls.__name__} belongs to stage {cls.STAGE.label}, header says {header.stage}")
    envelope = {"session_id": header.session_id, "sender": header.sender, "recipient": header.recipient}
    message = cls._read_body(reader, envelope)
    reader.finish()
    return message
