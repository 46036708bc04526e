"""The public parameters of one protocol instance, and the checks every party runs on them.

A :class:`SessionConfig` is fixed at set-up. It does not contain the sparse graph: that is
derived after AdvertiseKeys from the keys the clients advertised (:meth:`SessionConfig.topology`),
by the server and by every client on its own, and checked (:func:`graph.check_graph`) before use.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import AbstractSet, Sequence

from .constants import KEY_BYTES, SESSION_ID_BYTES
from .encoding import FixedPoint
from .errors import ConfigurationError, ThresholdError
from .graph import Graph, derive_graph, is_connected
from .messages import KeyEntry, key_set_digest

ThresholdSpec = int | float
"""A count of clients, or a fraction in (0, 1] of them (see :func:`resolve_threshold`)."""

GRAPH_KINDS = ("complete", "sparse")


@dataclass(frozen=True)
class Topology:
    """The instance's graph and the digest of the advertised keys it was derived from."""

    key_digest: bytes
    graph: Graph


@dataclass(frozen=True)
class SessionConfig:
    """Everything public about an instance; building one checks all of it.

    ``session_id`` is fresh random bytes for every instance: it goes into every header,
    signature, HKDF derivation and AES-GCM associated data, so nothing from one instance
    is accepted in another. ``roster[i]`` is the long-term Ed25519 public key of the
    instance's client i. ``federation_size`` is the number of clients in the whole
    federation, fixed for the run; an instance may have fewer (clients that had nothing to
    upload, clients that left a clustering run), never more.

    ``graph`` is ``"complete"`` or ``"sparse"``; ``degree`` is every client's number of
    neighbours (n - 1 in the complete graph; a sparse graph of degree n - 1 is complete).

    Both thresholds are derived here from ``threshold_spec``, never taken as given:
    :attr:`threshold` (Shamir shares per secret) and :attr:`min_survivors` (the fewest
    inputs any sum may cover) are resolved against the federation, not against this
    instance's participants, so dropouts cannot lower them.
    """

    session_id: bytes
    roster: tuple[bytes, ...]
    federation_size: int
    threshold_spec: ThresholdSpec
    graph: str
    degree: int
    encoding: FixedPoint
    length: int

    def __post_init__(self) -> None:
        n = self.num_clients
        if len(self.session_id) != SESSION_ID_BYTES:
            raise ConfigurationError(f"session id must be {SESSION_ID_BYTES} bytes")
        if any(len(key) != KEY_BYTES for key in self.roster):
            raise ConfigurationError("roster keys must be raw 32-byte Ed25519 public keys")
        if self.length < 1:
            raise ConfigurationError("vectors must have at least one coordinate")
        if not 1 <= n <= self.federation_size:
            raise ConfigurationError(f"an instance has 1 to {self.federation_size} clients (the federation), not {n}")
        self.require_floor(n, "take part")
        if self.graph not in GRAPH_KINDS:
            raise ConfigurationError(f"graph must be one of {GRAPH_KINDS}, not {self.graph!r}")
        if self.graph == "complete" and self.degree != n - 1:
            raise ConfigurationError(f"the complete graph on {n} clients has degree {n - 1}, not {self.degree}")
        if not 1 <= self.degree <= n - 1:
            raise ConfigurationError(f"degree must be in [1, {n - 1}] for {n} clients, not {self.degree}")
        if self.degree < n - 1 and (self.degree < 2 or self.degree * n % 2):
            raise ConfigurationError(
                f"no connected {self.degree}-regular graph on {n} clients: need degree >= 2 and degree * n even"
            )
        check_threshold(self.threshold, self.neighbourhood_size)
        self.encoding.check_capacity(n)

    @property
    def num_clients(self) -> int:
        return len(self.roster)

    @property
    def neighbourhood_size(self) -> int:
        """Holders of each client's shares: its neighbours and itself."""
        return self.degree + 1

    @property
    def threshold(self) -> int:
        """Shares needed per secret: of the federation (complete graph) or of a neighbourhood (sparse)."""
        holders = self.federation_size if self.graph == "complete" else self.neighbourhood_size
        return resolve_threshold(self.threshold_spec, holders)

    @property
    def min_survivors(self) -> int:
        """The floor: no instance unmasks a sum of fewer inputs than max(2, t of the federation)."""
        return max(2, resolve_threshold(self.threshold_spec, self.federation_size))

    def require_floor(self, count: int, what: str) -> None:
        """Raise :class:`ThresholdError` if ``count`` clients (who ``what``) are below the floor."""
        if count < self.min_survivors:
            raise ThresholdError(f"{count} clients {what}; no sum may cover fewer than {self.min_survivors}")

    def require_unmaskable(self, graph: Graph, survivors: AbstractSet[int], what: str) -> None:
        """Refuse to unmask ``survivors``: fewer than the floor, or not connected in ``graph``.

        Pairwise masks cancel only over a union of connected components of the survivors'
        subgraph, so a disconnected survivor set would let the server unmask each piece's
        sum on its own (Bell et al., CCS 2020, require the same of SecAgg+).
        """
        self.require_floor(len(survivors), what)
        if not is_connected(graph, frozenset(survivors)):
            raise ThresholdError(
                f"the {len(survivors)} clients who {what} are not connected in the graph; "
                f"unmasking them would reveal the sum of each separate piece"
            )

    def topology(self, entries: Sequence[KeyEntry]) -> Topology:
        """The graph of this instance, from the advertised keys; checked before it is returned."""
        return self.topology_of(key_set_digest(self.session_id, entries))

    def topology_of(self, digest: bytes) -> Topology:
        """The graph derived from a key-set digest (a client resuming from a snapshot keeps only the digest)."""
        graph = derive_graph(self.num_clients, self.degree, digest)  # checked: symmetric, regular, connected
        check_threshold(self.threshold, graph.neighbourhood_size)  # hence a majority of every neighbourhood
        return Topology(digest, graph)


def check_threshold(threshold: int, holders: int) -> None:
    """Refuse thresholds a lying server could exploit, or that can never be met.

    A strict majority of each neighbourhood is required: each honest client reveals one
    share per peer and signs one survivor list, so with t > holders / 2 no two disjoint
    groups can each hand the server t shares of the same peer, or t signatures on two
    different lists.
    """
    if not holders // 2 < threshold <= holders:
        raise ConfigurationError(
            f"threshold {threshold} must be a strict majority of the {holders} holders of each "
            f"client's shares, i.e. in [{holders // 2 + 1}, {holders}]"
        )


def resolve_threshold(threshold: ThresholdSpec, holders: int) -> int:
    """An absolute threshold, or a fraction of the holders rounded up to at least a majority."""
    if isinstance(threshold, numbers.Integral) and not isinstance(threshold, bool):
        return int(threshold)
    if isinstance(threshold, numbers.Real) and 0 < threshold <= 1:
        # round() first so that e.g. 0.7 * 10 = 7.000000000000001 means 7, not 8
        return max(holders // 2 + 1, math.ceil(round(float(threshold) * holders, 9)))
    raise ConfigurationError(f"threshold must be a count or a fraction in (0, 1], not {threshold!r}")
