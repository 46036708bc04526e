"""A lying or sloppy server: every refusal, with a typed error and no change of client state.

Each test runs an honest instance up to some stage, then plays the server: it alters,
forges, replays or misroutes what the server sends. The client must refuse with the
specific error, keep its state, and still accept the genuine message afterwards, after
which the instance completes with the exact sum.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from privacy.secagg import (
    BadSignature,
    BothSharesRequested,
    ConfigurationError,
    DecryptionError,
    InconsistentRequest,
    InputError,
    MalformedMessage,
    Misaddressed,
    ProtocolError,
    ReplayedMessage,
    SecAggError,
    SecAggParams,
    ThresholdError,
    WrongSession,
    WrongStage,
    crypto,
    simulate,
)
from privacy.secagg.constants import SERVER, Stage
from privacy.secagg.messages import (
    ListSignature,
    MaskedInput,
    SealedShares,
    ShareBundle,
    SignatureEntry,
    SurvivorList,
    UnmaskRequest,
    advertise_payload,
    decode,
    survivors_payload,
)
from privacy.secagg.simulation import Router, rounding_generator, setup

N, T, SEED = 5, 3, 21
VICTIM = 0


def _deployment(identities=None):
    inputs = [np.linspace(-1, 1, 8) * (i + 1) / N for i in range(N)]
    return setup(inputs, SecAggParams(threshold=T, clip=2.0), seed=SEED, identities=identities), inputs


def _run_until(deployment, stage: Stage) -> tuple[Router, dict[int, bytes]]:
    """Run honestly until the server has produced the messages that open ``stage``."""
    router, downloads = Router(deployment), None
    for current in Stage:
        if current is stage:
            return router, downloads
        downloads = router.server_round(current, router.client_round(current, downloads))
    raise AssertionError("unreachable")


def _finish(router: Router, stage: Stage, downloads: dict[int, bytes], inputs) -> None:
    """Complete the instance from ``stage`` with the genuine messages and check the sum."""
    for current in list(Stage)[stage - 1 :]:
        downloads = router.server_round(current, router.client_round(current, downloads))
    result = router.result(0.0)
    expected = sum(result.encoding.encode(inputs[i], rounding_generator(SEED, i))[0] for i in result.included)
    assert np.array_equal(result.integer_sum, expected)


def _refused(client, raw: bytes, error: type[SecAggError], match: str | None = None) -> None:
    state, accepted = client.state, client.accepted
    with pytest.raises(error, match=match):
        client.handle(raw)
    assert client.state is state and client.accepted == accepted


def _edit(raw: bytes, **changes) -> bytes:
    return dataclasses.replace(decode(raw), **changes).encode()


def _flip(data: bytes, position: int = -1) -> bytes:
    flipped = bytearray(data)
    flipped[position] ^= 0x01
    return bytes(flipped)


# -- AdvertiseKeys / ShareKeys: authenticated keys -------------------------------------


def test_forged_key_signature_is_refused():
    deployment, inputs = _deployment()
    router, downloads = _run_until(deployment, Stage.SHARE)
    directory = decode(downloads[VICTIM])
    forged = tuple(e._replace(signature=_flip(e.signature)) if e.client == 2 else e for e in directory.entries)
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], entries=forged), BadSignature, "client 2")
    _finish(router, Stage.SHARE, downloads, inputs)


def test_substituted_key_is_refused():
    """The server swaps in its own mask key for client 2 and signs with its own identity."""
    deployment, inputs = _deployment()
    router, downloads = _run_until(deployment, Stage.SHARE)
    attacker, mask_key = crypto.new_identity_key(), crypto.public_bytes(crypto.new_agreement_key())
    directory = decode(downloads[VICTIM])
    swapped = []
    for entry in directory.entries:
        if entry.client == 2:
            payload = advertise_payload(
                deployment.config.session_id, 2, entry.cipher_key, mask_key, entry.seed_commitment
            )
            entry = entry._replace(mask_key=mask_key, signature=crypto.sign(attacker, payload))
        swapped.append(entry)
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], entries=tuple(swapped)), BadSignature)
    _finish(router, Stage.SHARE, downloads, inputs)


def test_keys_replayed_from_another_session_are_refused():
    """Same long-term identities, earlier instance: its signed keys do not carry this session id."""
    identities = [crypto.new_identity_key() for _ in range(N)]
    deployment, inputs = _deployment(identities)
    earlier, _ = _deployment(identities)
    _, earlier_downloads = _run_until(earlier, Stage.SHARE)
    router, downloads = _run_until(deployment, Stage.SHARE)
    old_entry = decode(earlier_downloads[VICTIM]).entries[2]
    entries = tuple(old_entry if e.client == 2 else e for e in decode(downloads[VICTIM]).entries)
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], entries=entries), BadSignature, "client 2")
    _finish(router, Stage.SHARE, downloads, inputs)


def test_directory_without_own_keys_or_with_strangers_is_inconsistent():
    deployment, inputs = _deployment()
    router, downloads = _run_until(deployment, Stage.SHARE)
    entries = decode(downloads[VICTIM]).entries
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], entries=entries[1:]), InconsistentRequest)
    stranger = entries[1]._replace(client=9)
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], entries=entries + (stranger,)), InconsistentRequest)
    _finish(router, Stage.SHARE, downloads, inputs)


def test_too_few_keys_is_a_threshold_error():
    deployment, inputs = _deployment()
    router, downloads = _run_until(deployment, Stage.SHARE)
    entries = decode(downloads[VICTIM]).entries
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], entries=entries[: T - 1]), ThresholdError)
    _finish(router, Stage.SHARE, downloads, inputs)


# -- MaskedInput: authenticated share ciphertexts --------------------------------------


def test_tampered_share_ciphertext_is_refused():
    deployment, inputs = _deployment()
    router, downloads = _run_until(deployment, Stage.MASKED_INPUT)
    shares = decode(downloads[VICTIM]).shares
    tampered = (shares[0]._replace(ciphertext=_flip(shares[0].ciphertext, 20)),) + shares[1:]
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], shares=tampered), DecryptionError)
    _finish(router, Stage.MASKED_INPUT, downloads, inputs)


def test_share_relabelled_to_another_sender_is_refused():
    """Associated data binds the sender: swapping two senders' ciphertexts fails authentication."""
    deployment, inputs = _deployment()
    router, downloads = _run_until(deployment, Stage.MASKED_INPUT)
    a, b = decode(downloads[VICTIM]).shares[:2]
    swapped = (SealedShares(a.peer, b.ciphertext), SealedShares(b.peer, a.ciphertext))
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], shares=swapped), DecryptionError)
    _finish(router, Stage.MASKED_INPUT, downloads, inputs)


