"""One federated round of FedSkill, end to end (paper Algorithm 1).

    server  --W-->  clients                 (their own prototypes never left them)
    clients: LocalUpdate (E epochs)
    clients --n_c * W_c, n_c-->  aggregator  --sums-->  server: W = sum / sum
    prototypes, either
      cluster: K-means / GMM on summed per-cluster statistics, then each client matches
               its own prototypes to its own clusters' centroids, locally;
      average: averaged like W (the paper's FedSkill_Avg / FedSkill_Prox);
      none for a model kind without prototypes (the baselines bc and convbc).

Every upload goes through a ``SumAggregator``: the plaintext one is the paper's reference,
the secure one reveals only sums. The round code is the same for both.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np

from fedskill.client import Client, LocalUpdate
from fedskill.config import Config
from fedskill.model import ImitationModel
from privacy.aggregation import SumAggregator
from privacy.clustering import GaussianMixtureClient, KMeansClient, secure_gmm, secure_kmeans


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

    # Server: W^g <- weighted mean of the clients' weights, from masked sums only.
    shared, included = weighted_mean(aggregator, {c: u.shared for c, u in updates.items()}, weights, f"{label}/weights")

    # Prototypes: aligned by clustering on summed statistics, or averaged; a model without
    # prototypes has no prototype step.
    prototypes = {c: u.prototypes for c, u in updates.items() if u.prototypes is not None}
    if not model.has_prototypes:
        centroids, new_prototypes, iterations = None, {}, 0
    elif fed.prototype_aggregation == "average":
        mean, included = weighted_mean(
            aggregator,
            {c: prototypes[c].ravel() for c in included},
            weights,
            f"{label}/prototypes",
        )
        centroids = mean.reshape(config.model.prototypes, -1)  # the k averaged prototypes
        new_prototypes = {c.id: centroids.copy() for c in clients}  # a public broadcast
        iterations = 0
    else:
        alignment = ALIGNMENTS[fed.clustering](
            server.centroids,
            {c: prototypes[c] for c in included},
            fed.match,
            aggregator,
            fed.clustering_max_iter,
            f"{label}/{fed.clustering}",
        )
        centroids, new_prototypes, iterations = alignment.centroids, alignment.matched, alignment.iterations

    # Commit.
    server.shared, server.centroids, server.rounds_done = shared, centroids, round_index + 1
    for client in clients:
        client.prototypes = new_prototypes.get(client.id, client.prototypes)
    return RoundReport(
        round=round_index,
        included=included,
        clustering_iterations=iterations,
    )
