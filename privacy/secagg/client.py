"""The client: an explicit state machine with one method per protocol stage.

A client holds one input vector and walks through

    Fresh --advertise_keys()--> Advertised --KeyDirectory--> SharesSent
          --ShareBundle--> InputSent --SurvivorList--> ListSigned --UnmaskRequest--> Finished

Each transition is a method that reads the current state (a frozen dataclass) and the
incoming message, checks everything, and returns the next state and the reply. Only
:meth:`Client.handle` assigns the new state, after the method returned; so a message that
is refused, for whatever reason, leaves the client exactly as it was.

The client trusts nobody but the roster: it derives the graph itself from the advertised
keys and checks it, every key it uses must carry a valid identity signature bound to the
session, share ciphertexts are authenticated, it unmasks only for a survivor list (and a
key set) at least t neighbours signed, and it never reveals both shares of a peer.
Secrets are erased from the state as soon as they are no longer needed: b_u and the mask
seeds after MaskedInput; after that the client keeps only the shares it holds.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from typing import AbstractSet, Callable, Mapping, NamedTuple

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey

from . import crypto, shamir
from .config import SessionConfig, Topology
from .constants import KEY_BYTES, SERVER
from .errors import (
    BothSharesRequested,
    InconsistentRequest,
    Misaddressed,
    ReplayedMessage,
    ThresholdError,
    WrongSession,
    WrongStage,
)
from .messages import (
    SHARE_PLAINTEXT_BYTES,
    AdvertiseKeys,
    EncryptedShares,
    KeyDirectory,
    KeyEntry,
    ListSignature,
    MaskedInput,
    Message,
    RevealedShare,
    SealedShares,
    ShareBundle,
    SurvivorList,
    UnmaskRequest,
    UnmaskResponse,
    advertise_payload,
    decode,
    share_associated_data,
    survivors_payload,
)

SharePair = tuple[int, int]  # (share of the self-mask seed b_v, share of the mask private key)


@dataclass(frozen=True)
class Fresh:
    """Before AdvertiseKeys."""


@dataclass(frozen=True)
class Advertised:
    """Keys advertised; waiting for the directory of everyone's keys."""

    cipher_key: X25519PrivateKey
    mask_key: X25519PrivateKey
    self_mask_seed: bytes  # b_u, committed to in ``entry``
    entry: KeyEntry  # what this client advertised


@dataclass(frozen=True)
class SharesSent:
    """Shares sent; waiting for the shares the neighbours sent to this client."""

    topology: Topology
    receive_keys: Mapping[int, bytes]  # peer -> AES-GCM key for shares from that peer
    mask_seeds: Mapping[int, bytes]  # peer -> s_uv
    self_mask_seed: bytes  # b_u
    own_shares: SharePair  # this client's own share of b_u and of its mask key


@dataclass(frozen=True)
class InputSent:
    """Masked input sent; only the shares held for U2 (including itself) are kept."""

    topology: Topology
    held: Mapping[int, SharePair]


@dataclass(frozen=True)
class ListSigned:
    """Survivor list signed; waiting for the unmask request."""

    topology: Topology
    held: Mapping[int, SharePair]
    survivors: frozenset[int]
    signed_payload: bytes


@dataclass(frozen=True)
class Finished:
    """Shares revealed; the instance is over for this client."""


ClientState = Fresh | Advertised | SharesSent | InputSent | ListSigned | Finished


@dataclass(frozen=True)
class MaskingReport:
    """What the MaskedInput stage did, for results and benchmarks (not protocol state)."""

    clip_events: int  # coordinates clipped to [-clip, clip]
    keystreams: int  # masks expanded (pairwise ones plus the self mask)
    keystream_bytes: int
    mask_seconds: float  # wall time to expand and add all masks
    mask_cpu_seconds: float  # the same in CPU time, which other load on the machine does not inflate


class _Step(NamedTuple):
    state: ClientState
    reply: Message
    report: MaskingReport | None = None


