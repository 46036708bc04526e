"""What the server and the sites say to each other in a round, besides masked uploads.

Three messages, all from the server and all public (no site's data is in any of them):

- ``RoundBroadcast``: the round and W^g (and P^g), to every site at its start;
- ``UploadRequest``: what the sites must upload into the next aggregation instance;
  each site computes its vector from it locally, and derives the instance's purpose from
  it (``purpose``) rather than taking a purpose from the server;
- ``RoundOutcome``: the new W^g and P^g and who is in the sums, so that each site can
  commit its side of the round.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from privacy.clustering import DiagonalGaussianMixture


class Upload(StrEnum):
    """What a site's vector in an aggregation instance holds (n_c: its FedAvg weight)."""

    WEIGHTS = "weights"  # [n_c W_c | n_c]
    PROTOTYPES = "prototypes"  # [n_c P_c | n_c]
    WEIGHTS_AND_PROTOTYPES = "weights+prototypes"  # [n_c W_c | n_c P_c | n_c]
    WEIGHTS_AND_KMEANS = "weights+kmeans"  # [n_c W_c | n_c | one Lloyd step's statistics]
    KMEANS = "kmeans"  # one Lloyd step's statistics
    GMM_SPREAD = "gmm/init"  # the initial-variance statistics of secure EM
    GMM = "gmm"  # one EM step's statistics


# The uploads that start a clustering run at the site (its first statistics of the round).
STARTS_CLUSTERING = {Upload.WEIGHTS_AND_KMEANS: "kmeans", Upload.GMM_SPREAD: "gmm"}


@dataclass(frozen=True)
class RoundBroadcast:
    """Server -> every site at the start of a round."""

    round_index: int  # from 0
    shared: np.ndarray  # W^g
    centroids: np.ndarray | None  # P^g; None: the model has no prototypes

    @property
    def digest(self) -> bytes:
        """SHA-256 of the round, W^g and P^g as float64: what every site of a round binds its
        aggregation instances to, so that sites sent different models do not unmask."""
        parts = [np.int64(self.round_index).tobytes(), np.asarray(self.shared, np.float64).tobytes()]
        if self.centroids is not None:
            parts.append(np.asarray(self.centroids, np.float64).tobytes())
        return hashlib.sha256(b"".join(parts)).digest()


@dataclass(frozen=True)
class UploadRequest:
    """Server -> the sites of one aggregation instance: what to upload."""

    round_index: int  # from 0
    kind: Upload
    iteration: int = 0  # a clustering iteration, from 1; 0: none
    centroids: np.ndarray | None = None  # for weights+kmeans, kmeans and gmm/init
    mixture: DiagonalGaussianMixture | None = None  # for gmm

    @property
    def purpose(self) -> str:
        """The instance's purpose, as the ledger and each site's participation log name it:
        the round (from 1), what is summed, and the clustering iteration."""
        iteration = f"/iter{self.iteration}" if self.iteration else ""
        return f"round{self.round_index + 1}/{self.kind.value}{iteration}"


@dataclass(frozen=True)
class RoundOutcome:
    """Server -> every site once a round's aggregation instances completed."""

    shared: np.ndarray  # the new W^g
    centroids: np.ndarray | None  # (K, h): the server's new P^g; None: the model has no prototypes
    included: tuple[int, ...]  # sites in the last instance's sum
    # What the sites of a clustering run match their prototypes to: the final centroids
    # (K-means) or mixture (GMM); None: no clustering run this round.
    match_to: np.ndarray | DiagonalGaussianMixture | None
    broadcast_prototypes: bool  # average: every site takes ``centroids`` as its prototypes
    clustering_iterations: int  # aggregation instances spent on clustering
