"""In-process simulation: set up one instance, carry its bytes like a network, report.

:func:`simulate` is the public entry point (tests, benchmarks and
:class:`privacy.secagg.SecureAggregator` use it). The pieces are public too, for tests
that play a lying server: :func:`setup` builds the parties, and :class:`Router` moves
messages one round at a time (:meth:`Router.client_round`, :meth:`Router.server_round`),
so a test can alter, drop or replay any message between two rounds.

Randomness. Secrets (keys, seeds, Shamir coefficients, nonces) always come from the OS
CSPRNG, whatever ``seed`` is. The sparse graph is no party's choice: it is derived from the
advertised keys (:meth:`SessionConfig.topology`). ``seed`` only fixes the stochastic
rounding of each client's input (:func:`rounding_generator`), which hides nothing (the
masks do), so that experiments are reproducible and a test can recompute the exact
encodings. With ``seed=None`` (what production code passes) it is seeded from the OS.
"""

from __future__ import annotations

import numbers
import time
from dataclasses import dataclass
from typing import Any, Generic, Hashable, Iterable, Mapping, Sequence, TypeVar

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from . import crypto
from .client import Client, MaskingReport
from .config import SessionConfig
from .constants import SESSION_ID_BYTES, STAGE_LABELS, Stage
from .encoding import FixedPoint, check_vector
from .errors import ConfigurationError, InputError, SecAggError
from .graph import Graph
from .params import SecAggParams
from .participation import UnmaskGuard
from .server import Server, ServerView

DropSchedule = Mapping[str, Iterable[int]]


def rounding_generator(seed: int | None, client: int) -> np.random.Generator:
    """The generator client ``client`` uses for stochastic rounding.

    With the same ``seed``, ``FixedPoint.encode(x, rounding_generator(seed, i))`` reproduces
    exactly what client i encoded, which is how tests check the integer sum.
    """
    return np.random.default_rng(None if seed is None else [seed, 1, client])


@dataclass(frozen=True)
class Traffic:
    """Bytes on the wire, per client and for the server (sent counts whether or not delivered)."""

    client_sent: tuple[int, ...]
    client_received: tuple[int, ...]
    server_sent: int
    server_received: int


@dataclass(frozen=True)
class Timings:
    """Seconds spent by each party in each stage (stage labels as in ``drop``).

    A client's time in a stage is its time producing that stage's message; the server's
    time is receiving that stage's messages plus closing the stage. ``client``/``server``
    are wall-clock seconds; ``client_cpu``/``server_cpu`` the CPU seconds of the same
    work, which other load on a shared machine does not inflate. ``total`` is the wall
    time of the whole simulation, set-up included, with all parties run one after another.
    """

    client: Mapping[str, tuple[float, ...]]
    server: Mapping[str, float]
    client_cpu: Mapping[str, tuple[float, ...]]
    server_cpu: Mapping[str, float]
    setup: float
    total: float

    def client_total(self, *, cpu: bool = False) -> tuple[float, ...]:
        """Each client's seconds over all stages."""
        return tuple(map(sum, zip(*(self.client_cpu if cpu else self.client).values())))


K = TypeVar("K", bound=Hashable)


class _Stopwatch(Generic[K]):
    """Accumulates wall and CPU seconds under a key."""

    def __init__(self, keys: Iterable[K]) -> None:
        self.wall = dict.fromkeys(keys, 0.0)
        self.cpu = dict.fromkeys(self.wall, 0.0)

    def start(self) -> tuple[float, float]:
        return time.perf_counter(), time.thread_time()

    def stop(self, key: K, started: tuple[float, float]) -> None:
        self.wall[key] += time.perf_counter() - started[0]
        self.cpu[key] += time.thread_time() - started[1]


