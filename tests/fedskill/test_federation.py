"""One federated round: ``federation.alignment: single`` spends exactly one aggregation
instance per round, and what it computes from that one sum is the plaintext reference
(the weights' weighted mean and one Lloyd step on all clients' prototypes)."""

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from audit.ledger import read_entries
from fedskill.cli import main
from fedskill.config import ConfigError, config_from_dict
from fedskill.federation_builder import build_federation
from fedskill.local_update import LocalUpdate
from fedskill.run_dir import prepare_run_dir
from fedskill.train import train
from privacy.aggregation import PlaintextAggregator
from privacy.secagg import SecureAggregator

K = 4  # clusters = prototypes per client
TINY = {
    "data": {"n_trajectories": 120},
    "model": {"prototypes": K},
    "federation": {"clients": 3, "rounds": 2, "local_epochs": 1, "batch_size": 64, "clusters": K},
}


def _config(**federation):
    return config_from_dict({**TINY, "federation": {**TINY["federation"], **federation}})


class CountingAggregator:
    """Records every instance's purpose and what was summed, then lets ``inner`` sum."""

    def __init__(self, inner, drop=()):
        self.inner, self.drop = inner, set(drop)
        self.purposes: list[str] = []

    def aggregate(self, inputs, *, purpose):
        self.purposes.append(purpose)
        return self.inner.aggregate({c: v for c, v in inputs.items() if c not in self.drop}, purpose=purpose)


def _round(run, config, aggregator, seed=0):
    """One round from well-separated centroids, with fake local updates: each client's
    weights are random, its prototypes are the centroids in its own order plus noise."""
    federation = build_federation(config)
    rng = np.random.default_rng(seed)
    federation.server.centroids = 3.0 * np.eye(K)
    before = {c.id: c.prototypes.copy() for c in federation.clients}
    updates = {
        c.id: LocalUpdate(
            shared=rng.normal(size=federation.server.shared.shape),
            prototypes=federation.server.centroids[rng.permutation(K)] + 0.8 * rng.normal(size=(K, K)),
        )
        for c in federation.clients
    }
    start = federation.server.centroids.copy()
    run(federation, updates, aggregator)
    return federation, updates, start, before


def _assign(cost, rule):
    if rule == "nearest":
        return cost.argmin(axis=1)
    rows, columns = linear_sum_assignment(cost)
    return columns[np.argsort(rows)]


def _cost(points, centroids):
    return ((points[:, None, :] - centroids[None]) ** 2).sum(axis=2)


@pytest.mark.parametrize("match", ["nearest", "one_to_one"])
@pytest.mark.parametrize("secure", [False, True])
def test_a_single_round_is_one_instance_whose_sum_is_the_plaintext_reference(
    match, secure, one_thread, round_with_updates
):
    config = _config(alignment="single", match=match)
    inner = SecureAggregator(roster=[0, 1, 2]) if secure else PlaintextAggregator()
    aggregator = CountingAggregator(inner)
    federation, updates, start, _ = _round(round_with_updates, config, aggregator)
    assert aggregator.purposes == ["round1/weights+kmeans"]

    n = {c.id: c.fedavg_weight for c in federation.clients}
    reference_weights = sum(n[c] * u.shared for c, u in updates.items()) / sum(n.values())
    # One plaintext Lloyd step from the broadcast centroids on the union of the prototypes,
    # each client's prototypes assigned by the match rule.
    points = np.concatenate([u.prototypes for u in updates.values()])
    labels = np.concatenate([_assign(_cost(u.prototypes, start), match) for u in updates.values()])
    assert len(set(labels)) == K  # no empty cluster: the step is a plain mean
    reference_centroids = np.stack([points[labels == j].mean(axis=0) for j in range(K)])

    tolerance = 1e-6 if secure else 1e-12
    np.testing.assert_allclose(federation.server.shared, reference_weights, rtol=0, atol=tolerance)
    np.testing.assert_allclose(federation.server.centroids, reference_centroids, rtol=0, atol=tolerance)
    for client in federation.clients:  # the local match against the new centroids
        own = _assign(_cost(updates[client.id].prototypes, federation.server.centroids), match)
        np.testing.assert_allclose(client.prototypes, federation.server.centroids[own], rtol=0, atol=1e-12)


