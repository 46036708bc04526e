"""Checks 1 to 5 on synthetic runs: each damage is caught, and named by file and line or item."""

import base64
import functools
import shutil

import numpy as np
import pytest

from audit.checks import (
    CHECKS,
    check_chain,
    check_epsilon,
    check_masking,
    check_projection,
    check_selftest,
    run_checks,
)
from audit.epsilon import tolerance
from audit.run_dir import open_run
from audit.schema import ROUND_NUMBER_FIELDS
from privacy.secagg.encoding import FixedPoint
from privacy.secagg.messages import MaskedInput, RevealedShare, UnmaskResponse, decode


def _findings(verdict) -> list[str]:
    return [str(finding) for finding in verdict.findings]


def _masked_inputs(view: dict) -> list[int]:
    return [i for i, message in enumerate(view["messages"]) if message["type"] == "MaskedInput"]


@pytest.mark.slow
def test_an_honest_private_run_passes_every_check(private_run):
    results = run_checks(open_run(private_run))
    assert [r.number for r in results] == [1, 2, 3, 4, 5] == [c.number for c in CHECKS]
    assert all(r.passed for r in results), [r.verdict.reason for r in results if not r.passed]


# -- 1. chain: round numbers (the chain itself: test_ledger.py, the fields: test_schema.py) -


def test_rounds_counted_from_zero_fail_check_1(plaintext_run, files):
    def from_zero(entries):
        for entry in entries:
            for name in ROUND_NUMBER_FIELDS:
                if name in entry:
                    entry[name] -= 1
        return entries

    files.rechain(plaintext_run, from_zero)
    findings = _findings(check_chain(open_run(plaintext_run)))
    # Round 0's entries, after run_start: two aggregations, then the round entry.
    assert findings == [f"ledger.jsonl:{line}: round is 0: rounds are numbered from 1" for line in (2, 3, 4)]


def test_a_round_number_that_goes_back_fails_check_1(plaintext_run, files):
    def back_to_one(entries):
        entries[-2]["after_round"] = 1  # the last projection, after round 3
        return entries

    files.rechain(plaintext_run, back_to_one)
    (finding,) = _findings(check_chain(open_run(plaintext_run)))
    assert finding.endswith("after_round is 1, after round 3: rounds never go back")


# -- 2. epsilon ---------------------------------------------------------------------------


@pytest.mark.slow
def test_a_recomputed_epsilon_above_the_target_fails(private_run, files):
    def lower_target(entries):
        for entry in entries:
            if entry["kind"] == "run_start":
                entry["privacy"]["target_epsilon"] = 2.0
            if entry["kind"] == "dp_round":
                entry["target_epsilon"] = 2.0
        return entries

    files.rechain(private_run, lower_target)  # the chain is valid: only the recomputation can tell
    verdict = check_epsilon(open_run(private_run))
    assert not verdict.passed
    # Client 0 passes 2.0 in round 2 (line 9); client 2, which samples more often, in round 1.
    assert verdict.reason.startswith("ledger.jsonl:9: client 0 round 2: PLD epsilon 2.4")
    assert "exceeds the target 2.0" in verdict.reason
    assert "ledger.jsonl:5: client 2 round 1" in "".join(_findings(verdict))


@pytest.mark.slow
def test_an_under_reported_epsilon_fails_with_both_numbers(private_run, files):
    def halve_client_1(entries):
        for entry in entries:
            if entry["kind"] == "dp_round" and entry["client"] == 1:
                entry["epsilon"] /= 2
        return entries

    files.rechain(private_run, halve_client_1)
    verdict = check_epsilon(open_run(private_run))
    assert not verdict.passed
    assert len(verdict.findings) == 3  # one per round
    assert verdict.reason.startswith("ledger.jsonl:4: client 1 round 1: reported epsilon 0.9")
    assert "(opacus.prv) but PLD recomputes 1.985 (tolerance 0.060)" in verdict.reason


@pytest.mark.slow
def test_an_accountant_reset_shows_as_a_mismatch(private_run, files):
    """A trainer that restarts its accountant reports round 3 as if it were round 1."""

    def reset(entries):
        first = {e["client"]: e["epsilon"] for e in entries if e["kind"] == "dp_round" and e["round"] == 1}
        for entry in entries:
            if entry["kind"] == "dp_round" and entry["round"] == 3:
                entry["epsilon"] = first[entry["client"]]
        return entries

    files.rechain(private_run, reset)
    findings = _findings(check_epsilon(open_run(private_run)))
    assert len(findings) == 3 and all("round 3: reported epsilon" in f for f in findings)


