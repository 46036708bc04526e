"""The server and the sites as separate parties: the aggregator is the only channel between
them, and a site uploads only what it trained."""

import numpy as np
import pytest

from fedskill.config import config_from_dict
from fedskill.federation_builder import build_federation
from fedskill.local_update import LocalUpdate
from fedskill.rounds.messages import RoundBroadcast, Upload, UploadRequest
from fedskill.rounds.server import FederationServer
from fedskill.train import simulated_sites
from privacy.aggregation import AggregateResult, PlaintextAggregator

K = 4
TINY = {
    "data": {"n_trajectories": 120},
    "model": {"prototypes": K},
    "federation": {"clients": 3, "rounds": 1, "batch_size": 64, "clusters": K, "alignment": "single"},
    "secagg": {"enabled": False},
}


class ForgedSum:
    """An aggregator that records what each site sent and answers with a sum of its own."""

    def __init__(self, forged: np.ndarray) -> None:
        self.forged = forged
        self.received: dict[int, np.ndarray] = {}

    def aggregate(self, inputs, *, purpose):
        self.received = dict(inputs)
        return AggregateResult(sum=self.forged, included=tuple(sorted(inputs)))


def test_the_server_learns_the_weights_only_from_the_aggregators_sum(one_thread, round_with_updates):
    config = config_from_dict(
        {**TINY, "model": {"kind": "bc"}, "federation": {"clients": 3, "rounds": 1, "batch_size": 64}}
    )
    federation = build_federation(config)
    n_weights = len(federation.server.shared)
    rng = np.random.default_rng(0)
    updates = {c.id: LocalUpdate(shared=rng.normal(size=n_weights), prototypes=None) for c in federation.clients}
    forged = np.append(np.arange(n_weights, dtype=float), 2.0)  # [sum of n_c W_c | sum of n_c]
    aggregator = ForgedSum(forged)
    round_with_updates(federation, updates, aggregator)
    # What the server holds now is the forged sum's mean, whatever the sites trained.
    np.testing.assert_array_equal(federation.server.shared, np.arange(n_weights) / 2.0)
    assert federation.server.rounds_done == 1
    # And each site sent [n_c W_c | n_c], nothing else.
    for client in federation.clients:
        n_c = client.fedavg_weight
        np.testing.assert_array_equal(aggregator.received[client.id], np.append(n_c * updates[client.id].shared, n_c))


def test_a_site_with_nothing_to_upload_sends_nothing_and_keeps_its_prototypes(one_thread, round_with_updates):
    config = config_from_dict(TINY)
    federation = build_federation(config)
    rng = np.random.default_rng(1)
    shape = federation.clients[0].prototypes.shape
    updates = {
        c.id: LocalUpdate(shared=rng.normal(size=federation.server.shared.shape), prototypes=rng.normal(size=shape))
        for c in federation.clients
    }
    updates[1] = None  # e.g. a DP site whose budget is spent
    before = federation.clients[1].prototypes.copy()
    aggregator = RecordingPlaintext()
    round_with_updates(federation, updates, aggregator)
    assert sorted(aggregator.senders) == [0, 2]
    np.testing.assert_array_equal(federation.clients[1].prototypes, before)
    for client in (federation.clients[0], federation.clients[2]):  # matched to the new centroids, locally
        assert all(any(np.array_equal(p, c) for c in federation.server.centroids) for p in client.prototypes)


class RecordingPlaintext(PlaintextAggregator):
    def aggregate(self, inputs, *, purpose):
        self.senders = list(inputs)
        return super().aggregate(inputs, purpose=purpose)


def test_a_site_refuses_to_upload_before_it_trained(one_thread, tmp_path):
    config = config_from_dict(TINY)
    federation = build_federation(config)
    server = FederationServer(config, federation.server, tmp_path)
    site = simulated_sites(federation, tmp_path, server)[0]
    site.local_update = lambda broadcast, on_step: None
    weights = UploadRequest(0, Upload.WEIGHTS)
    with pytest.raises(ValueError, match="site 0 has no update to upload"):
        site.upload(weights)
    broadcast = RoundBroadcast(0, federation.server.shared, federation.server.centroids)
    assert not site.train(broadcast)
    with pytest.raises(ValueError, match="site 0 has no update to upload"):
        site.upload(weights)
