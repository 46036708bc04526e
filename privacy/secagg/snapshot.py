"""Byte forms for a deployment: the instance's public parameters, and a client between two stages.

In the in-process simulation every party lives in memory for the whole instance. In a
deployment a client may run in a fresh process for every stage (Flower starts one
ClientApp process per message), so what it keeps between stages must be written down and
read back, and the server must send the clients the instance's parameters:

- :func:`encode_config` / :func:`decode_config`: a :class:`SessionConfig`. Decoding runs
  all of its checks, so a client refuses an insecure configuration however it arrived.
- :func:`snapshot_client` / :func:`restore_client`: a :class:`Client`'s protocol state and
  replay guard. The snapshot holds secrets (the X25519 private keys, b_u, pairwise mask
  seeds, held shares): it stays with the client's own process and storage, never goes to
  the server. The long-term identity key and the input vector are not in it; the caller
  loads them from the site's own files at every stage. After MaskedInput the snapshot no
  longer holds b_u or any mask seed, as in memory.

Both are built with the bounds-checked :mod:`wire` writer and reader, no pickle: any byte
string either decodes to exactly one value or raises :class:`MalformedMessage`.
Formats (big-endian):

    config:   "FSSC" | version u8 | session id (16) | roster: u32 count x key (32)
              | federation size u32 | threshold kind u8 (0 count, 1 fraction) and value f64
              | graph u8 (index in GRAPH_KINDS) | degree u32 | bits u8 | clip f64
              | frac_bits u32 | length u32
    client:   "FSCS" | version u8 | replay guard: u32 count x digest (32) | state tag u8 | state fields
"""

from __future__ import annotations

import math
from typing import AbstractSet, Callable, Mapping

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey

from .client import (
    Advertised,
    Client,
    ClientState,
    Finished,
    Fresh,
    InputSent,
    ListSigned,
    SharePair,
    SharesSent,
)
from .config import GRAPH_KINDS, SessionConfig
from .constants import DIGEST_BYTES, KEY_BYTES, SESSION_ID_BYTES, SIGNATURE_BYTES
from .encoding import FixedPoint
from .errors import ConfigurationError, MalformedMessage
from .messages import KeyEntry, survivors_payload
from .shamir import ELEMENT_BYTES, element_from_bytes, element_to_bytes
from .wire import U8, U32, Layout, Reader, Writer, fixed

_CONFIG_MAGIC = b"FSSC"
_CLIENT_MAGIC = b"FSCS"
_VERSION = 1

_PREAMBLE = Layout((fixed(4), U8))
_CONFIG_TAIL = Layout((U32, U8, "d", U8, U32, U8, "d", U32, U32))
_DIGEST = Layout((fixed(DIGEST_BYTES),))
_SEED = Layout((fixed(KEY_BYTES),))
_PEER_KEY = Layout((U32, fixed(KEY_BYTES)))  # peer -> 32-byte key or seed
_KEY_ENTRY = Layout((U32, fixed(KEY_BYTES), fixed(KEY_BYTES), fixed(DIGEST_BYTES), fixed(SIGNATURE_BYTES)))
_ADVERTISED = Layout((fixed(KEY_BYTES), fixed(KEY_BYTES), fixed(KEY_BYTES)))
_PAIR = Layout((fixed(ELEMENT_BYTES), fixed(ELEMENT_BYTES)))
_HELD = Layout((U32, fixed(ELEMENT_BYTES), fixed(ELEMENT_BYTES)))

_COUNT, _FRACTION = 0, 1


# -- the instance's public parameters -------------------------------------------------


def encode_config(config: SessionConfig) -> bytes:
    writer = Writer()
    writer.fields(_PREAMBLE, _CONFIG_MAGIC, _VERSION)
    writer.fields(Layout((fixed(SESSION_ID_BYTES),)), config.session_id)
    writer.u32(len(config.roster))
    writer.fields(Layout((fixed(KEY_BYTES),) * len(config.roster)), *config.roster)
    spec = config.threshold_spec
    kind = _COUNT if isinstance(spec, int) and not isinstance(spec, bool) else _FRACTION
    encoding = config.encoding
    writer.fields(
        _CONFIG_TAIL,
        config.federation_size,
        kind,
        float(spec),
        GRAPH_KINDS.index(config.graph),
        config.degree,
        encoding.bits,
        encoding.clip,
        encoding.frac_bits,
        config.length,
    )
    return writer.getvalue()


def decode_config(raw: bytes) -> SessionConfig:
    """The configuration in ``raw``, checked (:class:`ConfigurationError` if unusable or insecure)."""
    reader = _open(raw, _CONFIG_MAGIC, "session configuration")
    (session_id,) = reader.fields(Layout((fixed(SESSION_ID_BYTES),)))
    count = reader.u32()
    if count * KEY_BYTES > len(raw):
        raise MalformedMessage("roster count exceeds the configuration's length")
    roster = tuple(reader.fields(Layout((fixed(KEY_BYTES),) * count))) if count else ()
    federation_size, kind, spec, graph, degree, bits, clip, frac_bits, length = reader.fields(_CONFIG_TAIL)
    reader.finish()
    if kind not in (_COUNT, _FRACTION) or graph >= len(GRAPH_KINDS):
        raise MalformedMessage("unknown threshold kind or graph in the session configuration")
    if kind == _COUNT and not (math.isfinite(spec) and spec.is_integer()):
        # int() would raise an untyped ValueError (NaN) or OverflowError, or cut 2.5 to 2.
        raise ConfigurationError(f"threshold count must be a whole number, not {spec!r}")
    return SessionConfig(
        session_id=session_id,
        roster=roster,
        federation_size=federation_size,
        threshold_spec=int(spec) if kind == _COUNT else spec,
        graph=GRAPH_KINDS[graph],
        degree=degree,
        encoding=FixedPoint(bits=bits, clip=clip, frac_bits=frac_bits),
        length=length,
    )