@pytest.mark.slow
def test_an_upload_without_accounted_training_fails(private_run, files):
    files.rechain(
        private_run,
        lambda entries: [e for e in entries if not (e["kind"] == "dp_round" and e["client"] == 0 and e["round"] == 2)],
    )
    findings = _findings(check_epsilon(open_run(private_run)))
    assert any("round 2: client 0 is in the aggregate without a dp_round entry that trained" in f for f in findings)
    assert any("total_steps 60, but the steps so far sum to 40" in f for f in findings)


@pytest.mark.parametrize("accountant", ["prv", "rdp"])
@pytest.mark.slow
def test_epsilons_reported_by_opacus_match_the_recomputation(private_run, files, accountant):
    """The trainer's accountants (Opacus PRV and RDP) agree with the audit within tolerance."""
    accountants = pytest.importorskip("opacus.accountants")
    cls = {"prv": accountants.PRVAccountant, "rdp": accountants.RDPAccountant}[accountant]

    @functools.lru_cache(maxsize=None)  # clients 0 and 1 have the same history
    def opacus_epsilon(noise_multiplier, sample_rate, total_steps, delta):
        opacus = cls()
        opacus.history = [(noise_multiplier, sample_rate, total_steps)]  # one mechanism: merged steps
        return opacus.get_epsilon(delta=delta)

    def opacus_epsilons(entries):
        for entry in entries:
            if entry["kind"] == "dp_round":
                entry["epsilon"] = opacus_epsilon(
                    entry["noise_multiplier"], entry["sample_rate"], entry["total_steps"], entry["delta"]
                )
                entry["accountant"] = f"opacus.{accountant}"
        return entries

    files.rechain(private_run, opacus_epsilons)
    verdict = check_epsilon(open_run(private_run))
    assert verdict.passed, verdict.reason
    assert f"(opacus.{accountant})" in verdict.reason


def test_tolerance_is_relative_with_an_absolute_floor():
    assert tolerance(8.0) == pytest.approx(0.24)
    assert tolerance(0.1) == pytest.approx(0.02)


# -- 3. projection ------------------------------------------------------------------------


def test_a_projected_prototype_in_a_decoded_sum_fails(private_run, files):
    prototype = files.projection(private_run, 1)["prototypes"][2]
    view = files.view(private_run, 0)
    view["decoded_sum"][10 : 10 + prototype.size] = prototype.tolist()
    files.write_view(private_run, 0, view)
    verdict = check_projection(open_run(private_run))
    assert not verdict.passed
    assert verdict.reason == (
        "server_view/000000.json: decoded_sum[10:14]: equals client 1's projected prototype 2 "
        "(clients/1/projection.npz)"
    )


def test_a_segment_window_inside_a_message_fails(private_run, files):
    window = files.projection(private_run, 0)["segment_windows"][3]  # float32, m x d
    view = files.view(private_run, 0)
    index = _masked_inputs(view)[1]
    raw = bytearray(base64.b64decode(view["messages"][index]["bytes"]))
    raw[100 : 100 + window.nbytes] = window.tobytes()
    view["messages"][index]["bytes"] = base64.b64encode(bytes(raw)).decode()
    files.write_view(private_run, 0, view)
    findings = _findings(check_projection(open_run(private_run)))
    assert findings == [
        f"server_view/000000.json: messages[{index}]: bytes from offset 100 are client 0's segment window 3 "
        "(clients/0/projection.npz) as float32"
    ]


def test_a_representation_in_a_plaintext_upload_fails(plaintext_run, files):
    representation = files.projection(plaintext_run, 2)["representations"][0]
    view = files.view(plaintext_run, 3)
    view["uploads"][1]["vector"][: representation.size] = representation.tolist()
    files.write_view(plaintext_run, 3, view)
    findings = _findings(check_projection(open_run(plaintext_run)))
    assert findings == [
        f"server_view/000003.json: uploads[1].vector[0:{representation.size}]: "
        "equals client 2's representation 0 (clients/2/projection.npz)"
    ]


def test_a_round_after_projection_fails(private_run, files):
    def late_round(entries):
        end = entries.pop()  # run_end
        return entries + [{"kind": "round", "round": 4, "included": [0, 1, 2], "skipped": False, "reason": None}, end]

    files.rechain(private_run, late_round)
    findings = _findings(check_projection(open_run(private_run)))
    line = len(files.ledger_lines(private_run)) - 1
    assert (
        f"ledger.jsonl:{line}: round entry after the projection at ledger.jsonl:{line - 3}: "
        "no round may follow projection" in findings
    )
    assert any("after_round is 3, but the last round is 4" in f for f in findings)


