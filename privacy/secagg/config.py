"""The public parameters of one protocol instance, fixed at set-up and known to every party."""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from .constants import KEY_BYTES, SESSION_ID_BYTES
from .encoding import FixedPoint
from .errors import ConfigurationError, ThresholdError
from .graph import Graph

ThresholdSpec = int | float
"""A count of clients, or a fraction in (0, 1] of them (see :func:`resolve_threshold`)."""


@dataclass(frozen=True)
class SessionConfig:
    """Everything public about an instance.

    ``session_id`` is fresh random bytes for every instance: it goes into every header,
    signature, HKDF derivation and AES-GCM associated data, so nothing from one instance
    is accepted in another. ``roster[i]`` is the long-term Ed25519 public key of the
    instance's client i. ``federation_size`` is the number of clients in the whole
    federation, fixed for the run; an instance may have fewer (clients that had nothing to
    upload, clients that left a clustering run), never more.

    Both thresholds are derived here from ``threshold_spec``, never taken as given:
    :attr:`threshold` (Shamir shares per secret) and :attr:`min_survivors` (the fewest
    inputs any sum may cover) are resolved against the federation, not against this
    instance's participants, so dropouts cannot lower them.
    """

    session_id: bytes
    roster: tuple[bytes, ...]
    federation_size: int
    threshold_spec: ThresholdSpec
    graph: Graph
    encoding: FixedPoint
    length: int

    def __post_init__(self) -> None:
        if len(self.session_id) != SESSION_ID_BYTES:
            raise ConfigurationError(f"session id must be {SESSION_ID_BYTES} bytes")
        if any(len(key) != KEY_BYTES for key in self.roster):
            raise ConfigurationError("roster keys must be raw 32-byte Ed25519 public keys")
        if len(self.roster) != self.graph.num_clients:
            raise ConfigurationError("roster and graph disagree on the number of clients")
        if self.length < 1:
            raise ConfigurationError("vectors must have at least one coordinate")
        if not 1 <= self.num_clients <= self.federation_size:
            raise ConfigurationError(
                f"an instance has 1 to {self.federation_size} clients (the federation), not {self.num_clients}"
            )
        self.require_floor(self.num_clients, "take part")
        check_threshold(self.threshold, self.graph.neighbourhood_size)

    @property
    def num_clients(self) -> int:
        return len(self.roster)

    @property
    def threshold(self) -> int:
        """Shares needed per secret: of the federation (complete graph) or of a neighbourhood (sparse)."""
        holders = self.federation_size if self.graph.complete else self.graph.neighbourhood_size
        return resolve_threshold(self.threshold_spec, holders)

    @property
    def min_survivors(self) -> int:
        """The floor: no instance unmasks a sum of fewer inputs than max(2, t of the federation)."""
        return max(2, resolve_threshold(self.threshold_spec, self.federation_size))

    def require_floor(self, count: int, what: str) -> None:
        """Raise :class:`ThresholdError` if ``count`` clients (who ``what``) are below the floor."""
        if count < self.min_survivors:
            raise ThresholdError(f"{count} clients {what}; no sum may cover fewer than {self.min_survivors}")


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
