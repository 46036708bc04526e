"""Secure diagonal Gaussian mixture (EM) on summed sufficient statistics.

Per iteration the server broadcasts the mixture (weights, means, diagonal variances);
each client computes its prototypes' responsibilities locally (E-step) and uploads

    [ sum_i r_ij (K) | sum_i r_ij x_i (K*h) | sum_i r_ij x_i^2 (K*h) | sum_i log p(x_i) (1) ]

The server sees only the sum over clients, runs the M-step on it, and stops when the
mean log-likelihood per prototype changes by less than ``tol`` or after ``max_iter``
iterations. The order (E-step, M-step, then the convergence test on the E-step's
log-likelihood) and every formula are scikit-learn's ``GaussianMixture(
covariance_type="diag")``, so from the same initial mixture the two agree.

Initial mixture: means = the given centroids, uniform weights, and variances either
given (e.g. a warm start) or, by default, from one extra aggregation in which each
client uploads only [sum of squared distances of its prototypes to their nearest
initial centroid, its number of prototypes]: every variance starts at that mean squared
distance per coordinate (plus ``reg_covar``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from privacy.aggregation import AggregateResult, SumAggregator
from privacy.clustering.kmeans import nearest_centroid
from privacy.clustering.protocol import (
    ClusteringClient,
    Collect,
    aggregate_round,
    in_process_collect,
    pack,
    run_iterations,
    split_along_widest_coordinate,
    start_run,
    unpack,
)

# scikit-learn adds this to every component's responsibility sum so that an empty
# component does not divide by zero; we do the same to agree with it.
_RESP_FLOOR = 10 * np.finfo(np.float64).eps


@dataclass(frozen=True)
class DiagonalGaussianMixture:
    weights: np.ndarray  # K, sums to 1
    means: np.ndarray  # K x h
    variances: np.ndarray  # K x h, all > 0


def log_weighted_densities(points: np.ndarray, mixture: DiagonalGaussianMixture) -> np.ndarray:
    """n x K matrix of log(w_j N(x_i | mu_j, diag(var_j))), with scikit-learn's algebra
    (through the Cholesky factor of the precisions) so plaintext runs agree to rounding."""
    precisions_chol = 1.0 / np.sqrt(mixture.variances)
    precisions = precisions_chol**2
    squared = (
        np.sum(mixture.means**2 * precisions, axis=1)
        - 2.0 * points @ (mixture.means * precisions).T
        + points**2 @ precisions.T
    )
    log_det = np.sum(np.log(precisions_chol), axis=1)
    log_gauss = -0.5 * (points.shape[1] * np.log(2 * np.pi) + squared) + log_det
    return log_gauss + np.log(mixture.weights)


def _logsumexp_rows(values: np.ndarray) -> np.ndarray:
    top = values.max(axis=1, keepdims=True)
    return (top + np.log(np.exp(values - top).sum(axis=1, keepdims=True)))[:, 0]


class GaussianMixtureClient(ClusteringClient[DiagonalGaussianMixture]):
    """A client's side of the secure GMM; its prototypes and memberships stay here."""

    def spread_upload(self, centroids: np.ndarray) -> np.ndarray:
        """Initial-variance statistics: [sum of squared distances to the nearest
        centroid, number of prototypes]."""
        _, squared = nearest_centroid(self.prototypes, centroids)
        return pack(squared.sum(), len(self.prototypes))

    def upload(self, mixture: DiagonalGaussianMixture) -> np.ndarray:
        log_joint = log_weighted_densities(self.prototypes, mixture)
        log_density = _logsumexp_rows(log_joint)
        resp = np.exp(log_joint - log_density[:, None])  # k x K responsibilities
        return pack(
            resp.sum(axis=0),
            resp.T @ self.prototypes,
            resp.T @ self.prototypes**2,
            log_density.sum(),
        )

    def _cost(self, mixture: DiagonalGaussianMixture) -> np.ndarray:
        # Nearest = the most responsible component (= GaussianMixture.predict).
        return -log_weighted_densities(self.prototypes, mixture)

    def _centers(self, mixture: DiagonalGaussianMixture) -> np.ndarray:
        return mixture.means


