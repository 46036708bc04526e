"""The server: collects one message per client per stage, then closes the stage.

    CollectingKeys --close--> CollectingShares --close--> CollectingInputs
        --close--> CollectingSignatures --close--> CollectingUnmasking --close--> Done

:meth:`Server.receive` validates a message and files it in the inbox of the current stage;
:meth:`Server.close_stage` (the "deadline" of the stage: whoever has not answered has
dropped) computes the next state and the messages that open the next stage. A refused
message or an aborted close leaves the state as it was.

Closing AdvertiseKeys derives the graph from the advertised keys, exactly as every
client does (:meth:`SessionConfig.topology`). Dropouts are handled at every close:
clients that did not answer are dropped, and the server keeps only clients that still
have at least t live holders (:func:`graph.prune`). Once masked inputs have arrived
nothing can be pruned any more; if fewer survivors than the floor remain, if they are not
connected in the graph, or if some secret could no longer be reconstructed, the server
aborts with :class:`ThresholdError` *before* asking any client to reveal anything, so an
aborted instance reveals nothing beyond masked vectors. Every reconstructed secret is
checked (b_v against its signed commitment, a mask key against its public key), and a
wrong share is traced to its holder.

Everything the server received, accepted or not, is kept as raw bytes in
:attr:`Server.view` (see :class:`ServerView`), so an audit can later replay it.
"""

from __future__ import annotations

import struct
from collections import defaultdict
from dataclasses import dataclass
from typing import AbstractSet, Callable, Container, Iterator, Mapping, TypeVar

import numpy as np
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey

from . import crypto, shamir
from .config import SessionConfig, Topology
from .constants import SERVER, Stage
from .errors import (
    MalformedMessage,
    Misaddressed,
    ReconstructionError,
    ReplayedMessage,
    ThresholdError,
    WrongSession,
    WrongStage,
)
from .graph import Graph, prune
from .messages import (
    AdvertiseKeys,
    EncryptedShares,
    KeyDirectory,
    KeyEntry,
    ListSignature,
    MaskedInput,
    Message,
    SealedShares,
    ShareBundle,
    SignatureEntry,
    SurvivorList,
    UnmaskRequest,
    UnmaskResponse,
    advertise_payload,
    decode,
    survivors_payload,
)


@dataclass(frozen=True)
class CollectingKeys:
    stage = Stage.ADVERTISE


@dataclass(frozen=True)
class CollectingShares:
    stage = Stage.SHARE
    topology: Topology  # derived from every advertised key
    keys: Mapping[int, KeyEntry]  # every client that advertised keys
    alive: frozenset[int]  # U1: those with enough live holders to go on


@dataclass(frozen=True)
class CollectingInputs:
    stage = Stage.MASKED_INPUT
    topology: Topology
    keys: Mapping[int, KeyEntry]
    shared: frozenset[int]  # U2: clients whose shares were forwarded


@dataclass(frozen=True, eq=False)  # holds arrays
class CollectingSignatures:
    stage = Stage.CONSISTENCY
    topology: Topology
    keys: Mapping[int, KeyEntry]
    shared: frozenset[int]
    survivors: tuple[int, ...]  # U3: clients whose masked inputs are in ``masked_sum``
    masked_sum: np.ndarray
    signed_payload: bytes


@dataclass(frozen=True, eq=False)  # holds arrays
class CollectingUnmasking:
    stage = Stage.UNMASK
    topology: Topology
    keys: Mapping[int, KeyEntry]
    shared: frozenset[int]
    survivors: tuple[int, ...]
    masked_sum: np.ndarray
    requests: Mapping[int, UnmaskRequest]


@dataclass(frozen=True, eq=False)  # holds arrays
class AggregationOutput:
    integer_sum: np.ndarray  # exact sum of the survivors' encoded inputs in Z_(2^bits)
    included: tuple[int, ...]  # U3, sorted
    graph: Graph  # the instance's graph, derived from the advertised keys


@dataclass(frozen=True)
class Done:
    stage = None
    topology: Topology
    output: AggregationOutput


