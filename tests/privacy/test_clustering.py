"""Secure clustering on summed statistics: equivalence with scikit-learn on the union
of all prototypes, the server's view, dropouts, and the clip bounds."""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.cluster import KMeans
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture

from privacy.aggregation import AggregateResult
from privacy.clustering import (
    DiagonalGaussianMixture,
    GaussianMixtureClient,
    KMeansClient,
    assign,
    centroid_error_bound,
    max_abs_gmm_statistic,
    max_abs_kmeans_statistic,
    secure_gmm,
    secure_kmeans,
)
from privacy.clustering import gmm as gmm_module
from privacy.clustering import kmeans as kmeans_module
from privacy.clustering.kmeans import KMeansState, kmeans_server_step, nearest_centroid
from privacy.secagg import SecAggParams, SecureAggregator


@dataclass(frozen=True)
class Call:
    purpose: str
    inputs: dict[int, np.ndarray]
    result: AggregateResult


class RecordingAggregator:
    """Plaintext sum that records every call. ``drop`` maps a purpose to client ids
    whose vectors go missing in that call (a dropout); ``noise`` adds uniform noise in
    [-noise, noise] to every entry of the sum (a stand-in for quantization error)."""

    def __init__(self, drop: dict[str, set[int]] | None = None, noise: float = 0.0) -> None:
        self.drop = drop or {}
        self.noise = noise
        self.rng = np.random.default_rng(1234)
        self.calls: list[Call] = []

    def aggregate(self, inputs, *, purpose):
        included = tuple(sorted(set(inputs) - self.drop.get(purpose, set())))
        total = np.sum([inputs[i] for i in included], axis=0)
        total = total + self.rng.uniform(-self.noise, self.noise, total.shape)
        result = AggregateResult(sum=total, included=included)
        self.calls.append(Call(purpose, {i: v.copy() for i, v in inputs.items()}, result))
        return result


class FailingAggregator(RecordingAggregator):
    def aggregate(self, inputs, *, purpose):
        if purpose.endswith("iter2"):
            raise RuntimeError("fewer than t survivors")
        return super().aggregate(inputs, purpose=purpose)


def uniform_case(seed: int):
    """Several clients with uniform random prototypes (Lloyd needs several iterations
    on such data) and an initialisation near K of the prototypes."""
    rng = np.random.default_rng(seed)
    n_clients, k, dim, n_clusters = (int(rng.integers(low, high)) for low, high in [(2, 6), (3, 12), (1, 5), (2, 6)])
    prototypes = [rng.uniform(-1, 1, (k, dim)) for _ in range(n_clients)]
    union = np.concatenate(prototypes)
    init = union[rng.choice(len(union), n_clusters, replace=False)] + rng.normal(0, 0.05, (n_clusters, dim))
    return prototypes, init


def blob_case(seed: int, n_clients: int = 4, k: int = 6, spread: float = 0.05):
    """Well-separated clusters: every client holds prototypes near each of K centres."""
    rng = np.random.default_rng(seed)
    centres = np.array([[0.6, -0.6, 0.0], [-0.6, 0.6, 0.3], [0.0, 0.0, -0.7]])
    near_each_centre = centres[np.arange(k) % len(centres)]
    prototypes = [
        np.clip(near_each_centre + rng.normal(0, spread, near_each_centre.shape), -1, 1) for _ in range(n_clients)
    ]
    init = centres + rng.normal(0, 0.2, centres.shape)
    return prototypes, init


def kmeans_clients(prototypes, match_rule="nearest"):
    return [KMeansClient(client_id=i, prototypes=p, match_rule=match_rule) for i, p in enumerate(prototypes)]


def gmm_clients(prototypes, match_rule="nearest"):
    return [GaussianMixtureClient(client_id=i, prototypes=p, match_rule=match_rule) for i, p in enumerate(prototypes)]


def sklearn_kmeans(union, init, max_iter):
    lloyd = KMeans(n_clusters=len(init), init=init, n_init=1, algorithm="lloyd", tol=0, max_iter=max_iter)
    return lloyd.fit(union)


