"""Attacks on secure aggregation by a server that lies (docs/secagg.md, "Threat model
coverage"), each reproduced, each refused with a typed error: a sum of one or of too few
clients, survivors split into pieces, a server-chosen graph, a re-run round unmasked for
other survivors, a wrong share, an encoding that wraps. The other tests cover the rest of
each defence.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from privacy.clustering import KMeansClient, secure_kmeans
from privacy.secagg import (
    BadSignature,
    ConfigurationError,
    ParticipationConflict,
    ParticipationLog,
    ParticipationLogError,
    ReconstructionError,
    SecAggParams,
    SecureAggregator,
    ServerView,
    ThresholdError,
    WrapAroundError,
    simulate,
)
from privacy.secagg.client import Advertised, ListSigned
from privacy.secagg.config import SessionConfig, check_threshold
from privacy.secagg.constants import Stage
from privacy.secagg.encoding import FixedPoint
from privacy.secagg.graph import Graph, check_graph, derive_graph
from privacy.secagg.messages import AdvertiseKeys, MaskedInput, UnmaskResponse, decode, key_set_digest
from privacy.secagg.server import Server
from privacy.secagg.simulation import Router, setup


def _rounds(router: Router, stages, downloads=None):
    """Run these stages honestly; return the server's messages opening the next one."""
    for stage in stages:
        downloads = router.server_round(stage, router.client_round(stage, downloads))
    return downloads


_UNTIL_CONSISTENCY = (Stage.ADVERTISE, Stage.SHARE, Stage.MASKED_INPUT)


# -- item 7: a floor on the number of inputs in any sum --------------------------------


def test_a_single_input_is_never_unmasked():
    with pytest.raises(ThresholdError, match="fewer than 2"):
        simulate([np.ones(3)], SecAggParams(threshold=2 / 3))
    with pytest.raises(ThresholdError, match="fewer than 2"):
        SecureAggregator(roster=[7]).aggregate({7: np.ones(3)}, purpose="round0/weights")
    assert simulate([np.ones(3), np.ones(3)], SecAggParams(threshold=2 / 3)).included == (0, 1)


def test_an_instance_with_fewer_participants_than_the_roster_threshold_is_refused():
    """The budget guard skipped clients: the threshold stays that of the roster (4 of 6)."""
    aggregator = SecureAggregator(roster=range(6), params=SecAggParams(threshold=2 / 3, clip=4.0))
    inputs = {c: np.full(3, float(c)) for c in range(6)}
    for few in ({0: inputs[0]}, {c: inputs[c] for c in (1, 3, 5)}):
        with pytest.raises(ThresholdError, match="no sum may cover fewer than 4"):
            aggregator.aggregate(few, purpose="round0/weights")
    four = aggregator.aggregate({c: inputs[c] for c in range(4)}, purpose="round1/weights")
    assert four.included == (0, 1, 2, 3)


def test_kmeans_iterations_never_sum_fewer_clients_than_the_federation_threshold():
    """Dropouts shrink the active set: 6 -> 4 -> 3 clients. The third sum must not happen."""
    rng = np.random.default_rng(0)
    clients = [KMeansClient(c, rng.normal(size=(3, 2))) for c in range(6)]
    drops = {"kmeans/iter1": {"masked_input": [0, 1]}, "kmeans/iter2": {"masked_input": [2]}}
    aggregator = SecureAggregator(
        roster=range(6),
        params=SecAggParams(threshold=2 / 3, clip=100.0),
        dropouts=lambda purpose, ids: drops.get(purpose, {}),
    )
    with pytest.raises(ThresholdError, match="3 clients sent masked inputs; no sum may cover fewer than 4"):
        secure_kmeans(clients, aggregator, rng.normal(size=(2, 2)), max_iter=5)
    assert aggregator.instances == 1


def test_clients_and_server_refuse_to_unmask_below_the_floor():
    """An instance of 4 of a federation of 6 (t = 4): a survivor list of 3 is refused."""
    inputs = [np.full(3, float(i)) for i in range(4)]
    deployment = setup(inputs, SecAggParams(threshold=2 / 3, clip=4.0), federation_size=6)
    assert (deployment.config.threshold, deployment.config.min_survivors) == (4, 4)
    downloads = _rounds(Router(deployment), _UNTIL_CONSISTENCY)
    for u in (0, 1, 2):  # the server claims client 3 dropped after ShareKeys
        lie = dataclasses.replace(decode(downloads[u]), survivors=(0, 1, 2)).encode()
        with pytest.raises(ThresholdError, match="3 clients are on the survivor list"):
            deployment.clients[u].handle(lie)
        assert not isinstance(deployment.clients[u].state, ListSigned)

    honest = setup(inputs, SecAggParams(threshold=2 / 3, clip=4.0), federation_size=6)
    with pytest.raises(ThresholdError, match="3 clients sent masked inputs"):
        Router(honest, {"masked_input": [3]}).run()
    assert honest.server.stage is Stage.MASKED_INPUT  # aborted before sending any survivor list


