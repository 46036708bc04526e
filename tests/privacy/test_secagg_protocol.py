"""End-to-end behaviour of secure aggregation: exact sums under dropouts, what the server sees."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from scipy import stats

from privacy.aggregation import PlaintextAggregator
from privacy.secagg import (
    BadSignature,
    ConfigurationError,
    InputError,
    SecAggParams,
    SecureAggregator,
    ServerView,
    ThresholdError,
    WrapAroundError,
    crypto,
    rounding_generator,
    simulate,
)
from privacy.secagg.client import Finished
from privacy.secagg.constants import STAGE_LABELS
from privacy.secagg.graph import Graph
from privacy.secagg.messages import AdvertiseKeys, MaskedInput, UnmaskRequest, decode
from privacy.secagg.simulation import Router, setup

_NEVER = "never"  # a client that never drops


def _expected_outcome(graph: Graph, t: int, floor: int, fate: list[str]) -> tuple[int, ...] | None:
    """Independent oracle: the included clients, or None if the instance must abort.

    Mirrors the protocol's rules in their simplest form: clients that are present at a
    stage; before masking, clients with fewer than t live holders count as dropped; no
    stage may go on with fewer than ``floor`` clients, and the survivors must be connected.
    """
    n = graph.num_clients

    def present_after(stage: str) -> set[int]:
        cut = STAGE_LABELS.index(stage)
        return {u for u in range(n) if fate[u] == _NEVER or STAGE_LABELS.index(fate[u]) > cut}

    def prune(alive: set[int]) -> set[int]:
        while weak := {u for u in alive if len(graph.holders(u) & alive) < t}:
            alive = alive - weak
        return alive

    def connected(clients: set[int]) -> bool:
        reached = {min(clients)}
        while grown := {v for u in reached for v in graph.holders(u) & clients} - reached:
            reached |= grown
        return reached == clients

    u1 = prune(present_after("advertise"))
    u2 = prune(u1 & present_after("share"))
    u3 = u2 & present_after("masked_input")
    if min(len(u1), len(u2), len(u3)) < floor or not connected(u3):
        return None
    u4 = u3 & present_after("consistency")
    asked = {u for u in u4 if len(graph.holders(u) & u4) >= t}
    u5 = asked & present_after("unmask")
    if any(len(graph.holders(v) & u5) < t for v in u2):
        return None
    return tuple(sorted(u3))


def _encoded(result, inputs, seed, clients):
    total = np.zeros(len(inputs[0]), dtype=result.encoding.dtype)
    for i in clients:
        total += result.encoding.encode(inputs[i], rounding_generator(seed, i))[0]
    return total


@st.composite
def _instances(draw, graph: str):
    n = draw(st.integers(1, 9) if graph == "complete" else st.integers(6, 16))
    degree = None
    if graph == "sparse":
        degree = draw(st.integers(2, n - 2).filter(lambda k: k * n % 2 == 0))
    holders = n if graph == "complete" else degree + 1
    threshold = draw(st.integers(holders // 2 + 1, holders))
    length = draw(st.integers(1, 24))
    bits = draw(st.sampled_from([32, 64]))
    clip = draw(st.sampled_from([1.0, 10.0]))
    values = st.floats(-2 * clip, 2 * clip, allow_nan=False)
    inputs = [np.array(draw(st.lists(values, min_size=length, max_size=length))) for _ in range(n)]
    fate = draw(st.lists(st.sampled_from([_NEVER] * 10 + list(STAGE_LABELS)), min_size=n, max_size=n))
    return dict(graph=graph, degree=degree, threshold=threshold, bits=bits, clip=clip), inputs, fate


@pytest.mark.slow  # about 5 s (complete) and 10 s (sparse)
@pytest.mark.parametrize("graph", ["complete", "sparse"])
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), seed=st.integers(0, 2**31))
def test_sum_is_exact_over_dropout_patterns_or_aborts(graph, data, seed):
    options, inputs, fate = data.draw(_instances(graph))
    drop = {stage: [u for u, f in enumerate(fate) if f == stage] for stage in STAGE_LABELS}
    if len(inputs) < 2:  # a sum of one input is never unmasked
        with pytest.raises(ThresholdError):
            setup(inputs, SecAggParams(**options), seed=seed)
        return
    deployment = setup(inputs, SecAggParams(**options), seed=seed)
    config = deployment.config
    try:
        result = Router(deployment, drop).run()
    except ThresholdError:
        result = None
    event(f"{options['graph']} {'aborted' if result is None else 'completed'}")
    # Anyone can rebuild the graph from the advertised keys in the server's view.
    advertised = [
        m.entry() for m in ServerView(tuple(deployment.server.view)).decoded() if isinstance(m, AdvertiseKeys)
    ]
    graph = config.topology(advertised).graph
    assert result is None or graph == result.graph
    expected = _expected_outcome(graph, config.threshold, config.min_survivors, fate)
    if result is None:
        assert expected is None
        return
    assert result.included == expected
    assert np.array_equal(result.integer_sum, _encoded(result, inputs, seed, result.included))
    reference = np.sum([np.clip(inputs[i], -options["clip"], options["clip"]) for i in result.included], axis=0)
    float_slack = 4 * len(inputs) * np.finfo(float).eps * options["clip"] * len(inputs)
    assert np.all(np.abs(result.sum - reference) <= result.quantization_bound + float_slack)
    clipped = [
        int(np.sum(np.abs(inputs[i]) > options["clip"])) if i in result.included else None for i in range(len(inputs))
    ]
    assert all(c is None or c == e for c, e in zip(clipped, result.clip_events))


@pytest.mark.parametrize("stage", STAGE_LABELS)
def test_every_stage_tolerates_dropouts_and_the_sum_covers_masked_inputs(stage):
    rng = np.random.default_rng(0)
    inputs = [rng.uniform(-1, 1, 16) for _ in range(10)]
    result = simulate(inputs, SecAggParams(threshold=6), drop={stage: [2, 7]}, seed=5)
    expected = (
        [i for i in range(10) if i not in (2, 7)]
        if stage in ("advertise", "share", "masked_input")
        else list(range(10))
    )
    assert result.included == tuple(expected)
    assert np.array_equal(result.integer_sum, _encoded(result, inputs, 5, expected))


@pytest.mark.parametrize("stage", STAGE_LABELS)
def test_below_threshold_aborts_before_anyone_is_asked_to_unmask(stage):
    inputs = [np.ones(4)] * 7
    deployment = setup(inputs, SecAggParams(threshold=5))
    with pytest.raises(ThresholdError):
        Router(deployment, {stage: [0, 1, 2]}).run()
    if stage != "unmask":  # the server could not know in advance who would vanish during unmask
        assert not any(isinstance(decode(m), UnmaskRequest) for m in deployment.server.view)
        assert not any(isinstance(c.state, Finished) for c in deployment.clients)  # nobody revealed a share


def test_sparse_graph_at_scale_is_exact():
    rng = np.random.default_rng(1)
    inputs = [rng.uniform(-1, 1, 8) for _ in range(60)]
    drop = {"share": [1, 2], "masked_input": [3, 4, 5], "unmask": [6]}
    result = simulate(inputs, SecAggParams(threshold=0.6, graph="sparse"), drop=drop, seed=2)
    assert not result.graph.complete and result.graph.neighbourhood_size == 2 * 9 + 1
    assert result.included == tuple(i for i in range(60) if i not in (1, 2, 3, 4, 5))
    assert np.array_equal(result.integer_sum, _encoded(result, inputs, 2, result.included))


# -- what the server sees -------------------------------------------------------------


def _masked_vectors(result) -> dict[int, np.ndarray]:
    return {m.sender: m.vector for m in result.server_view.decoded() if isinstance(m, MaskedInput)}


def test_masked_vectors_are_uniform_bytes_and_uncorrelated_with_inputs():
    d = 4096
    ramp = np.linspace(-1, 1, d)
    inputs = [np.zeros(d), ramp, np.full(d, 0.5), -ramp, np.zeros(d)]
    result = simulate(inputs, SecAggParams(threshold=3, clip=1.0), seed=0)
    masked = _masked_vectors(result)
    assert len(masked) == 5
    for client, vector in masked.items():
        counts = np.bincount(np.frombuffer(vector.tobytes(), dtype=np.uint8), minlength=256)
        assert stats.chisquare(counts).pvalue > 1e-6, client
        words = vector.astype(np.float64) / 2.0**64
        if np.std(inputs[client]) > 0:
            assert abs(np.corrcoef(words, inputs[client])[0, 1]) < 6 / np.sqrt(d)
    # Sanity: the same test flags an unmasked encoding.
    plain = result.encoding.encode(ramp, np.random.default_rng(0))[0]
    counts = np.bincount(np.frombuffer(plain.tobytes(), dtype=np.uint8), minlength=256)
    assert stats.chisquare(counts).pvalue < 1e-6


def test_masks_do_not_derive_from_the_seed():
    inputs = [np.linspace(0, 1, 64)] * 4
    first, second = (simulate(inputs, SecAggParams(threshold=3), seed=11) for _ in range(2))
    assert np.array_equal(first.integer_sum, second.integer_sum)  # same public rounding
    for client, vector in _masked_vectors(first).items():
        assert not np.array_equal(vector, _masked_vectors(second)[client])

    def keys(result):
        return {m.cipher_key for m in result.server_view.decoded() if isinstance(m, AdvertiseKeys)}

    assert not keys(first) & keys(second)


def test_server_view_round_trips_and_never_holds_an_unmasked_input():
    rng = np.random.default_rng(3)
    inputs = [rng.uniform(-1, 1, 32) for _ in range(5)]
    result = simulate(inputs, SecAggParams(threshold=3), drop={"masked_input": [4]}, seed=9)
    restored = ServerView.from_bytes(result.server_view.to_bytes())
    assert restored.messages == result.server_view.messages
    assert len(restored) == 5 + 5 + 4 + 4 + 4  # one message per client per stage it took part in
    for client, vector in _masked_vectors(result).items():
        assert not np.array_equal(vector, result.encoding.encode(inputs[client], rounding_generator(9, client))[0])


def test_traffic_and_timings_are_reported():
    result = simulate([np.ones(100)] * 4, SecAggParams(threshold=3), drop={"share": [3]})
    assert result.traffic.client_sent[3] > 0 and result.traffic.client_received[3] == 0  # gone before its directory
    assert result.traffic.client_sent[0] > 100 * 8 and result.traffic.server_received == sum(result.traffic.client_sent)
    assert result.traffic.server_sent > sum(result.traffic.client_received)
    assert set(result.timings.client) == set(STAGE_LABELS) == set(result.timings.server)
    assert result.timings.total >= sum(result.timings.server.values())
    assert result.masking[3] is None and result.masking[0].keystreams == 3


def test_configuration_errors():
    with pytest.raises(ConfigurationError, match="strict majority"):
        simulate([np.ones(2)] * 6, SecAggParams(threshold=3))
    with pytest.raises(ConfigurationError, match="unknown stage"):
        simulate([np.ones(2)] * 3, SecAggParams(threshold=2), drop={"lunch": [0]})
    with pytest.raises(InputError):
        simulate([np.ones(2), np.ones(3)], SecAggParams(threshold=2))
    with pytest.raises(InputError):
        simulate([np.array([np.nan, 1.0])] * 2, SecAggParams(threshold=2))
    with pytest.raises(WrapAroundError, match="wraps around"):
        simulate([np.ones(2)] * 200, SecAggParams(threshold=0.6, bits=32, clip=1000.0, frac_bits=24))


# -- SecureAggregator -----------------------------------------------------------------


def test_secure_aggregator_matches_plaintext_and_maps_ids():
    rng = np.random.default_rng(4)
    inputs = {cid: rng.uniform(-3, 3, 20) for cid in (42, 7, 1000, 3, 19)}
    instances = []
    aggregator = SecureAggregator(
        roster=sorted(inputs),
        params=SecAggParams(clip=4.0),
        on_instance=lambda purpose, ids, r: instances.append((purpose, ids, r)),
    )
    secure = aggregator.aggregate(inputs, purpose="weights")
    plain = PlaintextAggregator().aggregate(inputs, purpose="weights")
    assert secure.included == plain.included == (3, 7, 19, 42, 1000)
    assert np.all(np.abs(secure.sum - plain.sum) <= aggregator.quantization_bound(5) + 1e-12)
    ((purpose, ids, result),) = instances
    assert purpose == "weights" and ids == (3, 7, 19, 42, 1000) and len(result.server_view) > 0

    aggregator.schedule_dropouts({"masked_input": [42]})
    partial = aggregator.aggregate(inputs, purpose="counts")
    assert partial.included == (3, 7, 19, 1000)
    assert aggregator.aggregate(inputs, purpose="again").included == plain.included  # schedule was one-off
    first, second = instances[0][2], instances[1][2]
    assert first.roster == second.roster and first.session_id != second.session_id  # long-term identities
    assert first.threshold == second.threshold == 4


def test_secure_aggregator_signs_with_the_given_identities_and_verifies_the_given_public_keys():
    identities = {cid: crypto.new_identity_key() for cid in (5, 8, 13, 21)}
    public_keys = {cid: crypto.public_bytes(key) for cid, key in identities.items()}
    inputs = {cid: np.array([cid, -1.0, 0.5 * cid]) for cid in identities}  # on the fixed-point grid: exact
    instances = []
    aggregator = SecureAggregator(
        roster=sorted(identities),
        identities=identities,
        public_keys=public_keys,
        on_instance=lambda purpose, ids, r: instances.append(r),
    )
    result = aggregator.aggregate(inputs, purpose="weights")
    assert np.array_equal(result.sum, np.sum(list(inputs.values()), axis=0)) and result.included == (5, 8, 13, 21)
    assert instances[0].roster == tuple(public_keys[cid] for cid in (5, 8, 13, 21))

    # The roster lists another key for client 13: its signature no longer verifies.
    forged = public_keys | {13: crypto.public_bytes(crypto.new_identity_key())}
    impostor = SecureAggregator(roster=sorted(identities), identities=identities, public_keys=forged)
    with pytest.raises(BadSignature, match="advertised keys"):
        impostor.aggregate(inputs, purpose="weights")
    with pytest.raises(ConfigurationError, match="identities are for client ids"):
        SecureAggregator(roster=[5, 8, 13, 21, 34], identities=identities)
    with pytest.raises(ConfigurationError, match="public keys are for client ids"):
        SecureAggregator(roster=sorted(identities), public_keys={5: public_keys[5]})


def test_secure_aggregator_sparse_graph():
    rng = np.random.default_rng(6)
    inputs = {cid: rng.uniform(-1, 1, 5) for cid in range(100, 124)}
    aggregator = SecureAggregator(
        roster=sorted(inputs), params=SecAggParams(graph="sparse", degree=8, clip=1.0), seed=3
    )
    aggregator.schedule_dropouts({"share": [101], "unmask": [110]})
    result = aggregator.aggregate(inputs, purpose="prototypes")
    assert result.included == tuple(cid for cid in range(100, 124) if cid != 101)
    expected = np.sum([inputs[cid] for cid in result.included], axis=0)
    assert np.all(np.abs(result.sum - expected) <= aggregator.quantization_bound(24) + 1e-12)


def test_secure_aggregator_dropout_hook_and_abort():
    inputs = {cid: np.ones(3) for cid in range(6)}
    aggregator = SecureAggregator(
        roster=range(6), params=SecAggParams(threshold=4), dropouts=lambda purpose, ids: {"unmask": ids[:3]}
    )
    with pytest.raises(ThresholdError):
        aggregator.aggregate(inputs, purpose="weights")
    with pytest.raises(ConfigurationError):
        SecureAggregator(roster=range(6), dropouts=lambda p, ids: {"share": [99]}).aggregate(inputs, purpose="weights")
    with pytest.raises(ConfigurationError, match="not in the roster"):
        SecureAggregator(roster=range(5)).aggregate(inputs, purpose="weights")
    with pytest.raises(ConfigurationError, match="strict majority"):
        SecureAggregator(roster=range(6), params=SecAggParams(threshold=3))
    with pytest.raises(InputError):
        SecureAggregator(roster=range(6)).aggregate({}, purpose="weights")