def kmeans_counts(call: Call, n_clusters: int, dim: int) -> np.ndarray:
    return call.result.sum[2 * n_clusters * dim : 2 * n_clusters * dim + n_clusters]


def kmeans_changes(call: Call) -> float:
    return call.result.sum[-1]


def spread_variance(union, init, reg_covar=1e-6):
    """Plaintext reference of the default initial variance."""
    return nearest_centroid(union, init)[1].sum() / union.size + reg_covar


def sklearn_gmm(union, means, variances, *, tol, max_iter, reg_covar=1e-6):
    n_components = len(means)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return GaussianMixture(
            n_components=n_components,
            covariance_type="diag",
            means_init=means,
            weights_init=np.full(n_components, 1 / n_components),
            precisions_init=1 / np.broadcast_to(variances, means.shape),
            reg_covar=reg_covar,
            tol=tol,
            max_iter=max_iter,
            init_params="random_from_data",  # ignored: every parameter is given
            random_state=0,
        ).fit(union)


# --------------------------------------------------------------------------- K-means


@pytest.mark.parametrize("seed", range(15))
def test_kmeans_equals_sklearn_lloyd_on_the_union(seed):
    prototypes, init = uniform_case(seed)
    union = np.concatenate(prototypes)
    clients = kmeans_clients(prototypes)
    aggregator = RecordingAggregator()

    result = secure_kmeans(clients, aggregator, init, max_iter=100)
    reference = sklearn_kmeans(union, init, max_iter=100)

    n_clusters, dim = init.shape
    # The claim is for runs in which no cluster empties (sklearn relocates those).
    assert all(kmeans_counts(call, n_clusters, dim).min() >= 1 for call in aggregator.calls)
    assert result.converged
    assert result.n_iter == reference.n_iter_
    np.testing.assert_allclose(result.centroids, reference.cluster_centers_, rtol=0, atol=1e-12)
    assert result.inertia == pytest.approx(reference.inertia_, rel=1e-12)
    matched = np.concatenate([client.match(result.centroids) for client in clients])
    np.testing.assert_array_equal(np.concatenate([client.assignment for client in clients]), reference.labels_)
    np.testing.assert_allclose(matched, reference.cluster_centers_[reference.labels_], rtol=0, atol=1e-12)


def test_kmeans_stops_when_no_assignment_changes():
    prototypes, init = uniform_case(0)
    aggregator = RecordingAggregator()
    result = secure_kmeans(kmeans_clients(prototypes), aggregator, init)

    purposes = [call.purpose for call in aggregator.calls]
    assert purposes == [f"kmeans/iter{i}" for i in range(1, result.n_iter + 1)]
    changes = [kmeans_changes(call) for call in aggregator.calls]
    assert changes[0] == sum(len(p) for p in prototypes)  # first iteration: all changed
    assert all(c > 0 for c in changes[:-1]) and changes[-1] == 0
    assert result.converged


def test_kmeans_cap_matches_sklearn_cut_short():
    prototypes, init = uniform_case(0)
    union = np.concatenate(prototypes)
    assert sklearn_kmeans(union, init, max_iter=100).n_iter_ > 3  # the cap really cuts

    clients = kmeans_clients(prototypes)
    aggregator = RecordingAggregator()
    result = secure_kmeans(clients, aggregator, init, max_iter=3)
    reference = sklearn_kmeans(union, init, max_iter=3)

    assert (result.n_iter, result.converged, len(aggregator.calls)) == (3, False, 3)
    assert reference.n_iter_ == 3
    np.testing.assert_allclose(result.centroids, reference.cluster_centers_, rtol=0, atol=1e-12)
    # sklearn re-assigns against the final centroids for labels_; so does match.
    for client in clients:
        client.match(result.centroids)
    np.testing.assert_array_equal(np.concatenate([c.assignment for c in clients]), reference.labels_)