def test_a_second_projection_fails(private_run, files):
    def twice(entries):
        projection = next(e for e in entries if e["kind"] == "projection" and e["client"] == 1)
        return entries[:-1] + [dict(projection), entries[-1]]

    files.rechain(private_run, twice)
    findings = _findings(check_projection(open_run(private_run)))
    assert len(findings) == 1 and "client 1's projection ran again (first at ledger.jsonl:" in findings[0]


def test_a_missing_projection_file_fails(private_run):
    shutil.rmtree(private_run / "clients" / "0")
    findings = _findings(check_projection(open_run(private_run)))
    assert len(findings) == 1 and findings[0].startswith("clients/0/projection.npz: cannot read projection outputs")


def _as_model_kind(kind: str, keep_projections: bool):
    """A ledger edit: run_start names model ``kind``; the projection entries are dropped
    unless ``keep_projections``."""

    def edit(entries):
        entries[0]["config"]["model"] = {"kind": kind}
        return [e for e in entries if keep_projections or e["kind"] != "projection"]

    return edit


def test_a_run_of_a_model_without_prototypes_and_no_projection_is_not_applicable(plaintext_run, files):
    files.rechain(plaintext_run, _as_model_kind("bc", keep_projections=False))
    verdict = check_projection(open_run(plaintext_run))
    assert verdict.passed and verdict.reason == (
        "not applicable: the run's model (bc, model.kind in run_start's config) has no prototypes, so no client "
        "projected anything and there are no projected vectors to search for"
    )


def test_a_fedskill_run_without_its_projections_fails(plaintext_run, files):
    """The same ledger as above naming model fedskill: its clients owe a projection each."""
    files.rechain(plaintext_run, _as_model_kind("fedskill", keep_projections=False))
    findings = _findings(check_projection(open_run(plaintext_run)))
    assert findings == [
        f"ledger.jsonl: client {client} took part in the run but has no projection entry" for client in range(3)
    ]


def test_a_projection_in_a_run_of_a_model_without_prototypes_fails(plaintext_run, files):
    files.rechain(plaintext_run, _as_model_kind("convbc", keep_projections=True))
    findings = _findings(check_projection(open_run(plaintext_run)))
    assert len(findings) == 3
    assert all(f.endswith("a projection, but the run's model (convbc) has no prototypes") for f in findings)


# -- 4. masking ---------------------------------------------------------------------------


def _unmask(view: dict, index: int, length: int | None = None) -> None:
    """Replace a MaskedInput by the same message carrying the plain fixed-point encoding."""
    message = decode(base64.b64decode(view["messages"][index]["bytes"]))
    values = np.random.default_rng(1).normal(scale=0.3, size=length or message.vector.size)
    encoded, _ = FixedPoint.for_clients(3, clip=1e6).encode(values, np.random.default_rng(2))
    plain = MaskedInput(message.session_id, message.sender, message.recipient, vector=encoded)
    view["messages"][index]["bytes"] = base64.b64encode(plain.encode()).decode()


@pytest.mark.parametrize("instance", [0, 1], ids=["weights (long)", "kmeans statistics (short)"])
def test_an_unmasked_upload_fails(private_run, files, instance):
    view = files.view(private_run, instance)
    index = _masked_inputs(view)[2]
    _unmask(view, index)
    files.write_view(private_run, instance, view)
    verdict = check_masking(open_run(private_run))
    assert not verdict.passed and len(verdict.findings) == 1
    assert verdict.reason.startswith(
        f"server_view/{instance:06d}.json: messages[{index}]: MaskedInput from client 2 does not look masked: "
        "sign-extension excess"
    )


def test_a_plaintext_run_fails_naming_the_ledger_and_the_files(plaintext_run):
    findings = _findings(check_masking(open_run(plaintext_run)))
    assert findings[0] == "ledger.jsonl:1: secure aggregation was off (run_start.secagg is false)"
    assert (
        "ledger.jsonl:2: plaintext aggregation: the server held every upload of this instance in the clear" in findings
    )
    assert (
        "server_view/000000.json: plaintext instance: the server held 3 unmasked uploads (clients [0, 1, 2])"
        in findings
    )