@dataclass(frozen=True)
class SimulationResult:
    sum: np.ndarray  # float64: decoded sum of the included clients' (clipped) inputs
    integer_sum: np.ndarray  # the exact ring sum, uint32 or uint64
    included: tuple[int, ...]  # sorted indices of the clients whose inputs are in the sum
    clip_events: tuple[int, ...]  # per client: coordinates clipped (0 if it never encoded)
    traffic: Traffic
    timings: Timings
    server_view: ServerView
    session_id: bytes
    roster: tuple[bytes, ...]  # Ed25519 public keys: with session_id, enough to re-verify the view
    encoding: FixedPoint
    threshold: int  # absolute: shares per secret (of the federation, or per neighbourhood if sparse)
    min_survivors: int  # the floor: no sum may cover fewer inputs
    graph: Graph  # derived from the advertised keys
    responded: Mapping[str, tuple[int, ...]]  # stage -> clients whose message the server accepted
    masking: tuple[MaskingReport | None, ...]  # per client; None if it never masked
    server_keystream_bytes: int

    @property
    def quantization_bound(self) -> float:
        """Max |sum - sum of the included clipped inputs| per coordinate; see ``encoding``."""
        return self.encoding.quantization_bound(len(self.included))


@dataclass
class Deployment:
    """All parties of one instance, ready to run."""

    config: SessionConfig
    clients: list[Client]
    server: Server
    setup_seconds: float = 0.0


def new_session(
    params: SecAggParams, roster: Sequence[bytes], length: int, *, federation_size: int | None = None
) -> SessionConfig:
    """The checked public parameters of a fresh instance: a new session id, ``roster``'s
    Ed25519 public keys as clients 0..n-1, vectors of ``length`` coordinates.

    ``federation_size`` defaults to the roster's size. The server of a deployment calls this
    itself and sends the result to the clients (:func:`snapshot.encode_config`).
    """
    if not isinstance(params, SecAggParams):
        raise ConfigurationError(f"params must be a SecAggParams, not a {type(params).__name__}")
    if federation_size is not None and not _is_whole(federation_size):
        raise ConfigurationError(f"federation_size must be a whole number of clients, not {federation_size!r}")
    num_clients = len(roster)
    return SessionConfig(
        session_id=crypto.random_bytes(SESSION_ID_BYTES),
        roster=tuple(roster),
        federation_size=num_clients if federation_size is None else federation_size,
        threshold_spec=params.threshold,
        graph=params.graph,
        degree=params.degree_for(num_clients),
        encoding=params.encoding(num_clients),
        length=length,
    )


def setup(
    inputs: Sequence[np.ndarray],
    params: SecAggParams,
    *,
    federation_size: int | None = None,
    seed: int | None = None,
    identities: Sequence[Ed25519PrivateKey] | None = None,
    roster: Sequence[bytes] | None = None,
    guards: Sequence[UnmaskGuard | None] | None = None,
) -> Deployment:
    """Check the configuration, then create the roster, the clients and the server.

    ``identities`` are long-term Ed25519 keys, one per client; fresh ones if omitted.
    ``roster`` is the raw Ed25519 public keys, one per client, that the server and every
    client check signatures against (default: the identities' own). Only the clients see
    the identities; the server sees the roster. A roster key that is not its client's
    makes that client's signatures fail the protocol's checks.
    ``guards`` are the clients' participation checks (:class:`UnmaskGuard`), one per
    client (None: no check).
    ``federation_size`` is the number of clients in the whole federation (default: these
    inputs' clients); thresholds are resolved against it. Raises :class:`ConfigurationError`
    (or :class:`WrapAroundError`) for an unusable or insecure configuration,
    :class:`ThresholdError` if fewer clients take part than any sum may cover, and
    :class:`InputError` for bad inputs.
    """
    start = time.perf_counter()
    vectors = _input_vectors(inputs)
    if seed is not None and not (_is_whole(seed) and seed >= 0):
        raise ConfigurationError(f"seed must be None or a non-negative whole number, not {seed!r}")
    num_clients = len(vectors)
    if identities is None:
        identities = [crypto.new_identity_key() for _ in range(num_clients)]
    if guards is None:
        guards = [None] * num_clients
    if roster is None:
        roster = [crypto.public_bytes(key) for key in identities]
    if not len(identities) == len(roster) == len(guards) == num_clients:
        raise ConfigurationError(
            f"{len(identities)} identities, {len(roster)} roster keys and {len(guards)} guards"
            f" for {num_clients} clients"
        )
    config = new_session(params, roster, vectors[0].shape[0], federation_size=federation_size)
    clients = [
        Client(config, i, identities[i], vectors[i], rounding_generator(seed, i), guards[i]) for i in range(num_clients)
    ]
    return Deployment(config, clients, Server(config), time.perf_counter() - start)


