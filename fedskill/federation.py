"""One federated round of FedSkill, end to end (paper Algorithm 1).

    server  --W-->  clients                 (their own prototypes never left them)
    clients: LocalUpdate (E epochs)
    clients --n_c * W_c, n_c-->  aggregator  --sums-->  server: W = sum / sum
    prototypes, either
      cluster: K-means / GMM on summed per-cluster statistics, then each client matches
               its own prototypes to its own clusters' centroids, locally;
      average: averaged like W (the paper's FedSkill_Avg / FedSkill_Prox);
      none for a model kind without prototypes (the baselines bc and convbc).

That is ``federation.alignment: loop``, with one aggregation instance per stage (and per
clustering iteration). ``single`` packs the weights and one warm-started K-means step (or
the averaged prototypes) into the round's only instance, for deployments where each
instance costs seconds.

Every upload goes through a ``SumAggregator``: the plaintext one is the paper's reference,
the secure one reveals only sums. The round code is the same for both. The server and each
site are separate parties (``fedskill.parties``): the round hands the server's broadcast
to the sites, their uploads to the aggregator, and the outcome back to both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from fedskill.config import Config, FederationConfig
from fedskill.parties import RoundOutcome, ServerParty, SiteParty
from privacy.aggregation import AggregateResult, SumAggregator
from privacy.clustering import GaussianMixtureClient, KMeansClient, secure_gmm, secure_kmeans
from privacy.clustering.kmeans import KMeansState, kmeans_server_step
from privacy.clustering.protocol import MatchRule, start_run


class NoUploads(Exception):
    """No site had anything to upload this round; the round is skipped."""


@dataclass(frozen=True)
class RoundReport:
    round: int
    included: tuple[int, ...]
    clustering_iterations: int  # a site's losses never leave it: the report has none


@dataclass(frozen=True)
class Alignment:
    centroids: np.ndarray  # (K, h), the next round's warm start
    match_to: Any  # what the sites match their prototypes to, locally: the centroids, or the mixture
    iterations: int


def align_kmeans(
    centroids: np.ndarray,
    sites: Sequence[SiteParty],
    match_rule: MatchRule,
    aggregator: SumAggregator,
    max_iter: int,
    purpose: str,
) -> Alignment:
    clients = [site.join_clustering(KMeansClient, match_rule) for site in sites]
    result = secure_kmeans(clients, aggregator, centroids, max_iter=max_iter, purpose=purpose)
    return Alignment(result.centroids, result.centroids, result.n_iter)


def align_gmm(
    centroids: np.ndarray,
    sites: Sequence[SiteParty],
    match_rule: MatchRule,
    aggregator: SumAggregator,
    max_iter: int,
    purpose: str,
) -> Alignment:
    clients = [site.join_clustering(GaussianMixtureClient, match_rule) for site in sites]
    result = secure_gmm(clients, aggregator, centroids, max_iter=max_iter, purpose=purpose)
    return Alignment(result.mixture.means, result.mixture, result.n_iter)


ALIGNMENTS = {"kmeans": align_kmeans, "gmm": align_gmm}


def weighted_mean(
    aggregator: SumAggregator, uploads: Mapping[int, np.ndarray], purpose: str
) -> tuple[np.ndarray, tuple[int, ...]]:
    """FedAvg from two sums, sum_c n_c x_c and sum_c n_c, in one aggregation instance of the
    sites' [n_c x_c | n_c] uploads."""
    result = aggregator.aggregate(uploads, purpose=purpose)
    return result.sum[:-1] / result.sum[-1], result.included


RoundAggregation = Callable[[ServerParty, Sequence[SiteParty], FederationConfig, SumAggregator, str], RoundOutcome]
"""(server, the sites with an update, settings, aggregator, round label) -> outcome."""


def server_centroids(server: ServerParty) -> np.ndarray:
    """The server's centroids, for a model with prototypes."""
    if server.centroids is None:
        raise ValueError("a prototype step needs the server's centroids; this model has no prototypes")
    return server.centroids