def test_an_empty_cluster_is_re_placed_by_splitting_the_widest_cluster_from_sums_only():
    prototypes, init = uniform_case(3)
    far = np.full((1, init.shape[1]), 50.0)  # nearest centroid of no prototype
    clients = kmeans_clients(prototypes)
    aggregator = RecordingAggregator()

    result = secure_kmeans(clients, aggregator, np.vstack([init, far]))

    n_clusters, dim = init.shape[0] + 1, init.shape[1]
    first = aggregator.calls[0].result.sum
    assert kmeans_counts(aggregator.calls[0], n_clusters, dim)[-1] == 0
    # The split the server makes is a function of the first sum alone: recompute it.
    sums, squares = first[: n_clusters * dim].reshape(n_clusters, dim), first[n_clusters * dim : 2 * n_clusters * dim]
    counts = kmeans_counts(aggregator.calls[0], n_clusters, dim)
    means = sums / np.maximum(counts, 1)[:, None]
    variances = squares.reshape(n_clusters, dim) / np.maximum(counts, 1)[:, None] - means**2
    donor = int(np.argmax(variances.sum(1) * counts))
    axis = int(np.argmax(variances[donor]))
    after_split = means[donor].copy()
    after_split[axis] += np.sqrt(variances[donor, axis])
    state = kmeans_server_step(
        KMeansState(np.vstack([init, far]), np.nan, False), AggregateResult(first, aggregator.calls[0].result.included)
    )
    np.testing.assert_allclose(state.centroids[-1], after_split, atol=1e-12)
    assert not state.converged  # a re-placed centroid always gets another iteration
    # It takes members from then on, and the run ends with no cluster empty.
    assert kmeans_counts(aggregator.calls[-1], n_clusters, dim).min() >= 1
    assert result.converged


def test_a_cluster_is_left_in_place_when_no_cluster_can_be_split():
    # Two identical prototypes and three centroids: nothing has spread to split.
    clients = kmeans_clients([np.zeros((1, 2)), np.zeros((1, 2))])
    result = secure_kmeans(clients, RecordingAggregator(), np.array([[0.0, 0.0], [5.0, 5.0], [9.0, 0.0]]))
    np.testing.assert_array_equal(result.centroids, [[0.0, 0.0], [5.0, 5.0], [9.0, 0.0]])
    assert result.converged


def test_match_replaces_each_prototype_by_its_own_clusters_centroid():
    prototypes = [np.array([[0.0, 0.1], [1.0, 1.1], [0.1, 0.0]]), np.array([[0.9, 1.0], [1.1, 0.9]])]
    clients = kmeans_clients(prototypes)
    result = secure_kmeans(clients, RecordingAggregator(), np.array([[0.0, 0.0], [1.0, 1.0]]))

    np.testing.assert_allclose(result.centroids, [[0.05, 0.05], [1.0, 1.0]], atol=1e-12)
    first, second = (client.match(result.centroids) for client in clients)
    np.testing.assert_allclose(first, result.centroids[[0, 1, 0]])
    np.testing.assert_allclose(second, result.centroids[[1, 1]])
    np.testing.assert_array_equal(clients[0].assignment, [0, 1, 0])
    np.testing.assert_array_equal(clients[0].prototypes, prototypes[0])  # match returns, never mutates


def test_noisy_sums_keep_centroids_within_the_quantization_bound():
    prototypes, init = blob_case(0)
    union = np.concatenate(prototypes)
    noise = 1e-6

    result = secure_kmeans(kmeans_clients(prototypes), RecordingAggregator(noise=noise), init)
    reference = sklearn_kmeans(union, init, max_iter=300)

    assert result.converged and result.n_iter == reference.n_iter_
    error = np.abs(result.centroids - reference.cluster_centers_).max()
    assert 0 < error <= centroid_error_bound(noise, coordinate_bound=1.0)


def test_a_new_run_starts_afresh_on_the_same_clients():
    prototypes, init = uniform_case(1)
    clients = kmeans_clients(prototypes)
    first = secure_kmeans(clients, RecordingAggregator(), init)
    aggregator = RecordingAggregator()
    secure_kmeans(clients, aggregator, first.centroids)  # warm start, next round
    # Compared against no previous assignment, not the last run's: no premature stop.
    assert kmeans_changes(aggregator.calls[0]) == sum(len(p) for p in prototypes)
    assert len(aggregator.calls) == 2


# --------------------------------------------------------------------------- GMM


