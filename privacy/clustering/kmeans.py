"""Secure K-means (Lloyd) on summed statistics.

Per iteration the server broadcasts K centroids; each client assigns each of its k
prototypes to the nearest centroid and uploads one vector

    [ per-cluster sums (K*h) | per-cluster counts (K) | inertia (1) | changed (1) ]

where ``changed`` counts its prototypes whose assignment differs from its previous
iteration's (all k on the first iteration). The server sees only the sum over clients,
divides sums by counts (an empty cluster keeps its centroid) and stops once the summed
change count is 0 or after ``max_iter`` iterations.

The loop is scikit-learn's Lloyd (assign, then recompute), so from the same start and
as long as no cluster empties it returns the centroids, ``n_iter_`` and (client-side)
``labels_`` of ``KMeans(init=..., n_init=1, algorithm="lloyd", tol=0)`` on the union of
all prototypes. See docs/secure_clustering.md for the limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from privacy.aggregation import AggregateResult, SumAggregator
from privacy.clustering.protocol import ClusteringClient, pack, run_iterations, start_run, unpack


def nearest_centroid(points: np.ndarray, centroids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of each point's nearest centroid (squared Euclidean; ties go to the
    lowest index, like np.argmin and scikit-learn) and the squared distance to it."""
    squared = ((points[:, None, :] - centroids[None, :, :]) ** 2).sum(axis=2)
    labels = squared.argmin(axis=1)
    return labels, squared[np.arange(len(points)), labels]


class KMeansClient(ClusteringClient[np.ndarray]):
    """A client's side of secure K-means; its prototypes and memberships stay here."""

    def upload(self, centroids: np.ndarray) -> np.ndarray:
        labels, squared = nearest_centroid(self.prototypes, centroids)
        if self.assignment is None:
            changed = len(labels)  # first iteration: everything counts as changed
        else:
            changed = int(np.count_nonzero(labels != self.assignment))
        self.assignment = labels
        members = np.eye(len(centroids))[labels]  # k x K one-hot memberships
        return pack(members.T @ self.prototypes, members.sum(axis=0), squared.sum(), changed)

    def _labels(self, centroids: np.ndarray) -> np.ndarray:
        return nearest_centroid(self.prototypes, centroids)[0]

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
    sums, counts, inertia, changed = unpack(aggregate.sum, (n_clusters, dim), (n_clusters,), (), ())
    # Counts and change counts are integers; comparing with 0.5 keeps these decisions
    # exact under secure aggregation's quantization noise (which is far below 0.5).
    nonempty = counts >= 0.5
    centroids = np.divide(sums, counts[:, None], out=state.centroids.copy(), where=nonempty[:, None])
    return KMeansState(centroids=centroids, inertia=float(inertia), converged=bool(changed < 0.5))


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
    """Run secure Lloyd from ``init_centroids`` (K x h) over the clients' prototypes.

    One ``aggregator.aggregate`` call per iteration, with purpose ``f"{purpose}/iter{i}"``.
    Afterwards each client calls ``client.match(result.centroids)`` locally.
    """
    centroids = np.array(init_centroids, dtype=np.float64)
    if centroids.ndim != 2 or len(centroids) == 0:
        raise ValueError(f"init_centroids must be a non-empty K x h array, got shape {centroids.shape}")
    start_run(clients, dim=centroids.shape[1])
    run = run_iterations(
        clients,
        aggregator,
        KMeansState(centroids=centroids, inertia=math.nan, converged=False),
        kmeans_server_step,
        max_iter=max_iter,
        purpose=purpose,
    )
    return KMeansResult(
        centroids=run.state.centroids,
        n_iter=run.n_iter,
        inertia=run.state.inertia,
        converged=run.state.converged,
        included=run.included,
    )


def max_abs_kmeans_statistic(k: int, dim: int, coordinate_bound: float) -> float:
    """Largest |entry| of one client's K-means upload when it holds k prototypes of
    dimension ``dim`` and every prototype and centroid coordinate lies in [-B, B]:
    a cluster sum is at most k*B, a count or change count at most k, the inertia at
    most k*dim*(2B)^2. The aggregator's clip must be at least this."""
    bound = float(coordinate_bound)
    return max(k * bound, float(k), k * dim * (2 * bound) ** 2)


def centroid_error_bound(sum_error: float, coordinate_bound: float) -> float:
    """Per-coordinate distance between a centroid computed from a noisy sum and the
    exact one, when every entry of the decoded sum is within ``sum_error`` (< 0.5) of
    the true sum, the cluster is non-empty and coordinates lie in [-B, B]:
    |(S+a)/(n+b) - S/n| = |n*a - S*b| / (n*(n+b)) <= e*(1+B)/(1-e) for n >= 1.
    Holds per iteration as long as the noise flips no assignment."""
    if not 0 <= sum_error < 0.5:
        raise ValueError(f"sum_error must lie in [0, 0.5), got {sum_error}")
    return sum_error * (1 + coordinate_bound) / (1 - sum_error)
