"""The cryptographic primitives the protocol is built from, all from ``cryptography``.

- Identity: long-term Ed25519 keys; a roster maps client indices to public keys. A key
  is stored as unencrypted PKCS#8 PEM (:func:`identity_to_pem`) and shown as the SHA-256
  fingerprint of its raw public key (:func:`fingerprint`).
- Key agreement: X25519; raw shared secrets are never used directly, only through
  HKDF-SHA256 with the session id as salt and the purpose and party ids as info.
- Share encryption: AES-256-GCM, random 96-bit nonce, caller-supplied associated data.
- Self-mask commitment: SHA-256 over the session, the client and b_u, signed with the
  advertised keys, so the server can check every b_u it reconstructs.
- Mask PRG: AES-256-CTR keystream with the 32-byte seed as key and a zero IV. Every seed
  is used for exactly one keystream, so the fixed IV never repeats under one key. The
  same expansion of a public seed gives public randomness every party can recompute
  (:func:`public_words`, for the sparse graph).

Every secret comes from ``os.urandom`` (via :func:`random_bytes`); private keys are built
from those bytes rather than from the library's own generator, so the claim "every secret
comes from the OS CSPRNG" can be checked by reading this one file.
"""

from __future__ import annotations

import os
import struct
import time

import numpy as np
from cryptography.exceptions import InvalidSignature, InvalidTag
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from .constants import KEY_BYTES, LABEL_MASK_SEED, LABEL_SEED_COMMITMENT, LABEL_SHARE_KEY, NONCE_BYTES
from .errors import BadSignature, DecryptionError, MalformedMessage

_ZERO_IV = bytes(16)
_AES_BLOCK = 16


def random_bytes(n: int) -> bytes:
    """The single source of secret randomness: the operating system's CSPRNG."""
    return os.urandom(n)


def new_identity_key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.from_private_bytes(random_bytes(KEY_BYTES))


