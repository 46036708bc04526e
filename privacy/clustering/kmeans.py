"""Secure K-means (Lloyd) on summed statistics.

Per iteration the server broadcasts K centroids; each client assigns each of its k
prototypes to a centroid by its match rule and uploads one vector

    [ per-cluster sums (K*h) | per-cluster sums of squares (K*h) | per-cluster counts (K)
      | inertia (1) | changed (1) ]

where ``changed`` counts its prototypes whose assignment differs from its previous
iteration's (all k on the first iteration). The server sees only the sum over clients,
divides sums by counts and stops once the summed change count is 0 or after
``max_iter`` iterations.

Match rules (``privacy.clustering.protocol.assign``): ``nearest`` is scikit-learn's Lloyd
(assign each prototype to its nearest centroid, then recompute), so from the same start
and as long as no cluster empties it returns the centroids, ``n_iter_`` and
(client-side) ``labels_`` of ``KMeans(init=..., n_init=1, algorithm="lloyd",
tol=0)`` on the union of all prototypes. ``one_to_one`` constrains every assignment step
so that no two prototypes of one client share a cluster; each step is still optimal
under the constraint and each update is the mean, so the within-cluster sum of squares
never increases and the loop stops. The final local match is then the last assignment.

An empty cluster is re-placed from aggregates only: the cluster with the largest
within-cluster sum of squares is split in two along its coordinate of largest variance
(both read from the summed squares), one half taking the empty cluster's place.
scikit-learn re-places it at an individual far point instead, which the server here
never sees. See docs/secure_clustering.md for the limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from privacy.aggregation import AggregateResult, SumAggregator
from privacy.clustering.protocol import (
    ClusteringClient,
    Collect,
    assign,
    in_process_collect,
    pack,
    run_iterations,
    split_along_widest_coordinate,
    start_run,
    unpack,
)


def squared_distances(points: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """n x K squared Euclidean distances."""
    return ((points[:, None, :] - centroids[None, :, :]) ** 2).sum(axis=2)


def nearest_centroid(points: np.ndarray, centroids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of each point's nearest centroid (squared Euclidean; ties go to the
    lowest index, like np.argmin and scikit-learn) and the squared distance to it."""
    squared = squared_distances(points, centroids)
    labels = squared.argmin(axis=1)
    return labels, squared[np.arange(len(points)), labels]


class KMeansClient(ClusteringClient[np.ndarray]):
    """A client's side of secure K-means; its prototypes and memberships stay here."""

    def upload(self, centroids: np.ndarray) -> np.ndarray:
        squared = self._cost(centroids)
        labels = assign(squared, self.match_rule)
        if self.assignment is None:
            changed = len(labels)  # first iteration: everything counts as changed
        else:
            changed = int(np.count_nonzero(labels != self.assignment))
        self.assignment = labels
        members = np.eye(len(centroids))[labels]  # k x K one-hot memberships
        return pack(
            members.T @ self.prototypes,
            members.T @ self.prototypes**2,
            members.sum(axis=0),
            squared[np.arange(len(labels)), labels].sum(),
            changed,
        )

    def _cost(self, centroids: np.ndarray) -> np.ndarray:
        return squared_distances(self.prototypes, centroids)

    def _centers(self, centroids: np.ndarray) -> np.ndarray:
        return centroids


@dataclass(frozen=True)
class KMeansState:
    """Server-side state: its own initial model, updated from aggregates only."""

    centroids: np.ndarray  # K x h, broadcast next
    inertia: float  # of the last iteration's assignment, against the centroids it was made with
    converged: bool  # the last iteration changed no assignment

    @property
    def broadcast(self) -> np.ndarray:
        return self.centroids


def kmeans_server_step(state: KMeansState, aggregate: AggregateResult) -> KMeansState:
    """The server's whole computation in one iteration: the next centroids from the
    summed statistics. It never receives an individual client's vector."""
    n_clusters, dim = state.centroids.shape
    sums, squares, counts, inertia, changed = unpack(
        aggregate.sum, (n_clusters, dim), (n_clusters, dim), (n_clusters,), (), ()
    )
    # Counts and change counts are integers; comparing with 0.5 keeps these decisions
    # exact under secure aggregation's quantization noise (which is far below 0.5).
    nonempty = counts >= 0.5
    centroids = np.divide(sums, counts[:, None], out=state.centroids.copy(), where=nonempty[:, None])
    relocated = split_for_empty_clusters(centroids, sums, squares, counts)
    return KMeansState(centroids=centroids, inertia=float(inertia), converged=bool(changed < 0.5) and not relocated)