# -- item 8: sparse survivors split into pieces ------------------------------------------


class _LyingConfig(SessionConfig):
    """The server's copy of the parameters, minus its own floor and connectivity checks."""

    def require_floor(self, count, what):
        pass

    def require_unmaskable(self, graph, survivors, what):
        pass


def _lying_server(deployment) -> None:
    fields = {f.name: getattr(deployment.config, f.name) for f in dataclasses.fields(SessionConfig)}
    deployment.server.config = _LyingConfig(**fields)


def _shortest_cycle(graph: Graph, allowed: set[int]) -> set[int]:
    """The clients of a shortest cycle among ``allowed``: each has two neighbours on it."""
    best: list[int] | None = None
    for u in sorted(allowed):
        for v in sorted(graph.neighbours(u) & allowed):
            parent, frontier = {u: None}, [u]  # BFS from u to v without the edge u-v
            while frontier and v not in parent:
                reached = []
                for a in frontier:
                    for b in sorted(graph.neighbours(a) & allowed - parent.keys()):
                        if {a, b} != {u, v}:
                            parent[b] = a
                            reached.append(b)
                frontier = reached
            if v in parent:
                path = [v]
                while parent[path[-1]] is not None:
                    path.append(parent[path[-1]])
                best = path if best is None or len(path) < len(best) else best
    return set(best)


def _closure(graph: Graph, clients: set[int]) -> set[int]:
    return set().union(*(graph.holders(u) for u in clients))


_N, _SPARSE = 30, SecAggParams(threshold=0.6, graph="sparse", degree=4, clip=100.0)


def _sparse_after_advertise():
    deployment = setup([np.full(4, float(i)) for i in range(_N)], _SPARSE)
    assert (deployment.config.threshold, deployment.config.min_survivors) == (3, 18)
    downloads = _rounds(Router(deployment), [Stage.ADVERTISE])
    return deployment, deployment.server.topology.graph, downloads


def test_sparse_survivors_split_into_pieces_are_refused_by_every_client():
    """The attack: the server claims everyone but two far-apart cycles dropped at
    ShareKeys; each cycle keeps t = 3 holders per client, so each piece could be unmasked
    on its own. Every client of both pieces refuses to sign the survivor list."""
    deployment, graph, downloads = _sparse_after_advertise()
    first = _shortest_cycle(graph, set(range(_N)))
    second = _shortest_cycle(graph, set(range(_N)) - _closure(graph, first))
    pieces = first | second
    _lying_server(deployment)
    router = Router(deployment, {"share": sorted(set(range(_N)) - pieces)})
    downloads = _rounds(router, [Stage.SHARE, Stage.MASKED_INPUT], downloads)
    assert set(downloads) == pieces  # the lying server asks the pieces to sign
    for u in sorted(pieces):
        with pytest.raises(ThresholdError, match="no sum may cover fewer than 18"):
            deployment.clients[u].handle(downloads[u])


def _disconnecting_survivors(graph: Graph) -> tuple[set[int], tuple[int, ...]]:
    """A shortest cycle cut off from the rest: its outside neighbours dropped."""
    island = _shortest_cycle(graph, set(range(_N)))
    cut = _closure(graph, island) - island
    return cut, tuple(sorted(set(range(_N)) - cut))


def test_a_disconnected_survivor_list_above_the_floor_is_refused_by_every_client():
    deployment, graph, downloads = _sparse_after_advertise()
    cut, survivors = _disconnecting_survivors(graph)
    assert len(survivors) >= 18
    downloads = _rounds(Router(deployment), [Stage.SHARE, Stage.MASKED_INPUT], downloads)
    for u in survivors:  # the server claims the cut dropped after ShareKeys
        lie = dataclasses.replace(decode(downloads[u]), survivors=survivors).encode()
        with pytest.raises(ThresholdError, match="not connected"):
            deployment.clients[u].handle(lie)


def test_the_server_refuses_to_unmask_disconnected_survivors():
    deployment, graph, downloads = _sparse_after_advertise()
    cut, survivors = _disconnecting_survivors(graph)
    router = Router(deployment, {"masked_input": sorted(cut)})
    with pytest.raises(ThresholdError, match="not connected"):
        _rounds(router, [Stage.SHARE, Stage.MASKED_INPUT], downloads)
    assert deployment.server.stage is Stage.MASKED_INPUT  # no survivor list went out