@pytest.mark.parametrize("seed", range(10))
def test_gmm_equals_sklearn_em_from_the_same_start(seed):
    prototypes, init = uniform_case(seed)
    union = np.concatenate(prototypes)
    clients = gmm_clients(prototypes)

    result = secure_gmm(clients, RecordingAggregator(), init, tol=1e-6, max_iter=60)
    reference = sklearn_gmm(union, init, spread_variance(union, init), tol=1e-6, max_iter=60)

    assert (result.n_iter, result.converged) == (reference.n_iter_, reference.converged_)
    np.testing.assert_allclose(result.mixture.weights, reference.weights_, rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.mixture.means, reference.means_, rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.mixture.variances, reference.covariances_, rtol=1e-10, atol=1e-14)
    assert result.lower_bound == pytest.approx(reference.lower_bound_, rel=1e-10)
    matched = np.concatenate([client.match(result.mixture) for client in clients])
    labels = reference.predict(union)
    np.testing.assert_array_equal(np.concatenate([client.assignment for client in clients]), labels)
    np.testing.assert_allclose(matched, reference.means_[labels], rtol=0, atol=1e-12)


def test_gmm_with_given_variances_and_cap():
    prototypes, init = blob_case(2)
    union = np.concatenate(prototypes)
    variances = np.full(init.shape, 0.02)
    aggregator = RecordingAggregator()

    result = secure_gmm(gmm_clients(prototypes), aggregator, init, init_variances=variances, tol=0.0, max_iter=4)
    reference = sklearn_gmm(union, init, variances, tol=0.0, max_iter=4)

    assert [c.purpose for c in aggregator.calls] == [f"gmm/iter{i}" for i in range(1, 5)]  # no init round
    assert (result.n_iter, result.converged) == (4, False) == (reference.n_iter_, reference.converged_)
    np.testing.assert_allclose(result.mixture.means, reference.means_, rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.mixture.variances, reference.covariances_, rtol=1e-10)


def test_gmm_initial_variance_is_the_mean_squared_distance_to_the_nearest_centroid(monkeypatch):
    prototypes, init = uniform_case(4)
    union = np.concatenate(prototypes)
    starts = []
    real_step = gmm_module.gmm_server_step

    def spy(state, aggregate, **options):
        starts.append(state.mixture)
        return real_step(state, aggregate, **options)

    monkeypatch.setattr(gmm_module, "gmm_server_step", spy)
    aggregator = RecordingAggregator()
    secure_gmm(gmm_clients(prototypes), aggregator, init, max_iter=1)

    assert aggregator.calls[0].purpose == "gmm/init"
    assert all(len(v) == 2 for v in aggregator.calls[0].inputs.values())  # only [sum of d^2, k]
    np.testing.assert_allclose(starts[0].variances, spread_variance(union, init), rtol=1e-12)
    np.testing.assert_array_equal(starts[0].weights, np.full(len(init), 1 / len(init)))
    np.testing.assert_array_equal(starts[0].means, init)


# --------------------------------------------------------------------------- shared protocol


def run_kmeans(prototypes, aggregator, init, match_rule="nearest", **options):
    clients = kmeans_clients(prototypes, match_rule)
    result = secure_kmeans(clients, aggregator, init, **options)
    return clients, result, result.centroids


def run_gmm(prototypes, aggregator, init, match_rule="nearest", **options):
    clients = gmm_clients(prototypes, match_rule)
    result = secure_gmm(clients, aggregator, init, **options)
    return clients, result, result.mixture


ALGORITHMS = {
    "kmeans": (run_kmeans, kmeans_module, ["kmeans_server_step"]),
    "gmm": (run_gmm, gmm_module, ["gmm_server_step", "initial_variance"]),
}