def split_for_empty_clusters(centroids: np.ndarray, sums: np.ndarray, squares: np.ndarray, counts: np.ndarray) -> int:
    """Re-place each empty cluster's centroid (in place) by splitting the cluster of
    largest within-cluster sum of squares along its coordinate of largest variance:
    the two centres move one standard deviation apart along it. Only summed statistics
    are used. Returns how many clusters were re-placed; a cluster stays where it is when
    no cluster has two distinct members to split."""
    counts = counts.copy()  # a view into the aggregate, which must stay as received
    members = np.maximum(counts, 1.0)[:, None]
    variances = np.maximum(squares / members - (sums / members) ** 2, 0.0)  # per cluster and coordinate
    within = variances.sum(axis=1) * counts
    splittable = counts >= 1.5  # at least two members, exactly under quantization noise
    relocated = 0
    for empty in np.flatnonzero(counts < 0.5):
        if not np.any(splittable & (within > 0)):
            break
        donor = int(np.argmax(np.where(splittable, within, -np.inf)))
        split_along_widest_coordinate(centroids, variances, donor, int(empty))
        # Each half holds about half the members and a quarter of the spread: the next
        # empty cluster splits another cluster unless this one still dominates.
        halves = np.array([donor, empty])
        counts[halves] = counts[donor] / 2
        within[halves] = within[donor] / 4
        variances[empty] = variances[donor]
        splittable[halves] = counts[donor] >= 1.5
        relocated += 1
    return relocated


@dataclass(frozen=True)
class KMeansResult:
    centroids: np.ndarray  # K x h final centroids
    n_iter: int  # Lloyd iterations run (= scikit-learn's n_iter_), one aggregation each
    inertia: float  # of the last iteration's assignment; = sklearn's inertia_ when converged
    converged: bool  # the last iteration changed no assignment (else max_iter was hit)
    included: tuple[int, ...]  # clients in the last iteration's sum; the others dropped out


def secure_kmeans(
    clients: Sequence[KMeansClient],
    aggregator: SumAggregator,
    init_centroids: np.ndarray,
    *,
    max_iter: int = 300,
    purpose: str = "kmeans",
) -> KMeansResult:
    """Run secure Lloyd from ``init_centroids`` (K x h) over the clients' prototypes, in one process.

    One ``aggregator.aggregate`` call per iteration, with purpose ``f"{purpose}/iter{i}"``.
    Afterwards each client calls ``client.match(result.centroids)`` locally.
    """
    centroids = _checked_start(init_centroids)
    start_run(clients, dim=centroids.shape[1])
    collect = in_process_collect(clients, aggregator, KMeansClient.upload, purpose)
    return kmeans_iterations(collect, centroids, max_iter=max_iter)


def kmeans_iterations(collect: Collect[np.ndarray], init_centroids: np.ndarray, *, max_iter: int) -> KMeansResult:
    """The server's side of secure Lloyd from ``init_centroids``: each iteration's summed
    statistics come from ``collect``, wherever the clients are."""
    run = run_iterations(
        collect,
        KMeansState(centroids=_checked_start(init_centroids), inertia=math.nan, converged=False),
        kmeans_server_step,
        max_iter=max_iter,
    )
    return KMeansResult(
        centroids=run.state.centroids,
        n_iter=run.n_iter,
        inertia=run.state.inertia,
        converged=run.state.converged,
        included=run.included,
    )


def _checked_start(init_centroids: np.ndarray) -> np.ndarray:
    centroids = np.array(init_centroids, dtype=np.float64)
    if centroids.ndim != 2 or len(centroids) == 0:
        raise ValueError(f"init_centroids must be a non-empty K x h array, got shape {centroids.shape}")
    return centroids


def max_abs_kmeans_statistic(k: int, dim: int, coordinate_bound: float) -> float:
    """Largest |entry| of one client's K-means upload when it holds k prototypes of
    dimension ``dim`` and every prototype and centroid coordinate lies in [-B, B]:
    a cluster sum is at most k*B, a sum of squares at most k*B^2, a count or change
    count at most k, the inertia at most k*dim*(2B)^2. The aggregator's clip must be at
    least this."""
    bound = float(coordinate_bound)
    return max(k * bound, k * bound**2, float(k), k * dim * (2 * bound) ** 2)


def centroid_error_bound(sum_error: float, coordinate_bound: float) -> float:
    """Per-coordinate distance between a centroid computed from a noisy sum and the
    exact one, when every entry of the decoded sum is within ``sum_error`` (< 0.5) of
    the true sum, the cluster is non-empty and coordinates lie in [-B, B]:
    |(S+a)/(n+b) - S/n| = |n*a - S*b| / (n*(n+b)) <= e*(1+B)/(1-e) for n >= 1.
    Holds per iteration as long as the noise flips no assignment."""
    if not 0 <= sum_error < 0.5:
        raise ValueError(f"sum_error must lie in [0, 0.5), got {sum_error}")
    return sum_error * (1 + coordinate_bound) / (1 - sum_error)
