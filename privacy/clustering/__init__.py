"""Prototype alignment by clustering on summed statistics, then each client's local match.

The server never sees a prototype or a membership: each iteration it receives only the
sum over clients of sum-compatible statistics, through a ``SumAggregator``. Clients keep
their prototypes and assignments in a ``KMeansClient`` / ``GaussianMixtureClient`` and
match locally. What is uploaded and what the server can learn from it is written down in
docs/secure_clustering.md.
"""

from privacy.clustering.gmm import (
    DiagonalGaussianMixture,
    GaussianMixtureClient,
    GaussianMixtureResult,
    gmm_iterations,
    max_abs_gmm_statistic,
    secure_gmm,
)
from privacy.clustering.kmeans import (
    KMeansClient,
    KMeansResult,
    centroid_error_bound,
    kmeans_iterations,
    max_abs_kmeans_statistic,
    secure_kmeans,
)
from privacy.clustering.protocol import MATCH_RULES, MatchRule, assign

__all__ = [
    "DiagonalGaussianMixture",
    "GaussianMixtureClient",
    "GaussianMixtureResult",
    "KMeansClient",
    "KMeansResult",
    "MATCH_RULES",
    "MatchRule",
    "assign",
    "centroid_error_bound",
    "gmm_iterations",
    "kmeans_iterations",
    "max_abs_gmm_statistic",
    "max_abs_kmeans_statistic",
    "secure_gmm",
    "secure_kmeans",
]