@pytest.mark.parametrize("name", ALGORITHMS)
def test_server_side_receives_only_aggregates(name, monkeypatch):
    run, module, server_functions = ALGORITHMS[name]
    received = []
    for function_name in server_functions:
        real = getattr(module, function_name)

        def spy(*args, _real=real, **kwargs):
            received.append(args)
            return _real(*args, **kwargs)

        monkeypatch.setattr(module, function_name, spy)
    prototypes, init = uniform_case(5)
    aggregator = RecordingAggregator()
    run(prototypes, aggregator, init)

    # Besides its own state and configuration, the server side gets exactly the
    # aggregator's outputs, one per call: never a client's vector or prototypes.
    server_state = (kmeans_module.KMeansState, gmm_module.GaussianMixtureState, int, float)
    assert all(isinstance(arg, (AggregateResult, *server_state)) for args in received for arg in args)
    aggregates = [arg for args in received for arg in args if isinstance(arg, AggregateResult)]
    assert len(aggregates) == len(aggregator.calls)
    for aggregate, call in zip(aggregates, aggregator.calls):
        assert aggregate is call.result
        np.testing.assert_allclose(aggregate.sum, np.sum(list(call.inputs.values()), axis=0))
        assert not any(np.allclose(aggregate.sum, vector) for vector in call.inputs.values())


def test_upload_layouts():
    prototypes, init = uniform_case(6)
    n_clusters, dim = init.shape
    kmeans_calls, gmm_calls = RecordingAggregator(), RecordingAggregator()
    run_kmeans(prototypes, kmeans_calls, init)
    run_gmm(prototypes, gmm_calls, init)
    kmeans_shapes = {v.shape for call in kmeans_calls.calls for v in call.inputs.values()}
    gmm_shapes = {v.shape for call in gmm_calls.calls[1:] for v in call.inputs.values()}
    assert kmeans_shapes == {(2 * n_clusters * dim + n_clusters + 2,)}
    assert gmm_shapes == {(2 * n_clusters * dim + n_clusters + 1,)}


@pytest.mark.parametrize("name", ALGORITHMS)
def test_a_client_missing_from_a_sum_is_out_for_the_rest_of_the_run(name):
    run = ALGORITHMS[name][0]
    prototypes, init = uniform_case(7)
    aggregator = RecordingAggregator(drop={f"{name}/iter2": {1}})
    clients, result, model = run(prototypes, aggregator, init)

    dropped_at = [call.purpose for call in aggregator.calls].index(f"{name}/iter2")
    assert len(aggregator.calls) > dropped_at + 1  # the run went on after the dropout
    assert all(1 in call.inputs for call in aggregator.calls[: dropped_at + 1])
    assert all(1 not in call.inputs for call in aggregator.calls[dropped_at + 1 :])
    assert 1 not in result.included and set(result.included) == set(range(len(prototypes))) - {1}
    assert not clients[1].active and clients[1].assignment is None
    np.testing.assert_array_equal(clients[1].match(model), prototypes[1])  # unchanged
    assert clients[0].active and not np.array_equal(clients[0].match(model), prototypes[0])


def test_dropout_on_the_first_iteration_equals_sklearn_on_the_survivors():
    prototypes, init = uniform_case(8)
    aggregator = RecordingAggregator(drop={"kmeans/iter1": {0}})
    clients, result, centroids = run_kmeans(prototypes, aggregator, init)
    reference = sklearn_kmeans(np.concatenate(prototypes[1:]), init, max_iter=300)
    np.testing.assert_allclose(centroids, reference.cluster_centers_, rtol=0, atol=1e-12)
    assert result.n_iter == reference.n_iter_


def test_gmm_dropout_in_the_initial_variance_round_excludes_the_client_from_em():
    prototypes, init = uniform_case(9)
    aggregator = RecordingAggregator(drop={"gmm/init": {0}})
    clients, result, mixture = run_gmm(prototypes, aggregator, init, tol=1e-6)
    survivors = np.concatenate(prototypes[1:])
    reference = sklearn_gmm(survivors, init, spread_variance(survivors, init), tol=1e-6, max_iter=100)
    assert all(0 not in call.inputs for call in aggregator.calls[1:])
    np.testing.assert_allclose(mixture.means, reference.means_, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ALGORITHMS)
def test_aggregator_failure_propagates(name):
    prototypes, init = uniform_case(0)
    with pytest.raises(RuntimeError, match="fewer than t"):
        ALGORITHMS[name][0](prototypes, FailingAggregator(), init)


