"""One federated round of FedSkill, end to end (paper Algorithm 1), for every engine.

    server  --W^g-->  sites                 (their own prototypes never left them)
    sites: LocalUpdate (E epochs), then their first upload
    sites --n_c * W_c, n_c-->  aggregator  --sums-->  server: W^g = sum / sum
    prototypes, either
      cluster: K-means / GMM on summed per-cluster statistics, then each site matches
               its own prototypes to its own clusters' centroids, locally;
      average: averaged like W (the paper's FedSkill_Avg / FedSkill_Prox);
      none for a model kind without prototypes (the baselines).

``federation.alignment: loop`` spends one aggregation instance per stage (and per
clustering iteration); ``single`` packs the weights and one warm-started K-means step (or
the averaged prototypes) into the round's only instance, for deployments where each
instance costs seconds.

The round talks to the sites only through ``Sites``, which an engine implements: the
simulation calls each site's stage methods in this process and sums with a
``SumAggregator``; the Flower engine turns each call into messages. Every side effect
(ledger entries, checkpoints, curves) is the server's (``FederationServer``) or a site's
(``FederationSite``), so both engines write exactly the same records.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from fedskill.config import FederationConfig
from fedskill.rounds.messages import RoundBroadcast, RoundOutcome, Upload, UploadRequest
from fedskill.rounds.server import FederationServer
from privacy.aggregation import AggregateResult
from privacy.clustering import DiagonalGaussianMixture, gmm_iterations, kmeans_iterations
from privacy.clustering.kmeans import KMeansState, kmeans_server_step
from privacy.secagg import ThresholdError


class NoUploads(Exception):
    """No site had anything to upload this round; the round is skipped."""


class Sites(Protocol):
    """The engine's channel from the server to the sites."""

    def train(self, broadcast: RoundBroadcast, first: UploadRequest) -> AggregateResult:
        """Every site trains from ``broadcast``; the sum of ``first`` over those with an
        update (:class:`NoUploads` if none has)."""
        ...

    def aggregate(self, request: UploadRequest, sites: Sequence[int]) -> AggregateResult:
        """The sum of ``request``'s uploads of ``sites``, each computed at its site."""
        ...

    def commit(self, broadcast: RoundBroadcast, outcome: RoundOutcome | None) -> None:
        """Every site commits the round ``broadcast`` opened (None: it was skipped)."""
        ...


@dataclass(frozen=True)
class RoundReport:
    round: int
    included: tuple[int, ...]  # () if skipped
    clustering_iterations: int  # a site's losses never leave it: the report has none
    skipped: str | None = None  # why the round released nothing; None: it completed


def run_round(server: FederationServer, sites: Sites, round_index: int) -> RoundReport:
    """Run one round; commit it on both sides if it completes, or record it as skipped
    (nothing released; the next round starts from the last good state)."""
    broadcast = server.broadcast(round_index)
    fed = server.config.federation
    aggregate = ROUND_AGGREGATIONS[fed.alignment] if server.state.centroids is not None else aggregate_weights_only
    try:
        outcome = aggregate(broadcast, sites, fed)
    except (ThresholdError, NoUploads) as abort:
        sites.commit(broadcast, None)
        server.skip(round_index, str(abort))
        return RoundReport(round_index, (), 0, skipped=str(abort))
    sites.commit(broadcast, outcome)  # the sites' checkpoints first: the server's names a complete round
    server.commit(round_index, outcome)
    return RoundReport(round_index, outcome.included, outcome.clustering_iterations)


RoundAggregation = Callable[[RoundBroadcast, Sites, FederationConfig], RoundOutcome]


def weighted_mean(total: AggregateResult) -> np.ndarray:
    """FedAvg from two sums: sum_c n_c x_c / sum_c n_c, from the sum of [n_c x_c | n_c]."""
    return total.sum[:-1] / total.sum[-1]


def aggregate_weights_only(broadcast: RoundBroadcast, sites: Sites, fed: FederationConfig) -> RoundOutcome:
    """A model without prototypes (the baselines): the weights' one instance, under either alignment."""
    total = sites.train(broadcast, UploadRequest(broadcast.round_index, Upload.WEIGHTS))
    return RoundOutcome(weighted_mean(total), None, total.included, None, False, 0)


