"""The two parties of a federated round, each the only owner of its state, and the messages
between them.

``ServerParty``, the server's own state: ``rounds_done``, the shared encoder and policy
weights W^g and the centroids P^g (the last alignment's, or the averaged prototypes). It
is built from sums only. The server's view (``server_view/``) and its ledger entries
(``round``, ``secagg_instance``, ``plaintext_instance``) are its records too.

``SiteParty``, one per client (a hospital): its trajectories and prototypes (its
``Client``), its FedAvg weight n_c, its local trainer (plain, or DP-SGD with the privacy
accountant), its workspace model, and after the last round its projection. Its ledger
entries are ``dp_round`` and ``projection``. Nothing of it reaches the server but what it
puts into an aggregation instance, which reveals only the sum.

The aggregator (``privacy.aggregation.SumAggregator``) is the only channel from the sites
to the server. One round, in the form ``federation.alignment: single`` gives it (one
aggregation instance, the form a deployment uses, where each instance costs seconds):

1. server -> every site: ``RoundBroadcast`` (the round, W^g, P^g);
2. each site: ``local_update`` from W^g and its own prototypes, then its one upload
   [n_c W_c | n_c | statistics of its prototypes against P^g] (``upload_weights_and_kmeans``;
   for ``prototype_aggregation: average``, [n_c W_c | n_c P_c | n_c]); masked under secure
   aggregation;
3. aggregator -> server: the sum and who is in it; the server divides, takes the K-means
   server step, and commits W^g, P^g;
4. server -> every site: ``RoundOutcome`` (new W^g, P^g, who is in the sum); each site in
   the clustering sum matches its prototypes to P^g locally (``end_round``).

``federation.alignment: loop`` has the same broadcast and outcome with more instances in
between: the weights' ([n_c W_c | n_c]), then the averaged prototypes' ([n_c P_c | n_c]) or
one per clustering iteration (the current centroids or mixture broadcast, each site's
statistics uploaded, by its own ``privacy.clustering`` client).

In the simulation both parties still live in one process and share what follows, which a
deployment gives each party separately: the run's one ledger and directory
(``fedskill.recording.RunRecorder``; the checkpoints are already split, the server's in
``checkpoints/`` and each site's in its own directory, ``fedskill.train.save_checkpoint``),
the secure aggregator holding every site's identity key (``privacy.secagg.SecureAggregator``),
and one workspace model for all sites (a scratch module, overwritten in full with W^g and
the site's prototypes before every use, so sharing it changes no result).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, TypeVar

import numpy as np

from fedskill.client import Client, LocalUpdate
from fedskill.dp_client import PrivateTrainer
from fedskill.model import ImitationModel
from privacy.clustering.protocol import ClusteringClient, MatchRule, pack

LocalTrainer = Callable[[ImitationModel, np.ndarray, int, Callable[[float], None]], LocalUpdate | None]
"""(workspace model, W^g, round, on_step) -> the site's update, or None: nothing to send
(a DP site whose budget would be exceeded)."""

ClusteringT = TypeVar("ClusteringT", bound=ClusteringClient[Any])


@dataclass(frozen=True)
class RoundBroadcast:
    """Server -> every site at the start of a round."""

    round_index: int  # from 0
    shared: np.ndarray  # W^g
    centroids: np.ndarray | None  # P^g; None: the model has no prototypes


@dataclass(frozen=True)
class RoundOutcome:
    """Server -> every site once a round's aggregation instances completed."""

    shared: np.ndarray  # the new W^g
    centroids: np.ndarray | None  # (K, h): the server's new P^g; None: the model has no prototypes
    included: tuple[int, ...]  # sites in the last instance's sum
    # What the sites of a clustering run match their prototypes to: the final centroids
    # (K-means) or mixture (GMM); None: no clustering run this round.
    match_to: Any
    broadcast_prototypes: bool  # average: every site takes ``centroids`` as its prototypes
    clustering_iterations: int  # aggregation instances spent on clustering


@dataclass
class ServerParty:
    rounds_done: int
    shared: np.ndarray  # flat encoder + policy weights W^g
    centroids: np.ndarray | None  # (K, h): last alignment's centroids, or the averaged prototypes; None: no prototypes

    def broadcast(self, round_index: int) -> RoundBroadcast:
        return RoundBroadcast(round_index, self.shared, self.centroids)

    def commit(self, round_index: int, outcome: RoundOutcome) -> None:
        self.shared, self.centroids, self.rounds_done = outcome.shared, outcome.centroids, round_index + 1