def test_invalid_runs_are_refused():
    prototypes, init = uniform_case(0)
    with pytest.raises(ValueError, match="dimension"):
        secure_kmeans(kmeans_clients(prototypes), RecordingAggregator(), np.hstack([init, init]))
    with pytest.raises(ValueError, match="unique"):
        twins = [KMeansClient(0, prototypes[0]), KMeansClient(0, prototypes[1])]
        secure_kmeans(twins, RecordingAggregator(), init)
    with pytest.raises(ValueError, match="max_iter"):
        secure_kmeans(kmeans_clients(prototypes), RecordingAggregator(), init, max_iter=0)
    with pytest.raises(ValueError, match="variances"):
        secure_gmm(gmm_clients(prototypes), RecordingAggregator(), init, init_variances=0.0)


# --------------------------------------------------------------------------- clip bounds


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    k=st.integers(1, 8),
    dim=st.integers(1, 4),
    n_clusters=st.integers(1, 4),
    bound=st.floats(0.1, 10.0),
    extreme=st.booleans(),
)
def test_uploads_never_exceed_the_clip_bounds(seed, k, dim, n_clusters, bound, extreme):
    rng = np.random.default_rng(seed)
    if extreme:  # prototypes in one corner, centres in the opposite one
        prototypes, centres = np.full((k, dim), bound), np.full((n_clusters, dim), -bound)
    else:
        prototypes = rng.uniform(-bound, bound, (k, dim))
        centres = rng.uniform(-bound, bound, (n_clusters, dim))
    reg_covar = 1e-6
    # Variances anywhere in the range the M-step and the default initialisation produce.
    variances = rng.choice([reg_covar, bound**2 + reg_covar, 4 * bound**2 + reg_covar], (n_clusters, dim))
    mixture = DiagonalGaussianMixture(np.full(n_clusters, 1 / n_clusters), centres, variances)

    kmeans_upload = KMeansClient(0, prototypes).upload(centres)
    gmm_client = GaussianMixtureClient(0, prototypes)
    gmm_uploads = np.concatenate([gmm_client.upload(mixture), gmm_client.spread_upload(centres)])

    assert np.abs(kmeans_upload).max() <= max_abs_kmeans_statistic(k, dim, bound) * (1 + 1e-12)
    gmm_bound = max_abs_gmm_statistic(k, dim, bound, min_variance=reg_covar)
    assert np.abs(gmm_uploads).max() <= gmm_bound * (1 + 1e-12)


def test_centroid_error_bound_refuses_noise_that_could_flip_a_count():
    with pytest.raises(ValueError):
        centroid_error_bound(0.5, coordinate_bound=1.0)


# --------------------------------------------------------------- through real secure aggregation


def _secure_case(seed: int, max_abs_statistic):
    """A uniform case and a real secure aggregator whose range holds its statistics."""
    prototypes, init = uniform_case(seed)
    k, dim = prototypes[0].shape
    aggregator = SecureAggregator(
        roster=range(len(prototypes)), params=SecAggParams(threshold=1.0, clip=max_abs_statistic(k, dim, 1.0), bits=64)
    )
    return prototypes, init, np.concatenate(prototypes), aggregator


@pytest.mark.parametrize("seed", range(3))
def test_kmeans_through_secure_aggregation_equals_sklearn_within_the_quantization_bound(seed):
    prototypes, init, union, aggregator = _secure_case(seed, max_abs_kmeans_statistic)
    result = secure_kmeans(kmeans_clients(prototypes), aggregator, init, max_iter=100)
    reference = sklearn_kmeans(union, init, max_iter=100)
    sum_error = aggregator.quantization_bound(len(prototypes))
    assert result.n_iter == reference.n_iter_
    np.testing.assert_allclose(
        result.centroids, reference.cluster_centers_, rtol=0, atol=centroid_error_bound(sum_error, 1.0)
    )


@pytest.mark.parametrize("seed", range(2))
def test_gmm_through_secure_aggregation_equals_sklearn_em(seed):
    prototypes, init, union, aggregator = _secure_case(seed, max_abs_gmm_statistic)
    result = secure_gmm(gmm_clients(prototypes), aggregator, init, tol=1e-6, max_iter=60)
    reference = sklearn_gmm(union, init, spread_variance(union, init), tol=1e-6, max_iter=60)
    assert result.n_iter == reference.n_iter_
    np.testing.assert_allclose(result.mixture.means, reference.means_, rtol=0, atol=1e-6)
    np.testing.assert_allclose(result.mixture.weights, reference.weights_, rtol=0, atol=1e-6)