class Router:
    """Carries messages between the clients and the server, one stage at a time.

    ``drop`` maps a stage label to the clients that vanish at that stage: they send
    nothing in it and receive nothing after it. The router also counts bytes and time.
    """

    def __init__(self, deployment: Deployment, drop: DropSchedule | None = None) -> None:
        n = deployment.config.num_clients
        self.deployment = deployment
        self._dropping = _parse_drop(drop or {}, n)
        self._vanished: set[int] = set()
        self._client_clock = _Stopwatch((label, i) for label in STAGE_LABELS for i in range(n))
        self._server_clock = _Stopwatch(STAGE_LABELS)
        self._sent, self._received, self._server_sent = [0] * n, [0] * n, 0
        self._responded: dict[str, tuple[int, ...]] = {}

    def client_round(self, stage: Stage, downloads: Mapping[int, bytes] | None = None) -> dict[int, bytes]:
        """Deliver the server's messages opening ``stage`` (none for AdvertiseKeys); collect replies."""
        self._vanished |= self._dropping.get(stage, frozenset())
        clients = self.deployment.clients
        opening: Mapping[int, bytes | None]  # None: the client opens the stage itself
        if stage is Stage.ADVERTISE:
            opening = dict.fromkeys(range(len(clients)))
        elif downloads is None:
            raise ValueError(f"stage {stage.label} is opened by the server's messages; pass them")
        else:
            opening = downloads
        uploads = {}
        for i, raw in sorted(opening.items()):
            if i in self._vanished:
                continue
            started = self._client_clock.start()
            if raw is None:
                uploads[i] = clients[i].advertise_keys()
            else:
                self._received[i] += len(raw)
                uploads[i] = clients[i].handle(raw)
            self._client_clock.stop((stage.label, i), started)
            self._sent[i] += len(uploads[i])
        return uploads

    def server_round(self, stage: Stage, uploads: Mapping[int, bytes]) -> dict[int, bytes]:
        """Deliver the clients' messages of ``stage`` to the server, close the stage, return its messages."""
        server = self.deployment.server
        started = self._server_clock.start()
        for sender in sorted(uploads):
            server.receive(uploads[sender], sender)
        self._responded[stage.label] = tuple(sorted(server.inbox))
        downloads = server.close_stage()
        self._server_clock.stop(stage.label, started)
        self._server_sent += sum(map(len, downloads.values()))
        return downloads

    def run(self) -> SimulationResult:
        start = time.perf_counter()
        downloads: dict[int, bytes] | None = None
        for stage in Stage:
            downloads = self.server_round(stage, self.client_round(stage, downloads))
        return self.result(time.perf_counter() - start + self.deployment.setup_seconds)

    def result(self, total_seconds: float) -> SimulationResult:
        """Collect the outcome once the server has closed the Unmask stage."""
        config, server, clients = self.deployment.config, self.deployment.server, self.deployment.clients
        output = server.output()
        view = ServerView(tuple(server.view))
        return SimulationResult(
            sum=config.encoding.decode(output.integer_sum),
            integer_sum=output.integer_sum,
            included=output.included,
            clip_events=tuple(c.report.clip_events if c.report else 0 for c in clients),
            traffic=Traffic(
                client_sent=tuple(self._sent),
                client_received=tuple(self._received),
                server_sent=self._server_sent,
                server_received=sum(len(raw) for raw in view),
            ),
            timings=Timings(
                client=self._per_client(self._client_clock.wall),
                server=dict(self._server_clock.wall),
                client_cpu=self._per_client(self._client_clock.cpu),
                server_cpu=dict(self._server_clock.cpu),
                setup=self.deployment.setup_seconds,
                total=total_seconds,
            ),
            server_view=view,
            session_id=config.session_id,
            roster=config.roster,
            encoding=config.encoding,
            threshold=config.threshold,
            min_survivors=config.min_survivors,
            graph=output.graph,
            responded=dict(self._responded),
            masking=tuple(c.report for c in clients),
            server_keystream_bytes=server.keystream_bytes,
        )

    def _per_client(self, seconds: Mapping[tuple[str, int], float]) -> dict[str, tuple[float, ...]]:
        n = self.deployment.config.num_clients
        return {label: tuple(seconds[label, i] for i in range(n)) for label in STAGE_LABELS}