def test_the_loop_spends_one_instance_on_the_weights_and_one_per_lloyd_iteration(one_thread, round_with_updates):
    aggregator = CountingAggregator(PlaintextAggregator())
    _round(round_with_updates, _config(), aggregator)
    assert aggregator.purposes[0] == "round1/weights"
    iterations = aggregator.purposes[1:]
    assert len(iterations) >= 2 and iterations == [f"round1/kmeans/iter{i}" for i in range(1, len(iterations) + 1)]


def test_a_client_missing_from_the_single_sum_keeps_its_prototypes_and_is_not_averaged(one_thread, round_with_updates):
    aggregator = CountingAggregator(PlaintextAggregator(), drop={2})
    federation, updates, _, before = _round(round_with_updates, _config(alignment="single"), aggregator)
    n = {c.id: c.fedavg_weight for c in federation.clients}
    expected = (n[0] * updates[0].shared + n[1] * updates[1].shared) / (n[0] + n[1])
    np.testing.assert_allclose(federation.server.shared, expected, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(federation.clients[2].prototypes, before[2])


def test_single_averaging_is_the_loops_two_instances_in_one(one_thread, round_with_updates):
    results = {}
    for alignment in ("loop", "single"):
        aggregator = CountingAggregator(PlaintextAggregator())
        federation, _, _, _ = _round(
            round_with_updates, _config(alignment=alignment, prototype_aggregation="average"), aggregator
        )
        results[alignment] = (aggregator.purposes, federation.server.shared, federation.clients[0].prototypes)
    assert results["loop"][0] == ["round1/weights", "round1/prototypes"]
    assert results["single"][0] == ["round1/weights+prototypes"]
    for loop, single in zip(results["loop"][1:], results["single"][1:]):
        np.testing.assert_allclose(single, loop, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "federation, message",
    [
        (
            {"alignment": "single", "clustering_max_iter": 5},
            "'federation.clustering_max_iter' is read only with federation.alignment loop",
        ),
        ({"alignment": "single", "clustering": "gmm"}, "federation.clustering gmm needs federation.alignment: loop"),
        ({"alignment": "once"}, "'federation.alignment' must be one of loop, single"),
    ],
)
def test_single_alignment_settings_that_cannot_be_honoured_are_config_errors(federation, message):
    with pytest.raises(ConfigError, match=message):
        _config(**federation)


@pytest.mark.slow
@pytest.mark.parametrize("dp", [None, {"epsilon": 8.0, "expected_batch_units": 32.0}])
def test_a_single_mode_run_has_one_instance_per_round_and_passes_the_audit(dp, tmp_path, capsys):
    raw = {**TINY, "federation": {**TINY["federation"], "alignment": "single"}}
    if dp is not None:
        raw = {**raw, "data": {"n_trajectories": 610}, "dp": dp}
    config = config_from_dict(raw)
    run = prepare_run_dir(config, tmp_path / "run")
    train(config, run, progress=False)
    purposes = [e["purpose"] for e in read_entries(run / "ledger.jsonl") if e["kind"] == "secagg_instance"]
    assert purposes == ["round1/weights+kmeans", "round2/weights+kmeans"]
    assert main(["audit", str(run)]) == 0
    lines = capsys.readouterr().out.splitlines()[1:]
    assert [line.split()[0] for line in lines] == ["PASS"] * 5


@pytest.mark.parametrize("alignment", ["loop", "single"])
def test_a_model_without_prototypes_spends_one_instance_on_its_weights(alignment, one_thread, round_with_updates):
    config = config_from_dict(
        {
            "data": TINY["data"],
            "model": {"kind": "bc"},
            "federation": {"clients": 3, "rounds": 1, "batch_size": 64, "alignment": alignment},
        }
    )
    federation = build_federation(config)
    rng = np.random.default_rng(0)
    updates = {
        c.id: LocalUpdate(shared=rng.normal(size=federation.server.shared.shape), prototypes=None)
        for c in federation.clients
    }
    aggregator = CountingAggregator(PlaintextAggregator())
    round_with_updates(federation, updates, aggregator)
    assert aggregator.purposes == ["round1/weights"]
    n = {c.id: c.fedavg_weight for c in federation.clients}
    expected = sum(n[c] * u.shared for c, u in updates.items()) / sum(n.values())
    np.testing.assert_allclose(federation.server.shared, expected, rtol=0, atol=1e-12)