# --------------------------------------------------------------- the one-to-one match


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 5), st.integers(0, 2), st.integers(0, 2**32 - 1))
def test_one_to_one_assignment_is_injective_and_of_minimal_total_cost(k, extra, seed):
    cost = np.random.default_rng(seed).uniform(0, 1, (k, k + extra)).round(1)  # rounding makes ties
    labels = assign(cost, "one_to_one")
    assert len(set(labels.tolist())) == k
    best = min(sum(cost[i, p[i]] for i in range(k)) for p in itertools.permutations(range(k + extra), k))
    assert cost[np.arange(k), labels].sum() == pytest.approx(best, abs=1e-12)


def test_one_to_one_needs_as_many_clusters_as_prototypes():
    with pytest.raises(ValueError, match="needs as many clusters"):
        assign(np.zeros((3, 2)), "one_to_one")


@pytest.mark.parametrize("name", ALGORITHMS)
def test_nearest_match_collapses_a_clients_prototypes_and_one_to_one_does_not(name):
    # Each client holds two prototypes near each of three centres, and there are six
    # clusters started at client 0's prototypes: the nearest rule puts both of a pair in one.
    prototypes = blob_case(0, n_clients=3, k=6, spread=0.02)[0]

    def distinct_after_match(rule):
        clients, _, model = ALGORITHMS[name][0](prototypes, RecordingAggregator(), prototypes[0], rule)
        return [len(np.unique(client.match(model).round(9), axis=0)) for client in clients]

    assert min(distinct_after_match("nearest")) < 6  # the paper's rule: duplicates
    assert distinct_after_match("one_to_one") == [6, 6, 6]


def constrained_lloyd(prototypes, init, max_iter=100):
    """Plaintext reference of the one-to-one K-means: every client's assignment step is a
    minimal-cost one-to-one matching; the update step is the mean."""
    centroids = init.copy()
    for _ in range(max_iter):
        labels = [assign(((p[:, None, :] - centroids[None]) ** 2).sum(2), "one_to_one") for p in prototypes]
        union, members = np.concatenate(prototypes), np.concatenate(labels)
        new = np.array([union[members == j].mean(0) for j in range(len(centroids))])
        if np.array_equal(new, centroids):
            break
        centroids = new
    return centroids, labels


@pytest.mark.parametrize("seed", range(3))
def test_one_to_one_kmeans_through_secure_aggregation_equals_its_plaintext_reference(seed):
    rng = np.random.default_rng(seed)
    prototypes = [rng.uniform(-1, 1, (5, 3)) for _ in range(3)]
    init = prototypes[0] + rng.normal(0, 0.05, (5, 3))
    aggregator = SecureAggregator(
        roster=range(3), params=SecAggParams(threshold=1.0, clip=max_abs_kmeans_statistic(5, 3, 1.0), bits=64)
    )
    clients = kmeans_clients(prototypes, "one_to_one")
    calls = RecordingAggregator()
    plain = secure_kmeans(kmeans_clients(prototypes, "one_to_one"), calls, init)
    secure = secure_kmeans(clients, aggregator, init)
    reference, labels = constrained_lloyd(prototypes, init)

    bound = centroid_error_bound(aggregator.quantization_bound(3), 1.0)
    np.testing.assert_allclose(secure.centroids, reference, rtol=0, atol=bound)
    np.testing.assert_allclose(plain.centroids, reference, rtol=0, atol=1e-12)
    for client, expected in zip(clients, labels):
        client.match(secure.centroids)
        np.testing.assert_array_equal(client.assignment, expected)
    # Every cluster holds exactly one prototype of each client, so none empties, and the
    # within-cluster sum of squares never increases.
    assert all(np.array_equal(kmeans_counts(call, 5, 3), np.full(5, 3.0)) for call in calls.calls)
    inertias = [call.result.sum[-2] for call in calls.calls]
    assert all(later <= earlier + 1e-12 for earlier, later in zip(inertias, inertias[1:]))