def test_share_from_a_non_neighbour_is_inconsistent():
    deployment, inputs = _deployment()
    router, downloads = _run_until(deployment, Stage.MASKED_INPUT)
    shares = decode(downloads[VICTIM]).shares
    stranger = (SealedShares(VICTIM, shares[0].ciphertext),) + shares[1:]  # "from itself"
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], shares=stranger), InconsistentRequest)
    _finish(router, Stage.MASKED_INPUT, downloads, inputs)


# -- ConsistencyCheck and Unmask: the lying-server attacks ------------------------------


def test_survivor_list_without_the_client_or_too_short_is_refused():
    deployment, inputs = _deployment()
    router, downloads = _run_until(deployment, Stage.CONSISTENCY)
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], survivors=(1, 2, 3, 4)), InconsistentRequest)
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], survivors=(0, 1)), ThresholdError)
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], survivors=(0, 1, 2, 3, 4, 7)), InconsistentRequest)
    _finish(router, Stage.CONSISTENCY, downloads, inputs)


def _unmask_stage():
    deployment, inputs = _deployment()
    router, downloads = _run_until(deployment, Stage.UNMASK)
    return deployment, inputs, router, downloads


def test_request_for_both_shares_of_one_peer_is_refused():
    deployment, inputs, router, downloads = _unmask_stage()
    request = decode(downloads[VICTIM])
    assert request.self_mask_peers == (0, 1, 2, 3, 4) and request.mask_key_peers == ()
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], mask_key_peers=(3,)), BothSharesRequested)
    _finish(router, Stage.UNMASK, downloads, inputs)


def test_key_share_of_a_listed_survivor_is_refused():
    """The classic attack: claim client 3 dropped to get its mask key, while unmasking its b."""
    deployment, inputs, router, downloads = _unmask_stage()
    _refused(
        deployment.clients[VICTIM],
        _edit(downloads[VICTIM], self_mask_peers=(0, 1, 2, 4), mask_key_peers=(3,)),
        InconsistentRequest,
        "mask-key share requested for a client on the signed survivor list",
    )
    _finish(router, Stage.UNMASK, downloads, inputs)


def test_never_both_shares_across_two_requests():
    """After revealing b-shares the client is done: a second request for key shares is refused."""
    deployment, inputs, router, downloads = _unmask_stage()
    client = deployment.clients[VICTIM]
    client.handle(downloads[VICTIM])
    second = _edit(downloads[VICTIM], self_mask_peers=(), mask_key_peers=(3,))
    _refused(client, second, WrongStage)
    _refused(client, downloads[VICTIM], ReplayedMessage)


