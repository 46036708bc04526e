"""Explanations in the audit: the ``explanation`` ledger kind follows run_end without breaking
check 1, and check 3 finds any segment or representation an explanation shows wherever it
appears in the server's view (a planted leak), as it does the projection's outputs."""

from __future__ import annotations

import base64
import shutil

import numpy as np
import pytest

from audit.checks import check_chain, check_projection
from audit.ledger import PrivacyLedger
from audit.run_dir import open_run
from audit.schema import LEDGER_FILE, ExplanationRecord, explanation_file

SHOWN = 7  # segment windows and representations in the synthetic explanation
M, D, H = 3, 4, 4  # window m x d, representation dimension h


def _explain(run, client: int = 0, number: int = 1) -> dict[str, np.ndarray]:
    """What ``fedskill-secure explain`` leaves in a run: its data file and its ledger entry."""
    rng = np.random.default_rng(100 + number)
    arrays = {
        "segment_windows": rng.normal(size=(SHOWN, M, D)).astype(np.float32),
        "representations": rng.normal(size=(SHOWN, H)),
    }
    data = run / explanation_file(client, number, ".npz")
    data.parent.mkdir(parents=True, exist_ok=True)
    np.savez(data, **arrays)
    PrivacyLedger(run / LEDGER_FILE).append_record(
        ExplanationRecord(
            client=client,
            trajectory=3,
            parts=["representation space", "prototypes", "trajectory", "usage", "training curves"],
            format="html",
            file=explanation_file(client, number, ".npz"),
            output=explanation_file(client, number, ".html"),
        )
    )
    return arrays


def _findings(verdict) -> list[str]:
    return [str(finding) for finding in verdict.findings]


def test_explanations_after_the_run_pass_checks_1_and_3(private_run):
    _explain(private_run, client=0, number=1)
    _explain(private_run, client=2, number=1)
    run = open_run(private_run)
    chain = check_chain(run)
    assert chain.passed and "run_start to run_end (then 2 read the finished run); head" in chain.reason, chain.reason
    projection = check_projection(run)
    assert projection.passed, projection.reason
    assert f"and {2 * 2 * SHOWN} vectors of 2 explanations absent from" in projection.reason


def test_a_representation_an_explanation_shows_in_a_decoded_sum_fails(private_run, files):
    shown = _explain(private_run)["representations"][4]
    view = files.view(private_run, 2)
    view["decoded_sum"][3 : 3 + shown.size] = shown.tolist()
    files.write_view(private_run, 2, view)
    verdict = check_projection(open_run(private_run))
    assert _findings(verdict) == [
        f"server_view/000002.json: decoded_sum[3:{3 + shown.size}]: equals client 0's explanation representation 4 "
        "(clients/0/explanations/0001.npz)"
    ]


def test_a_segment_window_an_explanation_shows_inside_a_message_fails(private_run, files):
    window = _explain(private_run, client=1, number=2)["segment_windows"][6]
    view = files.view(private_run, 0)
    index = next(i for i, message in enumerate(view["messages"]) if message["type"] == "MaskedInput")
    raw = bytearray(base64.b64decode(view["messages"][index]["bytes"]))
    raw[57 : 57 + window.nbytes] = window.tobytes()  # at an odd offset: the search does not assume alignment
    view["messages"][index]["bytes"] = base64.b64encode(bytes(raw)).decode()
    files.write_view(private_run, 0, view)
    assert _findings(check_projection(open_run(private_run))) == [
        f"server_view/000000.json: messages[{index}]: bytes from offset 57 are client 1's explanation segment "
        "window 6 (clients/1/explanations/0002.npz) as float32"
    ]


def test_a_shown_window_in_a_plaintext_upload_fails(plaintext_run, files):
    window = _explain(plaintext_run)["segment_windows"][0].reshape(-1)
    view = files.view(plaintext_run, 1)
    view["uploads"][2]["vector"][5 : 5 + window.size] = window.astype(np.float64).tolist()
    files.write_view(plaintext_run, 1, view)
    assert _findings(check_projection(open_run(plaintext_run))) == [
        f"server_view/000001.json: uploads[2].vector[5:{5 + window.size}]: equals client 0's explanation segment "
        "window 0 (clients/0/explanations/0001.npz)"
    ]


def test_an_explanation_before_the_run_ended_fails(private_run, files):
    _explain(private_run)

    def early(entries):
        *body, end, explanation = entries
        return [*body, explanation, end]

    files.rechain(private_run, early)
    line = len(files.ledger_lines(private_run)) - 1
    assert check_chain(open_run(private_run)).passed
    assert _findings(check_projection(open_run(private_run))) == [
        f"ledger.jsonl:{line}: explanation of client 0 before run_end"
    ]


def test_an_explanation_of_a_client_without_a_projection_fails(private_run):
    _explain(private_run, client=7)
    line = len((private_run / LEDGER_FILE).read_bytes().splitlines())
    assert _findings(check_projection(open_run(private_run))) == [
        f"ledger.jsonl:{line}: explanation of client 7, which has no projection"
    ]


def test_a_missing_explanation_file_fails(private_run):
    _explain(private_run)
    shutil.rmtree(private_run / "clients" / "0" / "explanations")
    (finding,) = _findings(check_projection(open_run(private_run)))
    assert finding.startswith("clients/0/explanations/0001.npz: cannot read explanation outputs")


@pytest.mark.parametrize("kind", ["round", "projection"])
def test_only_explanations_may_follow_run_end(private_run, files, kind):
    def late(entries):
        late_entry = next(dict(e) for e in reversed(entries) if e["kind"] == kind)
        return entries + [late_entry]

    _explain(private_run)
    files.rechain(private_run, late)
    last = len(files.ledger_lines(private_run))
    verdict = check_chain(open_run(private_run))
    assert not verdict.passed
    assert _findings(verdict) == [
        f"ledger.jsonl:{last}: last entry is {kind!r}, not run_end: the run did not finish, or its ledger was cut short"
    ]