@dataclass(frozen=True)
class GaussianMixtureState:
    """Server-side state: its own initial model, updated from aggregates only."""

    mixture: DiagonalGaussianMixture  # broadcast next
    lower_bound: float  # mean log-likelihood per prototype under the previous mixture
    converged: bool

    @property
    def broadcast(self) -> DiagonalGaussianMixture:
        return self.mixture


def gmm_server_step(
    state: GaussianMixtureState,
    aggregate: AggregateResult,
    *,
    tol: float,
    reg_covar: float,
    min_responsibility: float,
) -> GaussianMixtureState:
    """The server's whole computation in one EM iteration: the M-step from the summed
    statistics and the convergence test. It never receives an individual vector."""
    previous = state.mixture
    n_components, dim = previous.means.shape
    resp_sums, weighted_sums, weighted_squares, total_log_density = unpack(
        aggregate.sum, (n_components,), (n_components, dim), (n_components, dim), ()
    )
    # Responsibilities of each prototype sum to 1, so their total is the prototype count.
    lower_bound = float(total_log_density / resp_sums.sum())
    # Quantization noise can push a (near-)zero sum below zero; the true value is >= 0.
    nk = np.maximum(resp_sums, 0.0) + _RESP_FLOOR
    # A component with (almost) no responsibility cannot be estimated (noise over noise
    # under quantization) and, at weight ~0, would never win a prototype back.
    present = resp_sums >= min_responsibility
    means = np.divide(weighted_sums, nk[:, None], out=previous.means.copy(), where=present[:, None])
    # E[x^2] - mean^2 >= 0 mathematically; clamp what rounding or quantization undercuts.
    spread = np.maximum(weighted_squares / nk[:, None] - means**2, 0.0)
    variances = np.where(present[:, None], spread + reg_covar, previous.variances)
    weights = nk / nk.sum()
    relocated = split_for_dead_components(weights, means, variances, present)
    mixture = DiagonalGaussianMixture(weights=weights, means=means, variances=variances)
    # Against -inf on the first iteration the change is inf: never converged there.
    converged = abs(lower_bound - state.lower_bound) < tol and not relocated
    return GaussianMixtureState(mixture=mixture, lower_bound=lower_bound, converged=converged)


def split_for_dead_components(
    weights: np.ndarray, means: np.ndarray, variances: np.ndarray, present: np.ndarray
) -> int:
    """Revive each component without responsibility (in place) by splitting the heaviest
    live one along its coordinate of largest variance, as secure K-means does for an
    empty cluster: the two means move one standard deviation apart along it, and they
    share its weight and keep its variances. All inputs come from the M-step on sums.
    Returns how many components were revived."""
    alive = present.copy()
    revived = 0
    for dead in np.flatnonzero(~present):
        if not alive.any():
            break
        donor = int(np.argmax(np.where(alive, weights, -np.inf)))
        split_along_widest_coordinate(means, variances, donor, int(dead))
        variances[dead] = variances[donor]
        weights[np.array([donor, dead])] = weights[donor] / 2
        alive[dead] = True
        revived += 1
    return revived


def initial_variance(aggregate: AggregateResult, dim: int, reg_covar: float) -> float:
    """Server side of the initial-variance round: the mean squared distance per
    coordinate from the prototypes to their nearest initial centroid, plus reg_covar."""
    total_squared, n_prototypes = unpack(aggregate.sum, (), ())
    return float(max(total_squared, 0.0) / (n_prototypes * dim)) + reg_covar


@dataclass(frozen=True)
class GaussianMixtureResult:
    mixture: DiagonalGaussianMixture  # after the last M-step
    n_iter: int  # EM iterations run (= scikit-learn's n_iter_), one aggregation each
    lower_bound: float  # mean log-likelihood per prototype, last E-step (sklearn's lower_bound_)
    converged: bool  # the lower bound changed by less than tol (else max_iter was hit)
    included: tuple[int, ...]  # clients in the last iteration's sum; the others dropped out