# -- item 9: clients check the graph and the encoding; nobody chooses the graph ---------


def _graph(holders) -> Graph:
    return Graph(tuple(frozenset(h) for h in holders), complete=False)


def test_an_irregular_or_asymmetric_graph_is_refused():
    """Client 0's neighbourhood of 5 has a majority of 3, the others' of 3 do not."""
    irregular = _graph([{0, 1, 2, 3, 4}, {0, 1, 2}, {0, 1, 2}, {0, 3, 4}, {0, 3, 4}])
    with pytest.raises(ConfigurationError, match="not regular"):
        check_graph(irregular)
    asymmetric = _graph([{0, 1, 2}, {1, 2, 3}, {2, 3, 0}, {3, 0, 1}])
    with pytest.raises(ConfigurationError, match="not symmetric"):
        check_graph(asymmetric)
    with pytest.raises(ConfigurationError, match="strict majority"):
        check_threshold(2, 4)  # run by every party on its derived graph's neighbourhoods


def test_a_disconnected_graph_is_refused_even_if_derived(monkeypatch):
    """Two disjoint K5: an honest run would reveal each half's sum. A client deriving the
    graph (in its own process: nothing cached) never accepts a disconnected one."""
    two_k5 = _graph([range(5)] * 5 + [range(5, 10)] * 5)
    with pytest.raises(ConfigurationError, match="not connected"):
        check_graph(two_k5)
    deployment = setup([np.ones(2)] * 10, SecAggParams(threshold=3, graph="sparse", degree=4))
    downloads = _rounds(Router(deployment), [Stage.ADVERTISE])
    derive_graph.cache_clear()
    monkeypatch.setattr("privacy.secagg.graph.random_regular_graph", lambda n, degree, seed: two_k5)
    for u in (0, 7):
        with pytest.raises(ConfigurationError, match="no connected 4-regular graph"):
            deployment.clients[u].handle(downloads[u])
        assert isinstance(deployment.clients[u].state, Advertised)  # nothing shared


def test_an_encoding_that_wraps_for_n_clients_is_refused():
    config = setup([np.ones(2)] * 3, SecAggParams(threshold=2)).config
    with pytest.raises(WrapAroundError):  # 3 * 8 * 2^30 > 2^31 - 1
        dataclasses.replace(config, encoding=FixedPoint(32, 8.0, 30))


def test_the_sparse_graph_comes_from_the_advertised_keys_not_the_server_seed():
    inputs = [np.ones(2)] * 12
    first, second = (simulate(inputs, SecAggParams(threshold=0.6, graph="sparse", degree=4), seed=7) for _ in range(2))
    assert first.graph != second.graph  # same seed, different graphs
    deployment = setup(inputs, SecAggParams(threshold=0.6, graph="sparse", degree=4), seed=7)
    router = Router(deployment)
    _rounds(router, [Stage.ADVERTISE, Stage.SHARE])
    server_view = ServerView(tuple(deployment.server.view)).decoded()
    advertised = [m.entry() for m in server_view if isinstance(m, AdvertiseKeys)]
    recomputed = derive_graph(12, 4, key_set_digest(deployment.config.session_id, advertised))
    assert recomputed == deployment.server.topology.graph
    assert all(client.state.topology == deployment.server.topology for client in deployment.clients)


# -- item 10: a re-run round cannot be unmasked for a second survivor set -----------------


def _logs(directory) -> dict[int, ParticipationLog]:
    return {c: ParticipationLog(directory / f"client{c}.json") for c in range(5)}


def test_a_resumed_round_is_not_unmasked_for_other_survivors(tmp_path, monkeypatch):
    """Without DP a re-run round uploads the same vectors: with client 4 gone the second
    time, the difference of the two sums would be client 4's upload exactly."""
    inputs = {c: np.linspace(-1, 1, 6) * (c + 1) for c in range(5)}
    options = {"roster": range(5), "params": SecAggParams(threshold=0.6, clip=8.0)}
    first = SecureAggregator(participation=_logs(tmp_path), **options).aggregate(inputs, purpose="round3/weights")
    assert first.included == (0, 1, 2, 3, 4)

    received: list[type] = []
    original = Server.receive

    def spy(self, raw, sender):  # test-only: what reaches the server
        received.append(type(decode(raw)))
        original(self, raw, sender)

    monkeypatch.setattr(Server, "receive", spy)
    resumed = SecureAggregator(participation=_logs(tmp_path), **options)  # a new process: logs read back
    resumed.schedule_dropouts({"masked_input": [4]})
    with pytest.raises(ParticipationConflict, match="round3/weights: this client already helped unmask"):
        resumed.aggregate(inputs, purpose="round3/weights")
    assert MaskedInput in received and UnmaskResponse not in received  # no second sum
    assert issubclass(ParticipationConflict, ThresholdError)  # fedskill.train skips the round

    again = resumed.aggregate(inputs, purpose="round3/weights")  # the same survivors: the same sum
    assert again.included == first.included and np.allclose(again.sum, first.sum)
    resumed.schedule_dropouts({"masked_input": [4]})
    assert resumed.aggregate(inputs, purpose="round4/weights").included == (0, 1, 2, 3)  # another purpose