def aggregate_weights_only(
    server: ServerParty, sites: Sequence[SiteParty], fed: FederationConfig, aggregator: SumAggregator, label: str
) -> RoundOutcome:
    """A model without prototypes (the baselines bc and convbc): the round is the weights'
    one instance, under either ``federation.alignment``."""
    shared, included = weighted_mean(aggregator, {s.id: s.upload_weights() for s in sites}, f"{label}/weights")
    return RoundOutcome(shared, None, included, None, False, 0)


def aggregate_in_stages(
    server: ServerParty, sites: Sequence[SiteParty], fed: FederationConfig, aggregator: SumAggregator, label: str
) -> RoundOutcome:
    """``federation.alignment: loop``: one instance for the weights, then the prototypes'
    own: one for their average, or one per clustering iteration until it converges."""
    centroids = server_centroids(server)
    # Server: W^g <- weighted mean of the sites' weights, from masked sums only.
    shared, included = weighted_mean(aggregator, {s.id: s.upload_weights() for s in sites}, f"{label}/weights")
    in_sum = [site for site in sites if site.id in included]

    # Prototypes: aligned by clustering on summed statistics, or averaged.
    if fed.prototype_aggregation == "average":
        mean, included = weighted_mean(aggregator, {s.id: s.upload_prototypes() for s in in_sum}, f"{label}/prototypes")
        return RoundOutcome(shared, mean.reshape(centroids.shape), included, None, True, 0)
    alignment = ALIGNMENTS[fed.clustering](
        centroids, in_sum, fed.match, aggregator, fed.clustering_max_iter, f"{label}/{fed.clustering}"
    )
    return RoundOutcome(shared, alignment.centroids, included, alignment.match_to, False, alignment.iterations)


# The single instance's purpose, by what the prototypes contribute to it (None: no prototypes).
SINGLE_PURPOSES = {"average": "weights+prototypes", "cluster": "weights+kmeans", None: "weights"}


def single_purpose(fed: FederationConfig, has_prototypes: bool) -> str:
    """What a single-instance round's aggregation is for, as its purpose names it."""
    return SINGLE_PURPOSES[fed.prototype_aggregation if has_prototypes else None]


def join_single_round(site: SiteParty, fed: FederationConfig, centroids: np.ndarray | None) -> None:
    """With K-means (``prototype_aggregation: cluster``), the site joins the round's one-step
    run on its updated prototypes; the run stays with it until it matches
    (``SiteParty.end_round``)."""
    if centroids is not None and fed.prototype_aggregation == "cluster":
        start_run([site.join_clustering(KMeansClient, fed.match)], dim=centroids.shape[1])


def single_round_upload(site: SiteParty, fed: FederationConfig, centroids: np.ndarray | None) -> np.ndarray:
    """A site's side of a single-instance round, after its ``local_update``: its one upload.

    [n_c W_c | n_c] for a model without prototypes (``centroids`` None); [n_c W_c | n_c P_c |
    n_c] for ``prototype_aggregation: average``; otherwise [n_c W_c | n_c | the statistics of
    one Lloyd step of its updated prototypes against ``centroids``, the server's P^g broadcast
    at the start of the round (a warm start)]."""
    join_single_round(site, fed, centroids)
    if centroids is None:
        return site.upload_weights()
    if fed.prototype_aggregation == "average":
        return site.upload_weights_and_prototypes()
    return site.upload_weights_and_kmeans(centroids)


def single_round_outcome(
    fed: FederationConfig, shared: np.ndarray, centroids: np.ndarray | None, included: tuple[int, ...]
) -> RoundOutcome:
    """The outcome of a single-instance round with these new W^g and P^g: what the server
    commits and what each site needs to commit its side (a site rebuilds it from the
    server's message)."""
    if centroids is None:
        return RoundOutcome(shared, None, included, None, False, 0)
    if fed.prototype_aggregation == "average":
        return RoundOutcome(shared, centroids, included, None, True, 0)
    return RoundOutcome(shared, centroids, included, centroids, False, 1)