def test_forged_survivor_list_signature_is_refused():
    deployment, inputs, router, downloads = _unmask_stage()
    signatures = decode(downloads[VICTIM]).signatures
    forged = (signatures[0]._replace(signature=_flip(signatures[0].signature)),) + signatures[1:]
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], signatures=forged), BadSignature)
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], signatures=signatures[: T - 1]), ThresholdError)
    _finish(router, Stage.UNMASK, downloads, inputs)


def test_inconsistent_survivor_lists_are_detected():
    """The server shows the victim a list without client 4 (to get 4's key share) and
    everyone else the true list. Signatures on the true list do not verify for the victim."""
    deployment, inputs = _deployment()
    router, downloads = _run_until(deployment, Stage.CONSISTENCY)
    victim = deployment.clients[VICTIM]
    lie = _edit(downloads[VICTIM], survivors=(0, 1, 2, 3))
    victim_signature = decode(victim.handle(lie)).signature
    others = {i: deployment.clients[i].handle(downloads[i]) for i in range(1, N)}
    true_signatures = tuple(SignatureEntry(i, decode(raw).signature) for i, raw in others.items())
    request = UnmaskRequest(
        deployment.config.session_id,
        SERVER,
        VICTIM,
        signatures=true_signatures[:T],
        self_mask_peers=(0, 1, 2, 3),
        mask_key_peers=(4,),
    )
    _refused(victim, request.encode(), BadSignature, "survivor list")
    only_own = dataclasses.replace(request, signatures=(SignatureEntry(VICTIM, victim_signature),))
    _refused(victim, only_own.encode(), ThresholdError, "valid signatures")
    # A signature from a client the lie says dropped is not accepted either.
    mixed = dataclasses.replace(request, signatures=(SignatureEntry(VICTIM, victim_signature), true_signatures[3]))
    _refused(victim, mixed.encode(), InconsistentRequest)


# -- envelope: replay, session, addressing, stage, malformed bytes ---------------------


def test_replayed_message_is_refused():
    deployment, inputs = _deployment()
    router, downloads = _run_until(deployment, Stage.SHARE)
    client = deployment.clients[VICTIM]
    client.handle(downloads[VICTIM])
    _refused(client, downloads[VICTIM], ReplayedMessage)


def test_message_from_another_session_is_refused():
    deployment, inputs = _deployment()
    other, _ = _deployment()
    router, downloads = _run_until(deployment, Stage.SHARE)
    _, other_downloads = _run_until(other, Stage.SHARE)
    _refused(deployment.clients[VICTIM], other_downloads[VICTIM], WrongSession)
    _finish(router, Stage.SHARE, downloads, inputs)


def test_misaddressed_messages_are_refused():
    deployment, inputs = _deployment()
    router, downloads = _run_until(deployment, Stage.SHARE)
    _refused(deployment.clients[VICTIM], downloads[1], Misaddressed)
    _refused(deployment.clients[VICTIM], _edit(downloads[VICTIM], sender=3), Misaddressed)
    _finish(router, Stage.SHARE, downloads, inputs)


def test_message_for_another_stage_is_refused():
    deployment, inputs = _deployment()
    router, downloads = _run_until(deployment, Stage.SHARE)
    early = SurvivorList(deployment.config.session_id, SERVER, VICTIM, survivors=tuple(range(N)))
    _refused(deployment.clients[VICTIM], early.encode(), WrongStage)
    with pytest.raises(WrongStage):
        deployment.clients[VICTIM].advertise_keys()
    _finish(router, Stage.SHARE, downloads, inputs)


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_any_corruption_of_a_key_directory_is_refused(data):
    deployment, inputs = _deployment()
    _, downloads = _run_until(deployment, Stage.SHARE)
    raw = downloads[VICTIM]
    position = data.draw(st.integers(0, len(raw) - 1))
    mask = data.draw(st.integers(1, 255))
    corrupted = bytearray(raw)
    corrupted[position] ^= mask
    _refused(deployment.clients[VICTIM], bytes(corrupted), ProtocolError)
    _refused(deployment.clients[VICTIM], raw[:position], MalformedMessage)
    deployment.clients[VICTIM].handle(raw)


# -- the server's own checks -----------------------------------------------------------