def secure_gmm(
    clients: Sequence[GaussianMixtureClient],
    aggregator: SumAggregator,
    init_means: np.ndarray,
    *,
    init_variances: float | np.ndarray | None = None,
    max_iter: int = 100,
    tol: float = 1e-3,
    reg_covar: float = 1e-6,
    min_responsibility: float = 1e-6,
    purpose: str = "gmm",
) -> GaussianMixtureResult:
    """Run secure diagonal EM from ``init_means`` (K x h) with uniform weights, in one process.

    ``init_variances`` (scalar or K x h) skips the initial-variance aggregation
    (purpose ``f"{purpose}/init"``); each EM iteration is one aggregation with purpose
    ``f"{purpose}/iter{i}"``. Afterwards each client calls
    ``client.match(result.mixture)`` locally.
    """
    means = _checked_means(init_means)
    start_run(clients, dim=means.shape[1])

    def collect_spread(centroids: np.ndarray) -> AggregateResult:
        return aggregate_round(clients, aggregator, lambda c: c.spread_upload(centroids), purpose=f"{purpose}/init")

    return gmm_iterations(
        collect_spread if init_variances is None else init_variances,
        in_process_collect(clients, aggregator, GaussianMixtureClient.upload, purpose),
        means,
        max_iter=max_iter,
        tol=tol,
        reg_covar=reg_covar,
        min_responsibility=min_responsibility,
    )


def gmm_iterations(
    init_variances: float | np.ndarray | Callable[[np.ndarray], AggregateResult],
    collect: Collect[DiagonalGaussianMixture],
    init_means: np.ndarray,
    *,
    max_iter: int,
    tol: float,
    reg_covar: float,
    min_responsibility: float,
) -> GaussianMixtureResult:
    """The server's side of secure EM from ``init_means``: each iteration's summed
    statistics come from ``collect``, wherever the clients are. ``init_variances`` is
    given, or collected: a function of the initial means that returns the clients' summed
    ``spread_upload`` statistics."""
    means = _checked_means(init_means)
    n_components, dim = means.shape
    if callable(init_variances):
        init_variances = initial_variance(init_variances(means), dim, reg_covar)
    variances = np.array(np.broadcast_to(init_variances, means.shape), dtype=np.float64)
    if not np.all(variances > 0):
        raise ValueError("initial variances must be > 0")
    start = GaussianMixtureState(
        mixture=DiagonalGaussianMixture(
            weights=np.full(n_components, 1.0 / n_components), means=means, variances=variances
        ),
        lower_bound=-math.inf,
        converged=False,
    )
    step = functools.partial(gmm_server_step, tol=tol, reg_covar=reg_covar, min_responsibility=min_responsibility)
    run = run_iterations(collect, start, step, max_iter=max_iter)
    return GaussianMixtureResult(
        mixture=run.state.mixture,
        n_iter=run.n_iter,
        lower_bound=run.state.lower_bound,
        converged=run.state.converged,
        included=run.included,
    )


def _checked_means(init_means: np.ndarray) -> np.ndarray:
    means = np.array(init_means, dtype=np.float64)
    if means.ndim != 2 or len(means) == 0:
        raise ValueError(f"init_means must be a non-empty K x h array, got shape {means.shape}")
    return means


def max_abs_gmm_statistic(
    k: int,
    dim: int,
    coordinate_bound: float,
    *,
    min_variance: float = 1e-6,
    max_variance: float | None = None,
) -> float:
    """Largest |entry| of one client's GMM upload (initial-variance round included)
    when it holds k prototypes with coordinates in [-B, B], the means lie in [-B, B]
    and every variance lies in [min_variance, max_variance].

    The M-step keeps variances >= reg_covar, so ``min_variance`` defaults to the
    default reg_covar; ``max_variance`` defaults to 4*B^2 + min_variance, which covers
    the default initial variance and every M-step variance (at most B^2 + reg_covar).
    The log-likelihood entry dominates: a mixture density lies between its components'
    densities, each within [-(log(2*pi*vmax)/2 + (2B)^2/(2*vmin)), -log(2*pi*vmin)/2]
    per coordinate.
    """
    bound = float(coordinate_bound)
    vmax = 4 * bound**2 + min_variance if max_variance is None else max_variance
    highest = -0.5 * math.log(2 * math.pi * min_variance)
    lowest = -(0.5 * math.log(2 * math.pi * vmax) + (2 * bound) ** 2 / (2 * min_variance))
    log_likelihood = k * dim * max(abs(highest), abs(lowest))
    squared_distances = k * dim * (2 * bound) ** 2
    return max(float(k), k * bound, k * bound**2, squared_distances, log_likelihood)