def test_the_participation_log_is_atomic_json_and_refuses_a_corrupt_file(tmp_path):
    path = tmp_path / "secagg_participation.json"
    log = ParticipationLog(path)
    log.admit("round0/weights", [3, 1, 2])
    log.admit("round0/weights", (1, 2, 3))
    assert json.loads(path.read_text()) == {"format": 1, "purposes": {"round0/weights": [1, 2, 3]}}
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # the temporary file was renamed
    assert ParticipationLog(path).survivors("round0/weights") == (1, 2, 3)
    with pytest.raises(ParticipationConflict):
        ParticipationLog(path).admit("round0/weights", [1, 2])
    for text in ('{"format": 1, "purposes": {"r": [1, "2"]}}', "[]", '{"purposes": {}}', "{not json"):
        path.write_text(text)
        with pytest.raises(ParticipationLogError, match=f"^{path}: .*") as error:
            ParticipationLog(path)
        assert "\n" not in str(error.value)
    with pytest.raises(ConfigurationError, match=r"no participation log for roster clients \[4\]"):
        SecureAggregator(roster=range(5), participation={c: log for c in range(4)})


# -- item 11: reconstructed secrets are checked, a bad share traced to its holder; encodings --


def _unmask_uploads(drop=None):
    deployment = setup([np.full(4, float(i)) for i in range(5)], SecAggParams(threshold=3, clip=8.0))
    router = Router(deployment, drop)
    downloads = _rounds(router, [*_UNTIL_CONSISTENCY, Stage.CONSISTENCY])
    return deployment, router, router.client_round(Stage.UNMASK, downloads)


def _corrupt(raw: bytes, field: str, peer: int) -> bytes:
    response = decode(raw)
    shares = tuple(s._replace(share=s.share + 1) if s.peer == peer else s for s in getattr(response, field))
    return dataclasses.replace(response, **{field: shares}).encode()


def test_a_corrupted_self_mask_share_is_detected_and_its_holder_named():
    """It used to reconstruct a wrong b_3 and silently corrupt the sum."""
    deployment, router, uploads = _unmask_uploads()
    uploads[0] = _corrupt(uploads[0], "self_mask_shares", peer=3)
    with pytest.raises(
        ReconstructionError, match="self-mask seed of client 3 fails its check: corrupted share from holder 0$"
    ):
        router.server_round(Stage.UNMASK, uploads)


def test_a_corrupted_mask_key_share_is_traced_to_its_holder_too():
    deployment, router, uploads = _unmask_uploads({"masked_input": [4]})
    uploads[1] = _corrupt(uploads[1], "mask_key_shares", peer=4)
    with pytest.raises(
        ReconstructionError, match="mask key of client 4 fails its check: corrupted share from holder 1$"
    ):
        router.server_round(Stage.UNMASK, uploads)


def test_with_only_t_shares_the_failing_secret_is_still_named():
    deployment, router, uploads = _unmask_uploads({"unmask": [3, 4]})
    uploads[2] = _corrupt(uploads[2], "self_mask_shares", peer=0)
    with pytest.raises(
        ReconstructionError, match=r"self-mask seed of client 0 fails its check: .* holders \[0, 1, 2\]"
    ):
        router.server_round(Stage.UNMASK, uploads)


def test_the_commitment_is_signed_with_the_keys():
    deployment = setup([np.ones(2)] * 5, SecAggParams(threshold=3))
    downloads = _rounds(Router(deployment), [Stage.ADVERTISE])
    directory = decode(downloads[0])
    entries = tuple(e._replace(seed_commitment=bytes(32)) if e.client == 2 else e for e in directory.entries)
    with pytest.raises(BadSignature, match="client 2"):
        deployment.clients[0].handle(dataclasses.replace(directory, entries=entries).encode())


@pytest.mark.parametrize(
    "options", [{"clip": 1e-320}, {"clip": 1.0, "frac_bits": 2000}, {"clip": 1e300, "frac_bits": 100}]
)
def test_unusable_encodings_are_configuration_errors(options):
    """These raised a bare OverflowError from float arithmetic."""
    with pytest.raises(ConfigurationError):
        FixedPoint.for_clients(3, **options)
