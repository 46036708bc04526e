"""A client written to bytes and read back between every stage runs the instance exactly as
in memory; configurations and snapshots refuse malformed bytes (privacy/secagg/snapshot.py)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from privacy.secagg import ConfigurationError, MalformedMessage, SecAggParams
from privacy.secagg.client import Client, SharesSent
from privacy.secagg.constants import Stage
from privacy.secagg.simulation import Router, rounding_generator, setup
from privacy.secagg.snapshot import decode_config, encode_config, restore_client, snapshot_client

SEED = 7


def _deployment(params: SecAggParams = SecAggParams(), n: int = 4, d: int = 50):
    rng = np.random.default_rng(0)
    inputs = [rng.normal(size=d) for _ in range(n)]
    return inputs, setup(inputs, params, seed=SEED, identities=None)


def _reborn(client: Client, data: np.ndarray) -> Client:
    """The client as a fresh process would rebuild it from its snapshot and its site's files."""
    return restore_client(
        snapshot_client(client),
        decode_config(encode_config(client.config)),
        client.index,
        client._identity,
        data,
        rounding_generator(SEED, client.index),
    )


@pytest.mark.parametrize("params", [SecAggParams(), SecAggParams(graph="sparse", degree=4, threshold=3)])
def test_config_round_trips(params):
    _, deployment = _deployment(params, n=7)
    config = deployment.config
    assert decode_config(encode_config(config)) == config


@pytest.mark.parametrize("drop", [{}, {"masked_input": [2]}, {"share": [0]}])
def test_a_client_restored_before_every_stage_gives_the_in_memory_sum(drop):
    inputs, deployment = _deployment()
    _, expected = _deployment()  # same inputs and rounding seed, all in memory
    router = Router(deployment, drop)
    downloads = None
    seeds_before_masking: dict[int, bytes] = {}
    for stage in Stage:
        deployment.clients = [_reborn(c, inputs[c.index]) for c in deployment.clients]
        if stage is Stage.MASKED_INPUT:
            seeds_before_masking = {
                c.index: c.state.self_mask_seed for c in deployment.clients if isinstance(c.state, SharesSent)
            }
        downloads = router.server_round(stage, router.client_round(stage, downloads))
        if stage is Stage.MASKED_INPUT:  # b_u is erased once the masked input is sent
            for c in deployment.clients:
                if c.index in seeds_before_masking and c.index not in drop.get("masked_input", []):
                    assert seeds_before_masking[c.index] not in snapshot_client(c)
    result = router.result(0.0)
    memory = Router(expected, drop).run()
    assert result.included == memory.included
    np.testing.assert_array_equal(result.integer_sum, memory.integer_sum)


def test_every_truncation_and_a_trailing_byte_are_refused():
    inputs, deployment = _deployment(n=3)
    router = Router(deployment)
    downloads = router.server_round(Stage.ADVERTISE, router.client_round(Stage.ADVERTISE))
    router.server_round(Stage.SHARE, router.client_round(Stage.SHARE, downloads))
    client = deployment.clients[0]
    raw = snapshot_client(client)
    config = client.config
    for cut in range(len(raw)):
        with pytest.raises(MalformedMessage):
            restore_client(raw[:cut], config, 0, client._identity, inputs[0], rounding_generator(SEED, 0))
    with pytest.raises(MalformedMessage):
        restore_client(raw + b"\0", config, 0, client._identity, inputs[0], rounding_generator(SEED, 0))
    encoded = encode_config(config)
    for cut in range(len(encoded)):
        with pytest.raises(MalformedMessage):
            decode_config(encoded[:cut])


def test_a_decoded_config_is_checked_like_a_built_one():
    _, deployment = _deployment(n=3)
    insecure = deployment.config
    object.__setattr__(insecure, "threshold_spec", 1)  # 1 of 3: not a majority
    with pytest.raises(ConfigurationError, match="strict majority"):
        decode_config(encode_config(insecure))


# From the end of a configuration: threshold kind u8 | value f64 | graph u8 | degree u32 |
# bits u8 | clip f64 | frac_bits u32 | length u32 (the module's format).
_THRESHOLD_KIND_FROM_END = 1 + 8 + 1 + 4 + 1 + 8 + 4 + 4


def _with_threshold(raw: bytes, kind: int, value: float) -> bytes:
    at = len(raw) - _THRESHOLD_KIND_FROM_END
    return raw[:at] + struct.pack(">Bd", kind, value) + raw[at + 9 :]


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 2.5])
def test_a_count_threshold_that_is_not_a_whole_number_is_a_configuration_error(value):
    """A NaN or infinite count was an untyped ValueError or OverflowError; 2.5 was read as 2."""
    _, deployment = _deployment(n=3)
    raw = encode_config(deployment.config)
    assert decode_config(_with_threshold(raw, 0, 2.0)).threshold_spec == 2  # the helper edits the right bytes
    with pytest.raises(ConfigurationError, match=r"^threshold count must be a whole number, not "):
        decode_config(_with_threshold(raw, 0, value))


@pytest.mark.parametrize("value", [math.nan, math.inf, 0.0, 1.5])
def test_a_fraction_threshold_outside_0_1_is_a_configuration_error(value):
    _, deployment = _deployment(n=3)
    raw = encode_config(deployment.config)
    with pytest.raises(ConfigurationError, match=r"^threshold must be a count or a fraction in \(0, 1\]"):
        decode_config(_with_threshold(raw, 1, value))
