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
the secure one reveals only sums. The round code is the same for both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np

from fedskill.client import Client, LocalUpdate
from fedskill.config import Config, FederationConfig
from fedskill.model import ImitationModel
from privacy.aggregation import AggregateResult, SumAggregator
from privacy.clustering import GaussianMixtureClient, KMeansClient, secure_gmm, secure_kmeans
from privacy.clustering.kmeans import KMeansState, kmeans_server_step
from privacy.clustering.protocol import aggregate_round, pack, start_run


@dataclass
class ServerState:
    rounds_done: int
    shared: np.ndarray  # flat encoder + policy weights W^g
    centroids: np.ndarray | None  # (K, h): last alignment's centroids, or the averaged prototypes; None: no prototypes


LocalTrainer = Callable[[ImitationModel, np.ndarray, int, Callable[[float], None]], LocalUpdate | None]
"""(workspace model, W^g, round, on_step) -> the client's update, or None: nothing to send
(a DP client whose budget would be exceeded)."""


class NoUploads(Exception):
    """No client had anything to upload this round; the round is skipped."""


@dataclass(frozen=True)
class RoundReport:
    round: int
    included: tuple[int, ...]
    clustering_iterations: int  # a client's losses never leave it: the report has none


@dataclass(frozen=True)
class Alignment:
    centroids: np.ndarray  # (K, h), the next round's warm start
    matched: dict[int, np.ndarray]  # client id -> its prototypes after the local match
    iterations: int


def align_kmeans(centroids, prototypes, match_rule, aggregator, max_iter, purpose) -> Alignment:
    clients = [KMeansClient(c, p, match_rule) for c, p in prototypes.items()]
    result = secure_kmeans(clients, aggregator, centroids, max_iter=max_iter, purpose=purpose)
    # Match runs on each client; memberships stay in its KMeansClient.
    matched = {c.client_id: c.match(result.centroids) for c in clients if c.client_id in result.included}
    return Alignment(result.centroids, matched, result.n_iter)


def align_gmm(centroids, prototypes, match_rule, aggregator, max_iter, purpose) -> Alignment:
    clients = [GaussianMixtureClient(c, p, match_rule) for c, p in prototypes.items()]
    result = secure_gmm(clients, aggregator, centroids, max_iter=max_iter, purpose=purpose)
    matched = {c.client_id: c.match(result.mixture) for c in clients if c.client_id in result.included}
    return Alignment(result.mixture.means, matched, result.n_iter)


ALIGNMENTS = {"kmeans": align_kmeans, "gmm": align_gmm}


def weighted_mean(
    aggregator: SumAggregator, vectors: Mapping[int, np.ndarray], weights: Mapping[int, float], purpose: str
) -> tuple[np.ndarray, tuple[int, ...]]:
    """FedAvg from two sums: sum_c n_c x_c and sum_c n_c, in one aggregation instance."""
    uploads = {c: np.append(weights[c] * vectors[c], weights[c]) for c in vectors}
    result = aggregator.aggregate(uploads, purpose=purpose)
    return result.sum[:-1] / result.sum[-1], result.included


@dataclass(frozen=True)
class RoundOutcome:
    """What a round's aggregation instances give the server and the clients."""

    shared: np.ndarray  # the new W^g
    centroids: np.ndarray | None  # (K, h): the server's new P^g; None: the model has no prototypes
    included: tuple[int, ...]  # clients in the last instance's sum
    matched: dict[int, np.ndarray]  # client id -> its prototypes after the local match
    broadcast_prototypes: bool  # average: every client takes ``centroids`` as its prototypes
    clustering_iterations: int  # aggregation instances spent on clustering


RoundAggregation = Callable[
    [ServerState, Mapping[int, LocalUpdate], Mapping[int, float], FederationConfig, SumAggregator, str], RoundOutcome
]
"""(server, clients' updates, FedAvg weights, settings, aggregator, round label) -> outcome."""


def prototype_inputs(
    server: ServerState, updates: Mapping[int, LocalUpdate]
) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """The clients' updated prototypes and the server's centroids, for a model with prototypes."""
    if server.centroids is None:
        raise ValueError("a prototype step needs the server's centroids; this model has no prototypes")
    return {c: u.prototypes for c, u in updates.items() if u.prototypes is not None}, server.centroids


def aggregate_weights_only(
    server: ServerState,
    updates: Mapping[int, LocalUpdate],
    weights: Mapping[int, float],
    fed: FederationConfig,
    aggregator: SumAggregator,
    label: str,
) -> RoundOutcome:
    """A model without prototypes (the baselines bc and convbc): the round is the weights'
    one instance, under either ``federation.alignment``."""
    shared, included = weighted_mean(aggregator, {c: u.shared for c, u in updates.items()}, weights, f"{label}/weights")
    return RoundOutcome(shared, None, included, {}, False, 0)