# -- a client between two stages ------------------------------------------------------

_TAGS: dict[type, int] = {Fresh: 0, Advertised: 1, SharesSent: 2, InputSent: 3, ListSigned: 4, Finished: 5}


def snapshot_client(client: Client) -> bytes:
    """The client's protocol state and replay guard (secrets included: keep it at the site)."""
    writer = Writer()
    writer.fields(_PREAMBLE, _CLIENT_MAGIC, _VERSION)
    writer.records(_DIGEST, [(digest,) for digest in sorted(client.accepted)])
    state = client.state
    writer.u8(_TAGS[type(state)])
    match state:
        case Advertised():
            writer.fields(
                _ADVERTISED,
                state.cipher_key.private_bytes_raw(),
                state.mask_key.private_bytes_raw(),
                state.self_mask_seed,
            )
            writer.fields(_KEY_ENTRY, *state.entry)
        case SharesSent():
            writer.fields(_DIGEST, state.topology.key_digest)
            writer.records(_PEER_KEY, sorted(state.receive_keys.items()))
            writer.records(_PEER_KEY, sorted(state.mask_seeds.items()))
            writer.fields(_SEED, state.self_mask_seed)
            writer.fields(_PAIR, *map(element_to_bytes, state.own_shares))
        case InputSent() | ListSigned():
            writer.fields(_DIGEST, state.topology.key_digest)
            writer.records(_HELD, _held_rows(state.held))
            if isinstance(state, ListSigned):
                writer.ids(sorted(state.survivors))
    return writer.getvalue()


def restore_client(
    raw: bytes,
    config: SessionConfig,
    index: int,
    identity: Ed25519PrivateKey,
    data: np.ndarray,
    rounding: np.random.Generator,
    unmask_guard: Callable[[AbstractSet[int]], None] | None = None,
    context: bytes = b"",
) -> Client:
    """A client of ``config`` as :func:`snapshot_client` saved it, with its identity, input
    and context put back."""
    client = Client(config, index, identity, data, rounding, unmask_guard, context)
    reader = _open(raw, _CLIENT_MAGIC, "client snapshot")
    accepted = frozenset(digest for (digest,) in reader.records(_DIGEST))
    client.resume(_read_state(reader, config, context), accepted)
    reader.finish()
    return client


def _read_state(reader: Reader, config: SessionConfig, context: bytes) -> ClientState:
    tag = reader.u8()
    if tag == _TAGS[Fresh]:
        return Fresh()
    if tag == _TAGS[Advertised]:
        cipher_key, mask_key, self_mask_seed = reader.fields(_ADVERTISED)
        return Advertised(
            X25519PrivateKey.from_private_bytes(cipher_key),
            X25519PrivateKey.from_private_bytes(mask_key),
            self_mask_seed,
            KeyEntry._make(reader.fields(_KEY_ENTRY)),
        )
    if tag == _TAGS[SharesSent]:
        (digest,) = reader.fields(_DIGEST)
        receive_keys = dict(reader.records(_PEER_KEY))
        mask_seeds = dict(reader.records(_PEER_KEY))
        (self_mask_seed,) = reader.fields(_SEED)
        seed_share, key_share = map(element_from_bytes, reader.fields(_PAIR))
        return SharesSent(config.topology_of(digest), receive_keys, mask_seeds, self_mask_seed, (seed_share, key_share))
    if tag in (_TAGS[InputSent], _TAGS[ListSigned]):
        (digest,) = reader.fields(_DIGEST)
        topology = config.topology_of(digest)
        held = {peer: (element_from_bytes(a), element_from_bytes(b)) for peer, a, b in reader.records(_HELD)}
        if tag == _TAGS[InputSent]:
            return InputSent(topology, held)
        survivors = reader.ids()
        payload = survivors_payload(config.session_id, digest, survivors, context)
        return ListSigned(topology, held, frozenset(survivors), payload)
    if tag == _TAGS[Finished]:
        return Finished()
    raise MalformedMessage(f"unknown client state tag {tag}")


def _held_rows(held: Mapping[int, SharePair]) -> list[tuple[int, bytes, bytes]]:
    return [(peer, element_to_bytes(a), element_to_bytes(b)) for peer, (a, b) in sorted(held.items())]


def _open(raw: bytes, magic: bytes, what: str) -> Reader:
    reader = Reader(bytes(raw))
    if len(raw) < _PREAMBLE.size:
        raise MalformedMessage(f"{what} is truncated")
    found, version = reader.fields(_PREAMBLE)
    if found != magic or version != _VERSION:
        raise MalformedMessage(f"not a version-{_VERSION} {what}")
    return reader