ServerState = CollectingKeys | CollectingShares | CollectingInputs | CollectingSignatures | CollectingUnmasking | Done

M = TypeVar("M", bound=Message)


class Server:
    """The aggregation server of one instance."""

    def __init__(self, config: SessionConfig, context: bytes = b"") -> None:
        """``context``: what the clients bind their survivor-list signatures to (:class:`Client`)."""
        self.config = config
        self.context = context
        self.state: ServerState = CollectingKeys()
        self.inbox: dict[int, Message] = {}
        self.view: list[bytes] = []
        self.keystream_bytes = 0  # PRG output used to remove masks, for the benchmark's floor

    @property
    def stage(self) -> Stage | None:
        """The stage whose messages are being collected; ``None`` once done."""
        return self.state.stage

    @property
    def topology(self) -> Topology | None:
        """The graph and key digest, once AdvertiseKeys is closed."""
        return None if isinstance(self.state, CollectingKeys) else self.state.topology

    def receive(self, raw: bytes, sender: int) -> None:
        """File one message that arrived on ``sender``'s authenticated channel."""
        self.view.append(raw)
        message = decode(raw)
        if message.session_id != self.config.session_id:
            raise WrongSession("message belongs to another instance")
        if message.recipient != SERVER or message.sender != sender:
            raise Misaddressed(f"message claims {message.sender} -> {message.recipient} on client {sender}'s channel")
        if self.stage is None or message.STAGE != self.stage:
            raise WrongStage(f"{type(message).__name__} arrived while collecting stage {self.stage}")
        if sender not in self._expected_senders():
            raise Misaddressed(f"client {sender} is not a participant of stage {self.stage.label}")
        if sender in self.inbox:
            raise ReplayedMessage(f"client {sender} already sent its {self.stage.label} message")
        self._validate(message)
        self.inbox[sender] = message

    def close_stage(self) -> dict[int, bytes]:
        """End the current stage; return the encoded messages that open the next one, by recipient."""
        state: ServerState
        outgoing: Mapping[int, Message]
        match self.state:
            case CollectingKeys():
                state, outgoing = self._close_keys(_inbox_of(self.inbox, AdvertiseKeys))
            case CollectingShares():
                state, outgoing = self._close_shares(self.state, _inbox_of(self.inbox, EncryptedShares))
            case CollectingInputs():
                state, outgoing = self._close_inputs(self.state, _inbox_of(self.inbox, MaskedInput))
            case CollectingSignatures():
                state, outgoing = self._close_signatures(self.state, _inbox_of(self.inbox, ListSignature))
            case CollectingUnmasking():
                state, outgoing = self._close_unmasking(self.state, _inbox_of(self.inbox, UnmaskResponse))
            case Done():
                raise WrongStage("the instance is over")
        self.state, self.inbox = state, {}
        return {recipient: message.encode() for recipient, message in outgoing.items()}

    def output(self) -> AggregationOutput:
        if not isinstance(self.state, Done):
            raise WrongStage("the instance has not finished")
        return self.state.output

    # -- validation of incoming messages ------------------------------------------------

    def _expected_senders(self) -> Container[int]:
        match self.state:
            case CollectingKeys():
                return range(self.config.num_clients)
            case CollectingShares(alive=alive):
                return alive
            case CollectingInputs(shared=shared):
                return shared
            case CollectingSignatures(survivors=survivors):
                return survivors
            case CollectingUnmasking(requests=requests):
                return requests.keys()
            case Done():
                return ()

    def _validate(self, message: Message) -> None:
        """The checks specific to the message's type; a type the server never receives is refused."""
        match self.state, message:
            case CollectingKeys(), AdvertiseKeys():
                self._check_keys(message)
            case CollectingShares(), EncryptedShares():
                self._check_shares(self.state, message)
            case CollectingInputs(), MaskedInput():
                self._check_masked_input(message)
            case CollectingSignatures(), ListSignature():
                self._check_signature(self.state, message)
            case CollectingUnmasking(), UnmaskResponse():
                self._check_response(self.state, message)
            case _:
                raise WrongStage(f"{type(message).__name__} is not a message the server collects in this stage")

    def _check_keys(self, message: AdvertiseKeys) -> None:
        session, sender = self.config.session_id, message.sender
        payload = advertise_payload(
            session, sender, message.cipher_key, message.mask_key, message.seed_commitment, self.context
        )
        crypto.verify(self.config.roster[sender], message.signature, payload, what="advertised keys")

    def _check_shares(self, state: CollectingShares, message: EncryptedShares) -> None:
        advertised = state.topology.graph.neighbours(message.sender) & state.keys.keys()
        if [item.peer for item in message.shares] != sorted(advertised):
            raise MalformedMessage("shares must go to exactly the sender's neighbours that advertised keys")

    def _check_masked_input(self, message: MaskedInput) -> None:
        vector, encoding = message.vector, self.config.encoding
        if vector.dtype != encoding.dtype or vector.shape[0] != self.config.length:
            raise MalformedMessage(
                f"masked vector is {vector.shape[0]} x {vector.dtype}, expected {self.config.length} x {encoding.dtype}"
            )

    def _check_signature(self, state: CollectingSignatures, message: ListSignature) -> None:
        roster_key = self.config.roster[message.sender]
        crypto.verify(roster_key, message.signature, state.signed_payload, what="survivor list")

    def _check_response(self, state: CollectingUnmasking, message: UnmaskResponse) -> None:
        request = state.requests[message.sender]
        if (
            tuple(s.peer for s in message.self_mask_shares) != request.self_mask_peers
            or tuple(s.peer for s in message.mask_key_shares) != request.mask_key_peers
        ):
            raise MalformedMessage("unmask response does not answer the request")

    # -- closing stages -----------------------------------------------------------------

    def _close_keys(self, inbox: Mapping[int, AdvertiseKeys]) -> tuple[CollectingShares, dict[int, KeyDirectory]]:
        """AdvertiseKeys -> ShareKeys: derive the graph; send every advertised key to each client that can go on."""
        entries = tuple(inbox[u].entry() for u in sorted(inbox))
        topology = self.config.topology(entries)
        alive = self._prune_or_abort(topology.graph, inbox.keys(), "advertised keys")
        outgoing = {u: KeyDirectory(self.config.session_id, SERVER, u, entries=entries) for u in sorted(alive)}
        return CollectingShares(topology, {entry.client: entry for entry in entries}, alive), outgoing

    def _close_shares(
        self, state: CollectingShares, inbox: Mapping[int, EncryptedShares]
    ) -> tuple[CollectingInputs, dict[int, ShareBundle]]:
        """ShareKeys -> MaskedInput: forward to each client the shares addressed to it."""
        shared = self._prune_or_abort(state.topology.graph, inbox.keys(), "shared keys")
        bundles: dict[int, list[SealedShares]] = {v: [] for v in shared}
        for sender in sorted(shared):
            for item in inbox[sender].shares:
                if item.peer in shared:
                    bundles[item.peer].append(SealedShares(sender, item.ciphertext))
        session = self.config.session_id
        outgoing = {v: ShareBundle(session, SERVER, v, shares=tuple(items)) for v, items in bundles.items()}
        return CollectingInputs(state.topology, state.keys, shared), outgoing

    def _close_inputs(
        self, state: CollectingInputs, inbox: Mapping[int, MaskedInput]
    ) -> tuple[CollectingSignatures, dict[int, SurvivorList]]:
        """MaskedInput -> ConsistencyCheck: sum the masked vectors, ask survivors to sign the list."""
        survivors = tuple(sorted(inbox))
        self.config.require_unmaskable(state.topology.graph, set(survivors), "sent masked inputs")
        self._require_recoverable(state.topology.graph, state.shared, set(survivors), "sent masked inputs")
        masked_sum = np.zeros(self.config.length, dtype=self.config.encoding.dtype)
        for u in survivors:
            masked_sum += inbox[u].vector
        session = self.config.session_id
        payload = survivors_payload(session, state.topology.key_digest, survivors, self.context)
        outgoing = {u: SurvivorList(session, SERVER, u, survivors=survivors) for u in survivors}
        return (
            CollectingSignatures(state.topology, state.keys, state.shared, survivors, masked_sum, payload),
            outgoing,
        )

    def _close_signatures(
        self, state: CollectingSignatures, inbox: Mapping[int, ListSignature]
    ) -> tuple[CollectingUnmasking, dict[int, UnmaskRequest]]:
        """ConsistencyCheck -> Unmask: send t signatures and the share request to each signer."""
        t, signed, survivors = self.config.threshold, set(inbox), set(state.survivors)
        graph = state.topology.graph
        # A signer can be convinced only by t signatures from its own neighbourhood.
        askable = {u for u in signed if len(graph.holders(u) & signed) >= t}
        self._require_recoverable(graph, state.shared, askable, "signed the survivor list")
        requests: dict[int, UnmaskRequest] = {}
        for u in sorted(askable):
            holders = graph.holders(u)
            signers = sorted(holders & signed)[:t]
            requests[u] = UnmaskRequest(
                self.config.session_id,
                SERVER,
                u,
                signatures=tuple(SignatureEntry(s, inbox[s].signature) for s in signers),
                self_mask_peers=tuple(sorted(holders & survivors)),
                mask_key_peers=tuple(sorted((holders & state.shared) - survivors)),
            )
        unmasking = CollectingUnmasking(
            state.topology, state.keys, state.shared, state.survivors, state.masked_sum, requests
        )
        return unmasking, requests

    def _close_unmasking(
        self, state: CollectingUnmasking, inbox: Mapping[int, UnmaskResponse]
    ) -> tuple[Done, dict[int, Message]]:
        """Unmask -> done: reconstruct b_v of survivors and mask keys of the dropped; remove masks."""
        self_mask_shares: defaultdict[int, list[shamir.Share]] = defaultdict(list)
        mask_key_shares: defaultdict[int, list[shamir.Share]] = defaultdict(list)
        for holder in sorted(inbox):
            for item in inbox[holder].self_mask_shares:
                self_mask_shares[item.peer].append((holder + 1, item.share))
            for item in inbox[holder].mask_key_shares:
                mask_key_shares[item.peer].append((holder + 1, item.share))
        survivors = set(state.survivors)
        dropped = sorted(state.shared - survivors)
        session, keys = self.config.session_id, state.keys
        seeds = {
            v: self._reconstruct(
                self_mask_shares[v], f"self-mask seed of client {v}", _opens(session, v, keys[v].seed_commitment)
            )
            for v in survivors
        }
        mask_keys = {
            v: self._reconstruct(mask_key_shares[v], f"mask key of client {v}", _is_private_key_of(keys[v].mask_key))
            for v in dropped
        }

        total = state.masked_sum.copy()
        expander = crypto.MaskExpander(self.config.length, self.config.encoding.dtype)
        for v in state.survivors:
            expander.subtract(total, seeds[v])
        for v in dropped:
            private = X25519PrivateKey.from_private_bytes(mask_keys[v])
            for u in sorted(state.topology.graph.neighbours(v) & survivors):
                shared_secret = crypto.agree(private, state.keys[u].mask_key)
                seed = crypto.mask_seed(shared_secret, self.config.session_id, u, v)
                # u added PRG(s_uv) if u < v and subtracted it otherwise; undo that.
                (expander.subtract if u < v else expander.add)(total, seed)
        self.keystream_bytes += expander.bytes_generated
        return Done(state.topology, AggregationOutput(total, state.survivors, state.topology.graph)), {}

    # -- helpers ------------------------------------------------------------------------

    def _prune_or_abort(self, graph: Graph, answered: AbstractSet[int], what: str) -> frozenset[int]:
        alive = prune(graph, answered, self.config.threshold)
        self.config.require_floor(len(alive), f"{what} and have {self.config.threshold} live holders")
        return alive

    def _require_recoverable(self, graph: Graph, shared: frozenset[int], holders_left: set[int], what: str) -> None:
        """Abort unless every secret still needed has >= t holders among ``holders_left``."""
        t = self.config.threshold
        short = [v for v in sorted(shared) if len(graph.holders(v) & holders_left) < t]
        if short:
            raise ThresholdError(
                f"only {len(holders_left)} clients {what}; clients {short[:10]} have fewer than {t} "
                f"holders left, so the sum cannot be unmasked: aborting before anything is revealed"
            )

    def _reconstruct(self, shares: list[shamir.Share], what: str, valid: Callable[[bytes], bool]) -> bytes:
        """The secret from t shares, checked by ``valid`` (its commitment, or its public key).

        If the check fails, the other shares that arrived tell which holders sent a wrong
        share; the error names them (a holder is client x - 1 for the share at x).
        """
        t = self.config.threshold
        if len(shares) < t:
            raise ThresholdError(f"{len(shares)} shares of the {what} arrived, threshold is {t}")
        secret = shamir.recover(shares[:t])
        if secret is not None and valid(secret):
            return secret
        bad = shamir.corrupted_points(shares, t, valid)
        if bad is None:
            holders = [x - 1 for x, _ in shares]
            blame = f"the {len(shares)} shares from holders {holders} cannot tell which of them are wrong"
        else:
            plural = "s" if len(bad) > 1 else ""
            blame = f"corrupted share{plural} from holder{plural} {', '.join(str(x - 1) for x in bad)}"
        raise ReconstructionError(f"reconstructed {what} fails its check: {blame}")