def identity_to_pem(key: Ed25519PrivateKey) -> bytes:
    """The key as unencrypted PKCS#8 PEM.

    An explicit, standard format rather than a Python object dump (pickle would run code
    on load): ``openssl pkey`` reads it, and loading it back parses only a key. The file
    is protected by its permissions, not by a passphrase (a site's process must start
    unattended).
    """
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def identity_from_pem(data: bytes) -> Ed25519PrivateKey:
    """Inverse of :func:`identity_to_pem`; raises ``ValueError`` for anything but an Ed25519 key."""
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as err:  # TypeError: the PEM is encrypted
        raise ValueError(f"not an unencrypted PEM private key ({err})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ValueError(f"a {type(key).__name__}, not an Ed25519 key")
    return key


def fingerprint(public_key: bytes) -> str:
    """SHA-256 of a raw public key, as 16 colon-separated groups of 4 hex digits.

    What two people compare, over the phone or on paper, to know they hold the same key
    (as with SSH host keys and TLS certificates).
    """
    digest = hashes.Hash(hashes.SHA256())
    digest.update(public_key)
    hex_digits = digest.finalize().hex()
    return ":".join(hex_digits[i : i + 4] for i in range(0, len(hex_digits), 4))


def new_agreement_key() -> X25519PrivateKey:
    return X25519PrivateKey.from_private_bytes(random_bytes(KEY_BYTES))


def public_bytes(key: Ed25519PrivateKey | X25519PrivateKey) -> bytes:
    return key.public_key().public_bytes_raw()


def sign(key: Ed25519PrivateKey, payload: bytes) -> bytes:
    return key.sign(payload)


def verify(public_key: bytes, signature: bytes, payload: bytes, *, what: str) -> None:
    """Raise :class:`BadSignature` unless ``signature`` is valid for ``payload``."""
    try:
        Ed25519PublicKey.from_public_bytes(public_key).verify(signature, payload)
    except InvalidSignature:
        raise BadSignature(f"invalid signature on {what}") from None


def agree(private_key: X25519PrivateKey, peer_public: bytes) -> bytes:
    """Raw X25519 shared secret; refuses degenerate (low-order) peer keys."""
    try:
        return private_key.exchange(X25519PublicKey.from_public_bytes(peer_public))
    except ValueError:
        raise MalformedMessage("degenerate X25519 public key") from None


def derive_key(
    shared_secret: bytes, session_id: bytes, label: bytes, *party_ids: int, length: int = KEY_BYTES
) -> bytes:
    """HKDF-SHA256 bound to the session (salt), the purpose and the parties (info)."""
    info = label + b"".join(struct.pack(">I", party) for party in party_ids)
    return HKDF(algorithm=hashes.SHA256(), length=length, salt=session_id, info=info).derive(shared_secret)


def share_keys(shared_secret: bytes, session_id: bytes, me: int, peer: int) -> tuple[bytes, bytes]:
    """AES-GCM keys for shares (me -> peer, peer -> me): one key per direction, one HKDF call."""
    low, high = min(me, peer), max(me, peer)
    okm = derive_key(shared_secret, session_id, LABEL_SHARE_KEY, low, high, length=2 * KEY_BYTES)
    low_to_high, high_to_low = okm[:KEY_BYTES], okm[KEY_BYTES:]
    return (low_to_high, high_to_low) if me == low else (high_to_low, low_to_high)


def mask_seed(shared_secret: bytes, session_id: bytes, u: int, v: int) -> bytes:
    """Pairwise mask seed s_uv; symmetric in u and v, so both ends derive the same one."""
    return derive_key(shared_secret, session_id, LABEL_MASK_SEED, min(u, v), max(u, v))


def seed_commitment(session_id: bytes, client: int, seed: bytes) -> bytes:
    """SHA-256(label | session | client | b_u): binding, and hiding because b_u is 32 random bytes."""
    digest = hashes.Hash(hashes.SHA256())
    for part in (LABEL_SEED_COMMITMENT, session_id, struct.pack(">I", client), seed):
        digest.update(part)
    return digest.finalize()


def encrypt(key: bytes, plaintext: bytes, associated_data: bytes) -> bytes:
    """AES-256-GCM; returns nonce || ciphertext || tag."""
    nonce = random_bytes(NONCE_BYTES)
    return nonce + AESGCM(key).encrypt(nonce, plaintext, associated_data)


def decrypt(key: bytes, blob: bytes, associated_data: bytes) -> bytes:
    """Inverse of :func:`encrypt`; raises :class:`DecryptionError` on any tampering."""
    try:
        return AESGCM(key).decrypt(blob[:NONCE_BYTES], blob[NONCE_BYTES:], associated_data)
    except InvalidTag:
        raise DecryptionError("share ciphertext failed authentication") from None


class MaskExpander:
    """Expands 32-byte seeds into masks over Z_(2^bits) of a fixed length, in place.

    The keystream is written by OpenSSL straight into one reusable buffer that numpy views
    as ``<u4``/``<u8`` words, and added to (or subtracted from) the accumulator with native
    wrap-around. Nothing is allocated per mask, which is what keeps masking close to the
    raw AES-CTR speed. ``bytes_generated`` counts keystream bytes for the benchmark's PRG
    floor.
    """

    def __init__(self, length: int, dtype: np.dtype) -> None:
        self.dtype = np.dtype(dtype)
        nbytes = length * self.dtype.itemsize
        self._zeros = bytes(nbytes)
        # ``update_into`` wants room for one extra block beyond the input.
        self._buffer = bytearray(nbytes + _AES_BLOCK - 1)
        self._words = np.frombuffer(self._buffer, dtype=self.dtype, count=length)
        self.bytes_generated = 0

    def add(self, accumulator: np.ndarray, seed: bytes) -> None:
        np.add(accumulator, self.expand(seed), out=accumulator)

    def subtract(self, accumulator: np.ndarray, seed: bytes) -> None:
        np.subtract(accumulator, self.expand(seed), out=accumulator)

    def expand(self, seed: bytes) -> np.ndarray:
        """The mask PRG(seed); the returned view is overwritten by the next call."""
        encryptor = Cipher(algorithms.AES(seed), modes.CTR(_ZERO_IV)).encryptor()
        encryptor.update_into(self._zeros, self._buffer)
        self.bytes_generated += len(self._zeros)
        return self._words


def public_words(seed: bytes, count: int) -> np.ndarray:
    """``count`` uint64 words of AES-256-CTR keystream under a public 32-byte ``seed``."""
    return MaskExpander(count, np.dtype("<u8")).expand(seed).copy()


def keystream_floor_seconds(num_keystreams: int, length: int, dtype: np.dtype) -> tuple[float, float]:
    """Wall and CPU seconds the PRG alone needs for ``num_keystreams`` masks of ``length`` words.

    The physical floor of masking: the same expansion code and buffer as the protocol,
    fresh random seeds, and no arithmetic. The benchmark calls it in the protocol's process.
    """
    expander = MaskExpander(length, dtype)
    seeds = [random_bytes(KEY_BYTES) for _ in range(num_keystreams)]
    wall, cpu = time.perf_counter(), time.thread_time()
    for seed in seeds:
        expander.expand(seed)
    return time.perf_counter() - wall, time.thread_time() - cpu