class Client:
    """One client of one instance; drive it with :meth:`advertise_keys`, then :meth:`handle`."""

    def __init__(
        self,
        config: SessionConfig,
        index: int,
        identity: Ed25519PrivateKey,
        data: np.ndarray,
        rounding: np.random.Generator,
        unmask_guard: Callable[[AbstractSet[int]], None] | None = None,
        context: bytes = b"",
    ) -> None:
        """``identity`` must match ``config.roster[index]``; ``rounding`` drives stochastic rounding.

        ``unmask_guard`` is called with the survivor list just before the client answers
        Unmask, and may refuse by raising (see :class:`participation.UnmaskGuard`).
        ``context`` is bound into the survivor-list signatures (:func:`survivors_payload`):
        the client unmasks only if enough peers signed with the same context as its own.
        """
        self.context = context
        self.config = config
        self.index = index
        self._identity = identity
        self._data = data
        self._rounding = rounding
        self._unmask_guard = unmask_guard
        self.state: ClientState = Fresh()
        self.report: MaskingReport | None = None
        self._accepted: frozenset[bytes] = frozenset()

    @property
    def accepted(self) -> frozenset[bytes]:
        """SHA-256 digests of the server messages this client accepted: its replay guard."""
        return self._accepted

    def resume(self, state: ClientState, accepted: frozenset[bytes]) -> None:
        """Continue an instance from a saved state and replay guard (:mod:`privacy.secagg.snapshot`).

        A deployed client runs in a fresh process for every stage; this puts back what
        the previous stage's process left, so the next message meets the same checks.
        """
        self.state, self._accepted = state, accepted

    # -- entry points -------------------------------------------------------------------

    def advertise_keys(self) -> bytes:
        """Stage AdvertiseKeys: two fresh X25519 key pairs and a commitment to a fresh b_u, signed."""
        if not isinstance(self.state, Fresh):
            raise WrongStage("keys are advertised once per instance")
        session, me = self.config.session_id, self.index
        cipher_key, mask_key = crypto.new_agreement_key(), crypto.new_agreement_key()
        self_mask_seed = crypto.random_bytes(KEY_BYTES)
        public = (crypto.public_bytes(cipher_key), crypto.public_bytes(mask_key))
        commitment = crypto.seed_commitment(session, me, self_mask_seed)
        signature = crypto.sign(self._identity, advertise_payload(session, me, *public, commitment, self.context))
        message = AdvertiseKeys(session, me, SERVER, *public, seed_commitment=commitment, signature=signature)
        self.state = Advertised(cipher_key, mask_key, self_mask_seed, message.entry())
        return message.encode()

    def handle(self, raw: bytes) -> bytes:
        """Process one message from the server and return the reply; refusals raise, changing nothing."""
        digest = hashlib.sha256(raw).digest()
        if digest in self._accepted:
            raise ReplayedMessage("this message was already processed")
        message = decode(raw)
        if message.session_id != self.config.session_id:
            raise WrongSession("message belongs to another instance")
        if message.sender != SERVER or message.recipient != self.index:
            raise Misaddressed(f"message from {message.sender} to {message.recipient}; this is client {self.index}")
        step = self._step(message)
        self.state = step.state
        self._accepted |= {digest}
        if step.report is not None:
            self.report = step.report
        return step.reply.encode()

    # -- stages -------------------------------------------------------------------------

    def _step(self, message: Message) -> _Step:
        """The transition for the current state and the message, which must be the one it expects."""
        match self.state, message:
            case Advertised(), KeyDirectory():
                return self._share_keys(self.state, message)
            case SharesSent(), ShareBundle():
                return self._masked_input(self.state, message)
            case InputSent(), SurvivorList():
                return self._consistency_check(self.state, message)
            case ListSigned(), UnmaskRequest():
                return self._unmask(self.state, message)
            case _:
                raise WrongStage(f"{type(message).__name__} is not expected in state {type(self.state).__name__}")

    def _share_keys(self, state: Advertised, message: KeyDirectory) -> _Step:
        """Stage ShareKeys: derive the graph, verify its holders' keys, share b_u and the mask key."""
        config, me = self.config, self.index
        entries = {entry.client: entry for entry in message.entries}
        if message.entries and message.entries[-1].client >= config.num_clients:
            raise InconsistentRequest("key directory lists clients outside the roster")
        if entries.get(me) != state.entry:
            raise InconsistentRequest("key directory does not carry this client's own keys")
        config.require_floor(len(entries), "advertised keys")
        topology = config.topology(message.entries)
        holders = sorted(topology.graph.holders(me) & entries.keys())
        if len(holders) < config.threshold:
            raise ThresholdError(
                f"{len(holders)} of this client's holders advertised keys, threshold {config.threshold}"
            )
        for peer in holders:
            entry = entries[peer]
            payload = advertise_payload(
                config.session_id, peer, entry.cipher_key, entry.mask_key, entry.seed_commitment, self.context
            )
            crypto.verify(config.roster[peer], entry.signature, payload, what=f"keys of client {peer}")

        secrets_ = [state.self_mask_seed, state.mask_key.private_bytes_raw()]
        seed_shares, key_shares = shamir.split(
            [shamir.secret_to_element(s) for s in secrets_], [h + 1 for h in holders], config.threshold
        )
        pairs = {peer: (seed_shares[i], key_shares[i]) for i, peer in enumerate(holders)}
        sealed, receive_keys, mask_seeds = [], {}, {}
        for peer in holders:
            if peer == me:
                continue
            pair = pairs[peer]
            shared = crypto.agree(state.cipher_key, entries[peer].cipher_key)
            plaintext = shamir.element_to_bytes(pair[0]) + shamir.element_to_bytes(pair[1])
            send_key, receive_keys[peer] = crypto.share_keys(shared, config.session_id, me, peer)
            ad = share_associated_data(config.session_id, me, peer)
            sealed.append(SealedShares(peer, crypto.encrypt(send_key, plaintext, ad)))
            mask_shared = crypto.agree(state.mask_key, entries[peer].mask_key)
            mask_seeds[peer] = crypto.mask_seed(mask_shared, config.session_id, me, peer)
        reply = EncryptedShares(config.session_id, me, SERVER, shares=tuple(sealed))
        return _Step(SharesSent(topology, receive_keys, mask_seeds, state.self_mask_seed, pairs[me]), reply)

    def _masked_input(self, state: SharesSent, message: ShareBundle) -> _Step:
        """Stage MaskedInput: y_u = x_u + PRG(b_u) + sum_{v>u} PRG(s_uv) - sum_{v<u} PRG(s_uv)."""
        config, me = self.config, self.index
        held: dict[int, SharePair] = {me: state.own_shares}
        for item in message.shares:
            if item.peer not in state.receive_keys:
                raise InconsistentRequest(f"shares from client {item.peer}, which is not a live neighbour")
            ad = share_associated_data(config.session_id, item.peer, me)
            plaintext = crypto.decrypt(state.receive_keys[item.peer], item.ciphertext, ad)
            half = SHARE_PLAINTEXT_BYTES // 2  # the ciphertext size fixes the plaintext size
            held[item.peer] = (
                shamir.element_from_bytes(plaintext[:half]),
                shamir.element_from_bytes(plaintext[half:]),
            )
        if len(held) < config.threshold:
            raise ThresholdError(f"{len(held)} neighbours shared keys, threshold is {config.threshold}")

        vector, clip_events = config.encoding.encode(self._data, self._rounding)
        wall, cpu = time.perf_counter(), time.thread_time()
        expander = crypto.MaskExpander(config.length, config.encoding.dtype)
        for peer in sorted(held.keys() - {me}):
            (expander.add if me < peer else expander.subtract)(vector, state.mask_seeds[peer])
        expander.add(vector, state.self_mask_seed)
        report = MaskingReport(
            clip_events=clip_events,
            keystreams=len(held),
            keystream_bytes=expander.bytes_generated,
            mask_seconds=time.perf_counter() - wall,
            mask_cpu_seconds=time.thread_time() - cpu,
        )
        reply = MaskedInput(config.session_id, me, SERVER, vector=vector)
        return _Step(InputSent(state.topology, held), reply, report)

    def _consistency_check(self, state: InputSent, message: SurvivorList) -> _Step:
        """Stage ConsistencyCheck: sign the survivor list, after checking it is plausible."""
        config, me = self.config, self.index
        survivors = frozenset(message.survivors)
        if message.survivors and message.survivors[-1] >= config.num_clients:
            raise InconsistentRequest("survivor list names clients outside the roster")
        if me not in survivors:
            raise InconsistentRequest("survivor list omits this client, which sent its masked input")
        local = survivors & state.topology.graph.holders(me)
        if not local <= state.held.keys():
            raise InconsistentRequest("survivor list names neighbours that never shared keys")
        config.require_unmaskable(state.topology.graph, survivors, "are on the survivor list")
        if len(local) < config.threshold:
            raise ThresholdError(f"{len(local)} neighbours survived, threshold is {config.threshold}")
        payload = survivors_payload(config.session_id, state.topology.key_digest, message.survivors, self.context)
        reply = ListSignature(config.session_id, me, SERVER, signature=crypto.sign(self._identity, payload))
        return _Step(ListSigned(state.topology, state.held, survivors, payload), reply)

    def _unmask(self, state: ListSigned, message: UnmaskRequest) -> _Step:
        """Stage Unmask: reveal b-shares of survivors and key shares of dropped peers, never both."""
        config = self.config
        self_mask_peers, mask_key_peers = set(message.self_mask_peers), set(message.mask_key_peers)
        if both := self_mask_peers & mask_key_peers:
            raise BothSharesRequested(f"both shares requested for clients {sorted(both)}")
        if not (self_mask_peers | mask_key_peers) <= state.held.keys():
            raise InconsistentRequest("request names clients whose shares this client does not hold")
        if not self_mask_peers <= state.survivors:
            raise InconsistentRequest("self-mask share requested for a client not on the signed list")
        if mask_key_peers & state.survivors:
            raise InconsistentRequest("mask-key share requested for a client on the signed survivor list")
        signers = {entry.signer for entry in message.signatures}
        if not signers <= (state.survivors & state.topology.graph.holders(self.index)):
            raise InconsistentRequest("survivor-list signature from a client that is not a surviving neighbour")
        for entry in message.signatures:
            what = f"survivor list (signer {entry.signer})"
            crypto.verify(config.roster[entry.signer], entry.signature, state.signed_payload, what=what)
        if len(signers) < config.threshold:
            raise ThresholdError(f"{len(signers)} valid signatures on the survivor list, threshold {config.threshold}")
        if self._unmask_guard is not None:
            self._unmask_guard(state.survivors)
        reply = UnmaskResponse(
            config.session_id,
            self.index,
            SERVER,
            self_mask_shares=tuple(RevealedShare(v, state.held[v][0]) for v in message.self_mask_peers),
            mask_key_shares=tuple(RevealedShare(v, state.held[v][1]) for v in message.mask_key_peers),
        )
        return _Step(Finished(), reply)