def aggregate_in_stages(broadcast: RoundBroadcast, sites: Sites, fed: FederationConfig) -> RoundOutcome:
    """``federation.alignment: loop``: one instance for the weights, then the prototypes'
    own: one for their average, or one per clustering iteration until it converges."""
    r, centroids = broadcast.round_index, _centroids(broadcast)
    weights = sites.train(broadcast, UploadRequest(r, Upload.WEIGHTS))
    shared = weighted_mean(weights)
    if fed.prototype_aggregation == "average":
        total = sites.aggregate(UploadRequest(r, Upload.PROTOTYPES), weights.included)
        return RoundOutcome(shared, weighted_mean(total).reshape(centroids.shape), total.included, None, True, 0)
    channel = ClusteringChannel(sites, r, weights.included)
    if fed.clustering == "kmeans":
        kmeans = kmeans_iterations(channel.kmeans, centroids, max_iter=fed.clustering_max_iter)
        return RoundOutcome(shared, kmeans.centroids, channel.included, kmeans.centroids, False, kmeans.n_iter)
    gmm = gmm_iterations(channel.gmm_spread, channel.gmm, centroids, max_iter=fed.clustering_max_iter, **GMM_SETTINGS)
    return RoundOutcome(shared, gmm.mixture.means, channel.included, gmm.mixture, False, gmm.n_iter)


# secure_gmm's defaults, which the in-process alignment always used.
GMM_SETTINGS = {"tol": 1e-3, "reg_covar": 1e-6, "min_responsibility": 1e-6}


class ClusteringChannel:
    """The clustering run's uploads, collected from the sites still in it: a site missing
    from one sum (it dropped out) is not asked again, and keeps its prototypes."""

    def __init__(self, sites: Sites, round_index: int, included: Sequence[int]) -> None:
        self.sites, self.round_index, self.included = sites, round_index, tuple(included)

    def _collect(self, request: UploadRequest) -> AggregateResult:
        total = self.sites.aggregate(request, self.included)
        self.included = total.included
        return total

    def kmeans(self, centroids: np.ndarray, iteration: int) -> AggregateResult:
        kind = Upload.KMEANS
        return self._collect(UploadRequest(self.round_index, kind, iteration, centroids=centroids))

    def gmm_spread(self, centroids: np.ndarray) -> AggregateResult:
        return self._collect(UploadRequest(self.round_index, Upload.GMM_SPREAD, centroids=centroids))

    def gmm(self, mixture: DiagonalGaussianMixture, iteration: int) -> AggregateResult:
        return self._collect(UploadRequest(self.round_index, Upload.GMM, iteration, mixture=mixture))


def aggregate_in_one_instance(broadcast: RoundBroadcast, sites: Sites, fed: FederationConfig) -> RoundOutcome:
    """``federation.alignment: single``: the whole round in one aggregation instance, each
    site's [n_c W_c | n_c P_c | n_c] (average) or [n_c W_c | n_c | one Lloyd step of its
    prototypes against P^g, a warm start]; each site in the sum matches locally."""
    r, centroids = broadcast.round_index, _centroids(broadcast)
    n_weights = len(broadcast.shared)
    if fed.prototype_aggregation == "average":
        total = sites.train(broadcast, UploadRequest(r, Upload.WEIGHTS_AND_PROTOTYPES))
        mean = weighted_mean(total)
        prototypes = mean[n_weights:].reshape(centroids.shape)
        return RoundOutcome(mean[:n_weights], prototypes, total.included, None, True, 0)
    total = sites.train(broadcast, UploadRequest(r, Upload.WEIGHTS_AND_KMEANS, centroids=centroids))
    weighted_sum, total_weight = total.sum[:n_weights], total.sum[n_weights]
    statistics = AggregateResult(sum=total.sum[n_weights + 1 :], included=total.included)
    step = kmeans_server_step(KMeansState(centroids=centroids, inertia=np.nan, converged=False), statistics)
    return RoundOutcome(weighted_sum / total_weight, step.centroids, total.included, step.centroids, False, 1)


def _centroids(broadcast: RoundBroadcast) -> np.ndarray:
    if broadcast.centroids is None:
        raise ValueError("a prototype step needs the server's centroids; this model has no prototypes")
    return broadcast.centroids


ROUND_AGGREGATIONS: dict[str, RoundAggregation] = {"loop": aggregate_in_stages, "single": aggregate_in_one_instance}