def finish_single_round(server: ServerParty, fed: FederationConfig, aggregate: AggregateResult) -> RoundOutcome:
    """The server's side of a single-instance round, from the sum of the sites'
    ``single_round_upload`` vectors: divide the sums, and for K-means take the server step
    (empty clusters re-placed from the sums)."""
    n_weights = len(server.shared)
    if server.centroids is None:
        return single_round_outcome(fed, aggregate.sum[:-1] / aggregate.sum[-1], None, aggregate.included)
    centroids = server.centroids
    if fed.prototype_aggregation == "average":
        mean = aggregate.sum[:-1] / aggregate.sum[-1]
        prototypes = mean[n_weights:].reshape(centroids.shape)
        return single_round_outcome(fed, mean[:n_weights], prototypes, aggregate.included)
    weighted_sum, total_weight = aggregate.sum[:n_weights], aggregate.sum[n_weights]
    statistics = AggregateResult(sum=aggregate.sum[n_weights + 1 :], included=aggregate.included)
    step = kmeans_server_step(KMeansState(centroids=centroids, inertia=math.nan, converged=False), statistics)
    return single_round_outcome(fed, weighted_sum / total_weight, step.centroids, aggregate.included)


def aggregate_in_one_instance(
    server: ServerParty, sites: Sequence[SiteParty], fed: FederationConfig, aggregator: SumAggregator, label: str
) -> RoundOutcome:
    """``federation.alignment: single``: the whole round in one aggregation instance.

    Each site uploads its ``single_round_upload`` in one masked vector; the server finishes
    the round from the sum (``finish_single_round``); each site in the sum matches locally
    to the new centroids. A deployment calls the same two functions on either side of its
    network (``fedskill.deploy.train_app``)."""
    centroids = server_centroids(server)
    uploads = {site.id: single_round_upload(site, fed, centroids) for site in sites}
    aggregate = aggregator.aggregate(uploads, purpose=f"{label}/{single_purpose(fed, True)}")
    for site in sites:
        site.leave_clustering_unless_in(aggregate.included)
    return finish_single_round(server, fed, aggregate)


ROUND_AGGREGATIONS: dict[str, RoundAggregation] = {"loop": aggregate_in_stages, "single": aggregate_in_one_instance}


def federated_round(
    round_index: int,
    server: ServerParty,
    sites: Sequence[SiteParty],
    config: Config,
    aggregator: SumAggregator,
    on_step: Callable[[float], None] = lambda loss: None,
) -> RoundReport:
    """Run one round and commit it to ``server`` and ``sites`` only if it completes.

    The aggregator is the only channel from the sites to the server (``fedskill.parties``).
    If an aggregation aborts (too few survivors), the exception propagates before
    anything is committed, so the next round starts from the last good state. A site
    whose upload is missing from a sum (it dropped out) keeps its pre-round prototypes.
    """
    label = f"round{round_index + 1}"  # purposes name the round as the ledger numbers it, from 1

    # Sites: LocalUpdate, starting from the broadcast W^g and their own prototypes.
    broadcast = server.broadcast(round_index)
    trained = [site for site in sites if site.local_update(broadcast, on_step)]
    if not trained:
        raise NoUploads("no client had an update to upload")

    # A model without prototypes (the server has no centroids) has no prototype step.
    fed = config.federation
    aggregate = ROUND_AGGREGATIONS[fed.alignment] if server.centroids is not None else aggregate_weights_only
    outcome = aggregate(server, trained, fed, aggregator, label)

    # Commit, on both sides.
    server.commit(round_index, outcome)
    for site in sites:
        site.end_round(outcome)
    return RoundReport(
        round=round_index,
        included=outcome.included,
        clustering_iterations=outcome.clustering_iterations,
    )