def simulate(
    inputs: Sequence[np.ndarray],
    params: SecAggParams,
    *,
    federation_size: int | None = None,
    drop: DropSchedule | None = None,
    seed: int | None = None,
) -> SimulationResult:
    """Run one secure aggregation instance over ``inputs``, all parties in this process.

    - ``inputs``: equal-length 1-D float vectors, one per client (client i = ``inputs[i]``).
    - ``params``: threshold, graph and encoding (:class:`SecAggParams`). The threshold
      must be a strict majority of every neighbourhood.
    - ``federation_size``: clients in the whole federation (default: ``len(inputs)``);
      thresholds are resolved against it.
    - ``drop``: stage label (``"advertise"``, ``"share"``, ``"masked_input"``,
      ``"consistency"``, ``"unmask"``) -> clients that vanish at that stage.
    - ``seed``: fixes only the stochastic rounding, never a secret (nor the graph, which
      is derived from the advertised keys).

    Raises :class:`ThresholdError` if too few clients remain, before anything is unmasked.
    """
    deployment = setup(inputs, params, federation_size=federation_size, seed=seed)
    return Router(deployment, drop).run()


def _is_whole(value: object) -> bool:
    """An integer (Python's or numpy's), not a bool, a float or a string of digits."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _input_vectors(inputs: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Every input as ``check_vector`` makes it, all of the first one's length; an
    :class:`InputError` naming the input for anything that is not a vector of numbers (a
    string was converted character by character, or digit strings silently to numbers)."""
    if isinstance(inputs, (str, bytes)):
        raise InputError(f"inputs must be a sequence of vectors, one per client, not a {type(inputs).__name__}")
    if len(inputs) == 0:
        raise InputError("no inputs to aggregate")
    vectors: list[np.ndarray] = []
    for i, x in enumerate(inputs):
        vectors.append(_input_vector(i, x, vectors[0].shape[0] if vectors else None))
    return vectors


def _input_vector(i: int, x: Any, length: int | None) -> np.ndarray:
    what = f"inputs[{i}] must be a vector of numbers"
    if isinstance(x, (str, bytes)):
        raise InputError(f"{what}, not a {type(x).__name__}")
    try:
        array = np.asarray(x)
    except (TypeError, ValueError) as err:  # e.g. rows of different lengths
        raise InputError(f"{what}: {err}") from None
    if array.dtype.kind in "SU" or (
        array.dtype.kind == "O" and any(isinstance(v, (str, bytes)) for v in array.reshape(-1))
    ):
        raise InputError(f"{what}, not strings")
    if array.dtype.kind not in "biufO":  # complex (its imaginary part would be dropped), dates, records
        raise InputError(f"{what}, not {array.dtype}")
    try:
        return check_vector(array, length)
    except SecAggError:
        raise
    except (TypeError, ValueError) as err:  # an object array holding something that is not a number
        raise InputError(f"{what}: {err}") from None


def _parse_drop(drop: DropSchedule, num_clients: int) -> dict[Stage, frozenset[int]]:
    if not isinstance(drop, Mapping):
        raise ConfigurationError(f"drop must map stage labels to clients, not a {type(drop).__name__}")
    by_label = {stage.label: stage for stage in Stage}
    parsed = {}
    for label, clients in drop.items():
        if label not in by_label:
            raise ConfigurationError(f"unknown stage {label!r} in drop; stages are {STAGE_LABELS}")
        if isinstance(clients, (str, bytes)) or not isinstance(clients, Iterable):
            raise ConfigurationError(f"drop[{label!r}] must be client indices, not a {type(clients).__name__}")
        members = list(clients)
        wrong = next((c for c in members if not _is_whole(c)), None)
        if wrong is not None:
            raise ConfigurationError(f"drop[{label!r}] must be client indices, not {wrong!r}")
        ids = frozenset(int(c) for c in members)
        if any(not 0 <= c < num_clients for c in ids):
            raise ConfigurationError(f"drop[{label!r}] names clients outside 0..{num_clients - 1}")
        parsed[by_label[label]] = ids
    return parsed