def test_server_refuses_replays_impersonation_bad_vectors_and_forged_keys():
    deployment, inputs = _deployment()
    router = Router(deployment)
    uploads = router.client_round(Stage.ADVERTISE)
    server = deployment.server
    forged = _edit(uploads[1], signature=_flip(decode(uploads[1]).signature))
    with pytest.raises(BadSignature):
        server.receive(forged, 1)
    with pytest.raises(Misaddressed):
        server.receive(uploads[1], 2)  # client 1's message on client 2's channel
    server.receive(uploads[1], 1)
    with pytest.raises(ReplayedMessage):
        server.receive(uploads[1], 1)
    for sender in (0, 2, 3, 4):
        server.receive(uploads[sender], sender)
    downloads = server.close_stage()
    uploads = router.client_round(Stage.SHARE, downloads)
    downloads = router.server_round(Stage.SHARE, uploads)
    uploads = router.client_round(Stage.MASKED_INPUT, downloads)
    short = MaskedInput(deployment.config.session_id, 0, SERVER, vector=decode(uploads[0]).vector[:-1])
    with pytest.raises(MalformedMessage, match="masked vector"):
        server.receive(short.encode(), 0)
    with pytest.raises(WrongStage):
        server.receive(ListSignature(deployment.config.session_id, 0, SERVER, signature=bytes(64)).encode(), 0)
    with pytest.raises(WrongStage, match="not a message the server collects"):  # was a bare KeyError
        server.receive(ShareBundle(deployment.config.session_id, 0, SERVER, shares=()).encode(), 0)
    _finish_from_uploads(router, Stage.MASKED_INPUT, uploads, inputs)


def _finish_from_uploads(router, stage, uploads, inputs):
    downloads = router.server_round(stage, uploads)
    _finish(router, Stage(stage + 1), downloads, inputs)


def test_survivor_list_payload_binds_session_key_set_and_list():
    session, keys = bytes(16), bytes(32)
    payload = survivors_payload(session, keys, (0, 1, 2))
    assert payload != survivors_payload(session, keys, (0, 1, 3))
    assert payload != survivors_payload(bytes([1]) * 16, keys, (0, 1, 2))
    assert payload != survivors_payload(session, bytes([1]) * 32, (0, 1, 2))


# -- what a caller passes to simulate ----------------------------------------------------

_VECTOR = np.linspace(-1, 1, 4)


@pytest.mark.parametrize(
    ("inputs", "match"),
    [
        ("abcd", r"^inputs must be a sequence of vectors, one per client, not a str"),
        (b"abcd", r"^inputs must be a sequence of vectors, one per client, not a bytes"),
        ([_VECTOR, "abcd", _VECTOR], r"^inputs\[1\] must be a vector of numbers, not a str"),
        ([_VECTOR, _VECTOR, ["0.5", "1", "2", "3"]], r"^inputs\[2\] must be a vector of numbers, not strings"),
        ([np.array([1.0, "x", 2.0, 3.0], dtype=object)] * 3, r"^inputs\[0\] must be a vector of numbers"),
        ([_VECTOR, _VECTOR, _VECTOR.astype(complex)], r"^inputs\[2\] must be a vector of numbers, not complex128"),
    ],
)
def test_inputs_that_are_not_vectors_of_numbers_are_an_input_error(inputs, match):
    """A string was an untyped ValueError; numeric strings were converted, complex values cut."""
    with pytest.raises(InputError, match=match):
        simulate(inputs, SecAggParams(threshold=2))


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"params": "threshold=2"}, r"^params must be a SecAggParams, not a str"),
        ({"federation_size": "3"}, r"^federation_size must be a whole number of clients, not '3'"),
        ({"federation_size": 3.0}, r"^federation_size must be a whole number of clients, not 3.0"),
        ({"seed": "7"}, r"^seed must be None or a non-negative whole number, not '7'"),
        ({"seed": -1}, r"^seed must be None or a non-negative whole number, not -1"),
        ({"drop": "advertise"}, r"^drop must map stage labels to clients, not a str"),
        ({"drop": {"share": "12"}}, r"^drop\['share'\] must be client indices, not a str"),
        ({"drop": {"share": ["1"]}}, r"^drop\['share'\] must be client indices, not '1'"),
        ({"drop": {"share": [1.5]}}, r"^drop\['share'\] must be client indices, not 1.5"),
    ],
)
def test_options_of_the_wrong_type_are_a_configuration_error(options, match):
    """Each was an untyped ValueError, TypeError or AttributeError, or ("12") read as clients 1 and 2."""
    arguments = {"params": SecAggParams(threshold=2), **options}
    params = arguments.pop("params")
    with pytest.raises(ConfigurationError, match=match):
        simulate([_VECTOR] * 3, params, **arguments)


def test_well_typed_options_still_run():
    result = simulate(
        [_VECTOR] * 3, SecAggParams(threshold=2), federation_size=np.int64(3), seed=np.uint32(0), drop={"unmask": (2,)}
    )
    assert result.included == (0, 1, 2)
    np.testing.assert_allclose(result.sum, 3 * _VECTOR, atol=result.quantization_bound)
