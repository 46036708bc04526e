"""Who shares secrets and masks with whom: the complete graph or a sparse SecAgg+ graph.

In the complete graph (Bonawitz et al.) every client pairs with every other one. In the
sparse mode (Bell et al., CCS 2020, "SecAgg+") each client pairs only with its ``degree``
neighbours in a random regular graph, so per-client cost is O(degree) = O(log n) instead
of O(n), and the threshold applies per neighbourhood.

A client's *holders* are its neighbours and itself: they receive its Shamir shares (a
client keeps one share of its own secrets), so the threshold t is out of ``degree + 1``.

The graph is public, and no party chooses it: :func:`derive_graph` draws it from a seed
that is a digest of the session id and every client's freshly advertised keys
(:func:`messages.key_set_digest`), expanded with AES-256-CTR. Every client recomputes it
from the key directory it receives; the server's own randomness plays no part.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from typing import AbstractSet

import numpy as np

from . import crypto
from .constants import LABEL_GRAPH
from .errors import ConfigurationError

_SWITCHES_PER_EDGE = 10  # degree-preserving random switches; enough to forget the ring
_CONNECTED_ATTEMPTS = 64  # fresh draws until the graph is connected (rarely more than one)


@dataclass(frozen=True)
class Graph:
    """An undirected graph on clients 0..n-1, stored as each client's set of holders."""

    holder_sets: tuple[frozenset[int], ...]
    complete: bool

    @property
    def num_clients(self) -> int:
        return len(self.holder_sets)

    @property
    def neighbourhood_size(self) -> int:
        """Holders per client (degree + 1); the same for every client: the graph is regular."""
        return len(self.holder_sets[0])

    def holders(self, client: int) -> frozenset[int]:
        return self.holder_sets[client]

    def neighbours(self, client: int) -> frozenset[int]:
        return self.holder_sets[client] - {client}


def complete_graph(num_clients: int) -> Graph:
    everyone = frozenset(range(num_clients))
    return Graph(holder_sets=(everyone,) * num_clients, complete=True)


def default_degree(num_clients: int) -> int:
    """An even degree of about 3 log2(n), the O(log n) of SecAgg+; complete for small n."""
    degree = 2 * math.ceil(1.5 * math.log2(max(num_clients, 2)))
    return min(degree, num_clients - 1)