def _inbox_of(inbox: Mapping[int, Message], kind: type[M]) -> dict[int, M]:
    """The inbox as the messages of ``kind`` it holds: :meth:`Server.receive` admits no other in this stage."""
    return {sender: message for sender, message in inbox.items() if isinstance(message, kind)}


def _opens(session_id: bytes, client: int, commitment: bytes) -> Callable[[bytes], bool]:
    """Whether a reconstructed self-mask seed is the one ``client`` committed to."""
    return lambda seed: crypto.seed_commitment(session_id, client, seed) == commitment


def _is_private_key_of(public_key: bytes) -> Callable[[bytes], bool]:
    """Whether a reconstructed X25519 private key belongs to the advertised ``public_key``."""
    return lambda key: crypto.public_bytes(X25519PrivateKey.from_private_bytes(key)) == public_key


class ServerView:
    """Every message the server received in one instance, as raw bytes, in arrival order.

    Serializes to one self-describing byte string, so a run can write it to disk and an
    audit can later decode every message with :func:`messages.decode`.
    Format: b"FSSV" | version u8 | count u32 | count x (length u64 | message bytes).
    """

    _MAGIC = b"FSSV"
    _VERSION = 1
    _HEAD = struct.Struct(">4sBI")
    _LENGTH = struct.Struct(">Q")

    def __init__(self, messages: tuple[bytes, ...]) -> None:
        self.messages = messages

    def __len__(self) -> int:
        return len(self.messages)

    def __iter__(self) -> Iterator[bytes]:
        return iter(self.messages)

    def decoded(self) -> Iterator[Message]:
        """The typed messages (raises on a message that was refused as malformed)."""
        return map(decode, self.messages)

    def to_bytes(self) -> bytes:
        parts = [self._HEAD.pack(self._MAGIC, self._VERSION, len(self.messages))]
        for raw in self.messages:
            parts += [self._LENGTH.pack(len(raw)), raw]
        return b"".join(parts)

    @classmethod
    def from_bytes(cls, data: bytes) -> "ServerView":
        if len(data) < cls._HEAD.size:
            raise MalformedMessage("server view is truncated")
        magic, version, count = cls._HEAD.unpack_from(data)
        if magic != cls._MAGIC or version != cls._VERSION:
            raise MalformedMessage("not a version-1 server view")
        offset, messages = cls._HEAD.size, []
        for _ in range(count):
            if offset + cls._LENGTH.size > len(data):
                raise MalformedMessage("server view is truncated")
            (length,) = cls._LENGTH.unpack_from(data, offset)
            offset += cls._LENGTH.size
            if offset + length > len(data):
                raise MalformedMessage("server view is truncated")
            messages.append(data[offset : offset + length])
            offset += length
        if offset != len(data):
            raise MalformedMessage("trailing bytes after the server view")
        return cls(tuple(messages))
