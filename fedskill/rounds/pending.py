"""A site's round in progress, between its local update and the round's outcome.

It lives only in the site's own directory (``PENDING_FILE``, plain ``.npz``, never
pickle), in every engine: the simulation keeps its sites in one process, the Flower
engine starts a fresh process per message, and both read and write this file the same
way. It holds the site's update (W_c, P_c) and its clustering client's state; nothing
of it leaves the site but what an upload puts into an aggregation instance.

Uploads need numpy only, so that a deployment's protocol stages never import torch.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from fedskill.rounds.messages import STARTS_CLUSTERING, RoundOutcome, Upload, UploadRequest
from fedskill.updates import LocalUpdate
from privacy.clustering import GaussianMixtureClient, KMeansClient, MatchRule
from privacy.clustering.protocol import ClusteringClient, pack

PENDING_FILE = "pending.npz"
CLUSTERING_CLIENTS: dict[str, type[ClusteringClient]] = {"kmeans": KMeansClient, "gmm": GaussianMixtureClient}


class PendingRoundError(ValueError):
    """A request this site cannot answer from its round in progress (none, another round, a
    clustering step it has not started); it uploads nothing."""


@dataclass(frozen=True)
class PendingRound:
    round_index: int
    site: int
    fedavg_weight: float  # n_c: the number of training trajectories, or a DP site's public size
    match_rule: MatchRule
    update: LocalUpdate | None  # None: the site trained nothing this round (its DP budget is spent)
    clustering: str = ""  # "kmeans" or "gmm" once the site joined the round's clustering run
    assignment: np.ndarray | None = None  # its K-means memberships of the last iteration

    def _trained(self) -> LocalUpdate:
        if self.update is None:
            raise PendingRoundError(f"site {self.site} has no update to upload in round {self.round_index + 1}")
        return self.update

    def _prototypes(self) -> np.ndarray:
        prototypes = self._trained().prototypes
        if prototypes is None:
            raise PendingRoundError(f"site {self.site}'s model has no prototypes to upload")
        return prototypes

    def _weighted(self, vector: np.ndarray) -> np.ndarray:
        """[n_c x | n_c]: what FedAvg's two sums need from this site."""
        return np.append(self.fedavg_weight * vector, self.fedavg_weight)

    def clustering_client(self, kind: str) -> ClusteringClient:
        """The site's client of the round's clustering run, as far as it has gone."""
        client = CLUSTERING_CLIENTS[kind](self.site, self._prototypes(), self.match_rule)
        client.assignment = self.assignment
        return client

    def upload(self, request: UploadRequest) -> tuple[np.ndarray, PendingRound]:
        """This site's vector for ``request``, and the pending round after it (a clustering
        step moves its memberships on)."""
        if request.round_index != self.round_index:
            raise PendingRoundError(
                f"site {self.site} is in round {self.round_index + 1}; refusing an upload for round "
                f"{request.round_index + 1}"
            )
        kind = request.kind
        if kind is Upload.WEIGHTS:
            return self._weighted(self._trained().shared), self
        if kind is Upload.PROTOTYPES:
            return self._weighted(self._prototypes().ravel()), self
        if kind is Upload.WEIGHTS_AND_PROTOTYPES:
            return self._weighted(np.concatenate([self._trained().shared, self._prototypes().ravel()])), self
        starting = STARTS_CLUSTERING.get(kind) or ("kmeans" if kind is Upload.KMEANS and request.iteration == 1 else "")
        clustering = starting or self.clustering
        if not clustering or (not starting and clustering != kind.value):
            raise PendingRoundError(f"site {self.site} has not started the clustering run {request.purpose} continues")
        client = self.clustering_client(clustering)
        if starting:
            client.begin_run()
        if kind is Upload.GMM_SPREAD:
            vector = client.spread_upload(_given(request.centroids, request))  # type: ignore[attr-defined]
        elif kind is Upload.GMM:
            vector = client.upload(_given(request.mixture, request))
        else:
            vector = client.upload(_given(request.centroids, request))
        if kind is Upload.WEIGHTS_AND_KMEANS:
            vector = pack(self.fedavg_weight * self._trained().shared, self.fedavg_weight, vector)
        return vector, replace(self, clustering=clustering, assignment=client.assignment)


def prototypes_after(
    outcome: RoundOutcome | None, pending: PendingRound | None, current: np.ndarray | None
) -> np.ndarray | None:
    """A site's prototypes after a round (``outcome`` None: it was skipped; ``pending``
    None: the site has nothing of that round in progress): the averaged ones, which reach
    every site; its own matched to the final clusters if its statistics were in every sum
    of the clustering run; otherwise its pre-round ``current`` ones (it dropped out, or had
    nothing to upload)."""
    if outcome is None:
        return current
    if outcome.broadcast_prototypes and outcome.centroids is not None:
        return outcome.centroids.copy()
    if pending is not None and pending.clustering and pending.site in outcome.included and outcome.match_to is not None:
        return pending.clustering_client(pending.clustering).match(outcome.match_to)
    return current


def _given(value, request: UploadRequest):
    if value is None:
        raise PendingRoundError(f"the request for {request.purpose} carries nothing to compute it from")
    return value


def save_pending(directory: Path, pending: PendingRound) -> None:
    arrays: dict[str, np.ndarray] = {
        "round_index": np.array(pending.round_index),
        "site": np.array(pending.site),
        "fedavg_weight": np.array(pending.fedavg_weight),
        "match_rule": np.array(pending.match_rule),
        "clustering": np.array(pending.clustering),
    }
    if pending.update is not None:
        arrays["shared"] = pending.update.shared
        if pending.update.prototypes is not None:
            arrays["prototypes"] = pending.update.prototypes
    if pending.assignment is not None:
        arrays["assignment"] = pending.assignment
    partial = directory / (PENDING_FILE + ".tmp")
    with partial.open("wb") as out:
        np.savez(out, **arrays)  # type: ignore[arg-type]
    os.replace(partial, directory / PENDING_FILE)  # a crash mid-write leaves the previous state


def load_pending(directory: Path) -> PendingRound | None:
    """The site's round in progress; None if it has none."""
    path = directory / PENDING_FILE
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as stored:
        update = None
        if "shared" in stored:
            update = LocalUpdate(stored["shared"], stored["prototypes"] if "prototypes" in stored else None)
        return PendingRound(
            round_index=int(stored["round_index"]),
            site=int(stored["site"]),
            fedavg_weight=float(stored["fedavg_weight"]),
            match_rule=str(stored["match_rule"]),  # type: ignore[arg-type]
            update=update,
            clustering=str(stored["clustering"]),
            assignment=stored["assignment"] if "assignment" in stored else None,
        )


def upload_for(directory: Path, request: UploadRequest, site: str | None = None) -> np.ndarray:
    """The site's vector for ``request``, from its round in progress in ``directory``, whose
    state moves on with it: the one way every engine asks a site for an upload. ``site``
    names it in the refusal (default: its directory)."""
    pending = load_pending(directory)
    if pending is None:
        raise PendingRoundError(
            f"{site or directory} has no update to upload: it has no round in progress ({request.purpose})"
        )
    vector, after = pending.upload(request)
    if after is not pending:
        save_pending(directory, after)
    return vector


def clear_pending(directory: Path) -> None:
    (directory / PENDING_FILE).unlink(missing_ok=True)