@dataclass(eq=False)
class SiteParty:
    """One site's state and its side of a round. Between ``local_update`` and ``end_round``
    it holds the round's update and its clustering client; neither leaves it."""

    client: Client
    trainer: LocalTrainer
    workspace: ImitationModel
    private: PrivateTrainer | None = None  # the DP trainer behind ``trainer`` (its accountant); None: not private
    _update: LocalUpdate | None = field(default=None, init=False, repr=False)
    _clustering: ClusteringClient[Any] | None = field(default=None, init=False, repr=False)

    @property
    def id(self) -> int:
        return self.client.id

    def local_update(self, broadcast: RoundBroadcast, on_step: Callable[[float], None]) -> bool:
        """LocalUpdate from the broadcast W^g and this site's own prototypes; False: the
        site has nothing to upload this round."""
        self._update = self.trainer(self.workspace, broadcast.shared, broadcast.round_index, on_step)
        self._clustering = None
        return self._update is not None

    @property
    def update(self) -> LocalUpdate:
        """This round's update, after a ``local_update`` that returned True; it stays at the site."""
        return self._trained()

    def _trained(self) -> LocalUpdate:
        if self._update is None:
            raise ValueError(f"site {self.id} has no update to upload this round")
        return self._update

    def _trained_prototypes(self) -> np.ndarray:
        prototypes = self._trained().prototypes
        if prototypes is None:
            raise ValueError(f"site {self.id}'s model has no prototypes to upload")
        return prototypes

    def _weighted(self, vector: np.ndarray) -> np.ndarray:
        """[n_c x | n_c]: what FedAvg's two sums need from this site."""
        n_c = self.client.fedavg_weight
        return np.append(n_c * vector, n_c)

    def upload_weights(self) -> np.ndarray:
        return self._weighted(self._trained().shared)

    def upload_prototypes(self) -> np.ndarray:
        return self._weighted(self._trained_prototypes().ravel())

    def upload_weights_and_prototypes(self) -> np.ndarray:
        return self._weighted(np.concatenate([self._trained().shared, self._trained_prototypes().ravel()]))

    def join_clustering(
        self, kind: Callable[[int, np.ndarray, MatchRule], ClusteringT], match_rule: MatchRule
    ) -> ClusteringT:
        """This site's side of the round's clustering run (``kind``: ``KMeansClient`` or
        ``GaussianMixtureClient``), on its updated prototypes; it stays with the site."""
        clustering = kind(self.id, self._trained_prototypes(), match_rule)
        self._clustering = clustering
        return clustering

    def upload_weights_and_kmeans(self, centroids: np.ndarray) -> np.ndarray:
        """[n_c W_c | n_c | one Lloyd step's statistics against ``centroids``], after
        ``join_clustering(KMeansClient, ...)``."""
        if self._clustering is None:
            raise ValueError(f"site {self.id} has not joined the round's clustering")
        n_c = self.client.fedavg_weight
        return pack(n_c * self._trained().shared, n_c, self._clustering.upload(centroids))

    def leave_clustering_unless_in(self, included: tuple[int, ...]) -> None:
        """This site's statistics are missing from the clustering's sum (it dropped out): it
        leaves the run, and keeps its pre-round prototypes at ``end_round``."""
        if self._clustering is not None and self.id not in included:
            self._clustering.drop_out()

    def restore_update(self, update: LocalUpdate) -> None:
        """Take back this round's update, saved at the site between two processes of a
        deployment, so that the round can be committed as if it had never left memory."""
        self._update, self._clustering = update, None

    def end_round(self, outcome: RoundOutcome) -> None:
        """Commit the round: take the averaged prototypes, or match its own to the final
        clusters if its statistics were in the clustering's sum; otherwise keep the
        pre-round prototypes (it dropped out, or had nothing to upload)."""
        if outcome.broadcast_prototypes and outcome.centroids is not None:
            self.client.prototypes = outcome.centroids.copy()
        elif self._clustering is not None and self._clustering.active:
            self.client.prototypes = self._clustering.match(outcome.match_to)
        self._update, self._clustering = None, None