def aggregate_in_stages(
    server: ServerState,
    updates: Mapping[int, LocalUpdate],
    weights: Mapping[int, float],
    fed: FederationConfig,
    aggregator: SumAggregator,
    label: str,
) -> RoundOutcome:
    """``federation.alignment: loop``: one instance for the weights, then the prototypes'
    own: one for their average, or one per clustering iteration until it converges."""
    prototypes, centroids = prototype_inputs(server, updates)
    # Server: W^g <- weighted mean of the clients' weights, from masked sums only.
    shared, included = weighted_mean(aggregator, {c: u.shared for c, u in updates.items()}, weights, f"{label}/weights")

    # Prototypes: aligned by clustering on summed statistics, or averaged.
    if fed.prototype_aggregation == "average":
        mean, included = weighted_mean(
            aggregator,
            {c: prototypes[c].ravel() for c in included},
            weights,
            f"{label}/prototypes",
        )
        return RoundOutcome(shared, mean.reshape(centroids.shape), included, {}, True, 0)
    alignment = ALIGNMENTS[fed.clustering](
        centroids,
        {c: prototypes[c] for c in included},
        fed.match,
        aggregator,
        fed.clustering_max_iter,
        f"{label}/{fed.clustering}",
    )
    return RoundOutcome(shared, alignment.centroids, included, alignment.matched, False, alignment.iterations)


def aggregate_in_one_instance(
    server: ServerState,
    updates: Mapping[int, LocalUpdate],
    weights: Mapping[int, float],
    fed: FederationConfig,
    aggregator: SumAggregator,
    label: str,
) -> RoundOutcome:
    """``federation.alignment: single``: the whole round in one aggregation instance.

    Each client uploads [n_c W_c | n_c | its prototypes' statistics] in one masked vector:
    for average, n_c P_c; for K-means, the statistics of one Lloyd step against the
    centroids broadcast at the start of the round (the previous round's: a warm start),
    computed on its prototypes after its local update, exactly as in the loop's first
    iteration. The server divides the sums, then runs the K-means server step (empty
    clusters re-placed from the sums); each client matches locally to the new centroids.
    """
    prototypes, centroids = prototype_inputs(server, updates)
    n_weights = len(server.shared)
    if fed.prototype_aggregation == "average":
        vectors = {c: np.concatenate([u.shared, prototypes[c].ravel()]) for c, u in updates.items()}
        mean, included = weighted_mean(aggregator, vectors, weights, f"{label}/weights+prototypes")
        return RoundOutcome(mean[:n_weights], mean[n_weights:].reshape(centroids.shape), included, {}, True, 0)

    clients = [KMeansClient(c, p, fed.match) for c, p in prototypes.items()]
    start_run(clients, dim=centroids.shape[1])

    def upload(client: KMeansClient) -> np.ndarray:
        n_c = weights[client.client_id]
        return pack(n_c * updates[client.client_id].shared, n_c, client.upload(centroids))

    aggregate = aggregate_round(clients, aggregator, upload, purpose=f"{label}/weights+kmeans")
    weighted_sum, total_weight = aggregate.sum[:n_weights], aggregate.sum[n_weights]
    statistics = AggregateResult(sum=aggregate.sum[n_weights + 1 :], included=aggregate.included)
    step = kmeans_server_step(KMeansState(centroids=centroids, inertia=math.nan, converged=False), statistics)
    # Match runs on each client; memberships stay in its KMeansClient.
    matched = {c.client_id: c.match(step.centroids) for c in clients if c.active}
    return RoundOutcome(weighted_sum / total_weight, step.centroids, aggregate.included, matched, False, 1)


ROUND_AGGREGATIONS: dict[str, RoundAggregation] = {"loop": aggregate_in_stages, "single": aggregate_in_one_instance}


def federated_round(
    round_index: int,
    server: ServerState,
    clients: list[Client],
    trainers: Mapping[int, LocalTrainer],
    model: ImitationModel,
    config: Config,
    aggregator: SumAggregator,
    on_step: Callable[[float], None] = lambda loss: None,
) -> RoundReport:
    """Run one round and commit it to ``server`` and ``clients`` only if it completes.

    If an aggregation aborts (too few survivors), the exception propagates before
    anything is committed, so the next round starts from the last good state. A client
    whose upload is missing from a sum (it dropped out) keeps its pre-round prototypes.
    """
    fed = config.federation
    weights = {c.id: c.fedavg_weight for c in clients}
    label = f"round{round_index + 1}"  # purposes name the round as the ledger numbers it, from 1

    # Clients: LocalUpdate, starting from the broadcast W^g and their own prototypes.
    updates = {}
    for client in clients:
        update = trainers[client.id](model, server.shared, round_index, on_step)
        if update is not None:
            updates[client.id] = update
    if not updates:
        raise NoUploads("no client had an update to upload")

    # A model without prototypes has no prototype step.
    aggregate = ROUND_AGGREGATIONS[fed.alignment] if model.has_prototypes else aggregate_weights_only
    outcome = aggregate(server, updates, weights, fed, aggregator, label)

    # Commit.
    server.shared, server.centroids, server.rounds_done = outcome.shared, outcome.centroids, round_index + 1
    for client in clients:
        if outcome.broadcast_prototypes and outcome.centroids is not None:
            client.prototypes = outcome.centroids.copy()
        else:
            client.prototypes = outcome.matched.get(client.id, client.prototypes)
    return RoundReport(
        round=round_index,
        included=outcome.included,
        clustering_iterations=outcome.clustering_iterations,
    )