def test_a_message_that_is_not_a_protocol_message_fails(private_run, files):
    view = files.view(private_run, 2)
    upload = np.random.default_rng(0).normal(size=50)
    # As the recorder writes bytes the server refused: no stage, no sender.
    view["messages"].append(
        {"stage": None, "sender": None, "type": "refused", "bytes": base64.b64encode(upload.tobytes()).decode()}
    )
    files.write_view(private_run, 2, view)
    findings = _findings(check_masking(open_run(private_run)))
    index = len(view["messages"]) - 1
    assert findings == [
        f"server_view/000002.json: messages[{index}]: not a valid protocol message (not a secure aggregation "
        "message (bad magic)): it cannot be shown to be masked"
    ]


def test_revealing_both_shares_of_a_client_fails(private_run, files):
    view = files.view(private_run, 0)
    session = bytes.fromhex(view["session"])
    # Client 1 reveals the mask-key share of client 2, whose self-mask shares were revealed too.
    forged = UnmaskResponse(session, 1, 0xFFFFFFFF, self_mask_shares=(), mask_key_shares=(RevealedShare(2, 12345),))
    view["messages"].append(
        {"stage": "unmask", "sender": 1, "type": "UnmaskResponse", "bytes": base64.b64encode(forged.encode()).decode()}
    )
    files.write_view(private_run, 0, view)
    findings = _findings(check_masking(open_run(private_run)))
    assert findings == [
        "server_view/000000.json: the server received both self-mask and mask-key shares of protocol index 2: "
        "it could remove all of that client's masks"
    ]


def test_a_sum_of_one_client_fails(private_run, files):
    view = files.view(private_run, 4)
    view["included"] = [0]
    files.write_view(private_run, 4, view)
    findings = _findings(check_masking(open_run(private_run)))
    assert findings == [
        "server_view/000004.json: decoded_sum: decoded over clients [0]: a sum of one is an individual upload"
    ]


def test_a_missing_server_view_file_fails(private_run):
    (private_run / "server_view" / "000003.json").unlink()
    findings = _findings(check_masking(open_run(private_run)))
    assert len(findings) == 1
    assert findings[0].endswith(
        "names server_view/000003.json, which is missing or unreadable: that view cannot be checked"
    )


def test_mislabelled_senders_fail(private_run, files):
    view = files.view(private_run, 0)
    index = _masked_inputs(view)[0]
    view["messages"][index]["sender"] = 1  # the header says client 0
    files.write_view(private_run, 0, view)
    findings = _findings(check_masking(open_run(private_run)))
    assert findings and findings[0].startswith(f"server_view/000000.json: messages[{index}]: sender 1 in the file")


# -- 5. self-test -------------------------------------------------------------------------


def test_a_failed_self_test_fails(private_run, files):
    def fail_it(entries):
        entries[1].update(passed=False, relative_change=0.25)
        return entries

    files.rechain(private_run, fail_it)
    verdict = check_selftest(open_run(private_run))
    assert not verdict.passed and verdict.reason.startswith("ledger.jsonl:2: self-test failed: relative change 0.25")


def test_a_self_test_that_missed_a_coupled_control_fails(private_run, files):
    def blind(entries):
        entries[1]["controls_detected"]["realised batch mean"] = False
        return entries

    files.rechain(private_run, blind)
    verdict = check_selftest(open_run(private_run))
    assert not verdict.passed and "could not see coupling: missed ['realised batch mean']" in verdict.reason


def test_a_missing_self_test_fails(private_run, files):
    files.rechain(private_run, lambda entries: [e for e in entries if e["kind"] != "decomposability_selftest"])
    verdict = check_selftest(open_run(private_run))
    assert not verdict.passed and "no decomposability_selftest entry" in verdict.reason


def test_non_private_runs_pass_the_dp_checks_as_not_applicable(plaintext_run):
    run = open_run(plaintext_run)
    for check in (check_epsilon, check_selftest):
        verdict = check(run)
        assert verdict.passed and verdict.reason.startswith("not applicable: non-private run (ledger.jsonl:1")


def test_a_run_that_does_not_declare_its_privacy_is_not_taken_as_non_private(plaintext_run, files):
    def undeclared(entries):
        del entries[0]["privacy"]
        return entries

    files.rechain(plaintext_run, undeclared)
    run = open_run(plaintext_run)
    for check in (check_epsilon, check_selftest):
        verdict = check(run)
        assert not verdict.passed
        assert (
            verdict.reason == "ledger.jsonl:1: run_start has no privacy block: cannot tell whether the run was private"
        )