def random_regular_graph(num_clients: int, degree: int, seed: bytes) -> Graph:
    """A random ``degree``-regular graph on ``num_clients`` clients, drawn from ``seed``.

    Start from a ring lattice under a random relabelling (each client joined to the
    ``degree // 2`` nearest on each side, plus the opposite client when ``degree`` is odd),
    then apply many random degree-preserving edge switches, the standard Markov chain
    towards a uniform random regular graph. Every client ends with exactly ``degree``
    neighbours, so one threshold fits every neighbourhood. All choices are AES-256-CTR
    words under ``seed`` (reduced modulo small ranges: a bias below 2^-32, harmless for a
    public choice), so any party with the seed rebuilds the same graph.
    """
    if degree >= num_clients - 1:
        return complete_graph(num_clients)
    if degree < 1 or (degree * num_clients) % 2:
        raise ConfigurationError(
            f"no {degree}-regular graph on {num_clients} clients (need degree >= 1 and degree * clients even)"
        )
    num_edges = degree * num_clients // 2
    switches = _SWITCHES_PER_EDGE * num_edges
    words = crypto.public_words(seed, num_clients + 3 * switches)
    order = np.argsort(words[:num_clients], kind="stable").tolist()
    picks = (words[num_clients : num_clients + 2 * switches] % np.uint64(num_edges)).reshape(switches, 2).tolist()
    flips = (words[num_clients + 2 * switches :] & np.uint64(1)).tolist()
    offsets = list(range(1, degree // 2 + 1)) + ([num_clients // 2] if degree % 2 else [])
    edges = {_edge(order[i], order[(i + step) % num_clients]) for i in range(num_clients) for step in offsets}
    adjacency: list[set[int]] = [set() for _ in range(num_clients)]
    for a, b in edges:
        adjacency[a].add(b)
        adjacency[b].add(a)
    edge_list = sorted(edges)
    for (i, j), flip in zip(picks, flips):
        a, b = edge_list[i]
        c, d = edge_list[j] if flip else edge_list[j][::-1]
        # Replace a-b, c-d by a-d, c-b unless that makes a loop or a double edge.
        if len({a, b, c, d}) < 4 or d in adjacency[a] or b in adjacency[c]:
            continue
        adjacency[a].symmetric_difference_update((b, d))
        adjacency[b].symmetric_difference_update((a, c))
        adjacency[c].symmetric_difference_update((d, b))
        adjacency[d].symmetric_difference_update((c, a))
        edge_list[i], edge_list[j] = _edge(a, d), _edge(c, b)
    return Graph(
        holder_sets=tuple(frozenset(adjacency[u] | {u}) for u in range(num_clients)),
        complete=False,
    )


@lru_cache(maxsize=8)
def derive_graph(num_clients: int, degree: int, key_digest: bytes) -> Graph:
    """The instance's graph, a pure function of public values every party holds.

    ``degree >= num_clients - 1`` is the complete graph. Otherwise the first connected
    graph among :func:`random_regular_graph` draws seeded by
    SHA-256(label | key digest | attempt), checked by :func:`check_graph`. Cached: in the
    in-process simulation every client asks for the same graph, which is then built and
    checked once; in a deployment each party does both once per instance.
    """
    if degree >= num_clients - 1:
        return complete_graph(num_clients)
    for attempt in range(_CONNECTED_ATTEMPTS):
        seed = hashlib.sha256(LABEL_GRAPH + key_digest + struct.pack(">I", attempt)).digest()
        graph = random_regular_graph(num_clients, degree, seed)
        if is_connected(graph, frozenset(range(num_clients))):
            check_graph(graph)  # what the construction promises, checked before anyone uses it
            return graph
    raise ConfigurationError(
        f"no connected {degree}-regular graph on {num_clients} clients in {_CONNECTED_ATTEMPTS} draws; "
        f"use a larger degree"
    )


def check_graph(graph: Graph) -> None:
    """Refuse a graph the protocol's guarantees do not cover.

    It must be undirected (holding is mutual), regular with every client among its own
    holders (so one threshold is a strict majority of every neighbourhood) and connected
    (in a graph of several components an honest run would reveal the sum of each).
    """
    n, size = graph.num_clients, len(graph.holder_sets[0])
    everyone = frozenset(range(n))
    for u, holders in enumerate(graph.holder_sets):
        if u not in holders or not holders <= everyone:
            raise ConfigurationError(f"client {u}'s holders must include itself and only clients 0..{n - 1}")
        if len(holders) != size:
            raise ConfigurationError(
                f"the graph is not regular: client {u} has {len(holders)} holders, client 0 {size}"
            )
        for v in holders:
            if u not in graph.holder_sets[v]:
                raise ConfigurationError(f"the graph is not symmetric: {v} holds for {u}, not {u} for {v}")
    if not is_connected(graph, everyone):
        raise ConfigurationError("the graph is not connected")


@lru_cache(maxsize=16)
def is_connected(graph: Graph, members: frozenset[int]) -> bool:
    """Whether ``members`` induce a connected subgraph of ``graph`` (the empty set does not).

    Cached, as a pure function of public values: in the in-process simulation every
    client checks the same survivor list.
    """
    if not members:
        return False
    start = min(members)
    seen, queue = {start}, deque([start])
    while queue:
        for v in graph.holder_sets[queue.popleft()]:
            if v in members and v not in seen:
                seen.add(v)
                queue.append(v)
    return len(seen) == len(members)


def prune(graph: Graph, alive: AbstractSet[int], threshold: int) -> frozenset[int]:
    """The largest subset of ``alive`` in which every client has >= ``threshold`` live holders.

    A client below that could neither be unmasked nor recovered if it dropped later, so
    the server treats it as dropped now; that can push neighbours below, hence the loop.
    Empty when the instance cannot go on.
    """
    survivors = set(alive)
    while True:
        weak = {u for u in survivors if len(graph.holders(u) & survivors) < threshold}
        if not weak:
            return frozenset(survivors)
        survivors -= weak


def _edge(a: int, b: int) -> tuple[int, int]:
    return (a, b) if a < b else (b, a)
