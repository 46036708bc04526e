"""The privacy-budget report: valid HTML with the plot embedded, JSON with the numbers, Markdown."""

import base64
import dataclasses
import json
import re
import struct
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from audit.report import build_report, write_report
from audit.report.document import Facts, Figure, document, round_ranges
from audit.report.model import SecAggSummary
from audit.report.plot import RECOMPUTED, REPORTED, TARGET, epsilon_figure
from audit.report.statement import threat_model
from audit.run_dir import open_run
from audit.schema import PROJECTION_FILE, client_file

from .conftest import CLIENTS, DELTA, GIT_COMMIT, PUBLIC_UNITS, ROUNDS, SOFTWARE_VERSION

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
VOID = {"meta", "img", "br", "hr", "link", "input"}
CHROMIUM = Path("/usr/bin/chromium")


class StrictHTML(HTMLParser):
    """Records tags, table cells, header rows, images and the text; fails on any tag closed
    out of order."""

    def __init__(self) -> None:
        super().__init__()
        self.open: list[str] = []
        self.images: list[str] = []
        self.cells: list[str] = []
        self.header_rows: list[str] = []  # the text of each <thead>
        self.text: list[str] = []
        self._in_cell = False

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.images.append(dict(attrs)["src"])
        if tag == "thead":
            self.header_rows.append("")
        if tag not in VOID:
            self.open.append(tag)
        self._in_cell = tag == "td"

    def handle_endtag(self, tag):
        assert self.open and self.open[-1] == tag, f"</{tag}> closes <{self.open[-1] if self.open else None}>"
        self.open.pop()

    def handle_data(self, data):
        self.text.append(data)
        if "thead" in self.open:
            self.header_rows[-1] += data
        if self._in_cell:
            self.cells.append(data)
            self._in_cell = False


def _parsed_html(run: Path, tmp_path: Path) -> StrictHTML:
    out = tmp_path / "report.html"
    write_report(open_run(run), "html", out)
    parser = StrictHTML()
    parser.feed(out.read_text())
    parser.close()
    return parser


def _png_size(data: bytes) -> tuple[int, int]:
    assert data.startswith(PNG_SIGNATURE)
    length, kind = struct.unpack(">I4s", data[8:16])
    assert kind == b"IHDR" and length == 13
    return struct.unpack(">II", data[16:24])


def test_the_html_report_is_valid_and_embeds_the_epsilon_plot(private_run, tmp_path):
    out = tmp_path / "report.html"
    write_report(open_run(private_run), "html", out)
    parser = StrictHTML()
    parser.feed(out.read_text())
    parser.close()
    assert parser.open == []
    (image,) = parser.images
    assert image.startswith("data:image/png;base64,")
    width, height = _png_size(base64.b64decode(image.split(",", 1)[1], validate=True))
    assert width >= 400 and height >= 200
    # The per-client table: client 2's reported and recomputed epsilon, and its budget left.
    assert "4.484 / 4.484" in parser.cells and "3.516" in parser.cells
    text = out.read_text()
    for phrase in ("add/remove one trajectory", "Poisson", "What is not protected", "Hyperparameter tuning", "CSPRNG"):
        assert phrase in text


def test_the_html_report_has_no_backticks_and_no_empty_header_rows(private_run, tmp_path):
    parser = _parsed_html(private_run, tmp_path)
    assert "`" not in "".join(parser.text)
    assert parser.header_rows and all(row.strip() for row in parser.header_rows)


def test_the_report_says_when_and_with_what_software_the_run_was_made(private_run, tmp_path, files):
    parser = _parsed_html(private_run, tmp_path)
    text = " ".join(parser.text)
    assert "2026-12-17 00:00:00 UTC" in text
    assert f"fedskill-secure {SOFTWARE_VERSION}" in text and GIT_COMMIT in text
    report = json.loads(write_report(open_run(private_run), "json", None))
    assert report["started"] == "2026-12-17T00:00:00+00:00"
    assert (report["software_version"], report["git_commit"]) == (SOFTWARE_VERSION, GIT_COMMIT)

    def not_a_checkout(entries):
        entries[0]["git_commit"] = None
        return entries

    files.rechain(private_run, not_a_checkout)
    assert "- **git commit**: not recorded" in write_report(open_run(private_run), "md", None)


def test_the_report_lists_the_privacy_relevant_settings_and_public_sizes(private_run):
    report = build_report(open_run(private_run))
    settings = dict(next(block for block in document(report) if isinstance(block, Facts) and len(block.rows) > 10).rows)
    expected = {
        "target epsilon": "8.0",
        "delta": str(DELTA),
        "privacy unit": "trajectory",
        "each site's public size": f"{PUBLIC_UNITS} trajectories (declared, not counted)",
        "clipping norm": "1.0",
        "noise multiplier": "1.000",
        "sample rate": "per client: 0.05, 0.05, 0.08",
        "DP-SGD steps": "60",
        "clients": str(CLIENTS),
        "rounds": f"{ROUNDS} configured, {ROUNDS} in the ledger",
        "simulated dropout rate": "0.0",
        "secure aggregation": "on: threshold 0.6667 of the clients (t = 2), complete graph",
    }
    assert {label: settings.get(label) for label in expected} == expected
    assert settings["accountants"].startswith("trainer: opacus.prv; audit: dp_accounting")
    assert [c.public_units for c in report.clients] == [PUBLIC_UNITS] * CLIENTS
    assert re.search(
        rf"^\| 0 \| .* \| {PUBLIC_UNITS} \| all {ROUNDS} \|", write_report(open_run(private_run), "md", None), re.M
    )


def test_the_report_states_the_secure_aggregation_threat_model(private_run):
    text = write_report(open_run(private_run), "md", None)
    for phrase in (
        "t = 2 of the n = 3 clients",
        "no sum covers fewer than 2 clients",
        "up to t - 1 = 1 colluding clients",
        "as long as no client colludes with it",
        "Ed25519",
        "participation log",
        "a malicious client can spoil the sum, not learn more",
    ):
        assert phrase in text, phrase


def test_the_collusion_bound_follows_the_threshold():
    """A lying server is held off while at most 2t - n - 1 clients collude with it."""
    summary = SecAggSummary(
        enabled=True,
        federation_size=10,
        thresholds=(7,),
        graphs=("complete",),
        floor=7,
        instances=1,
        plaintext_instances=0,
        completed=1,
        aborted=(),
        dropouts=(),
        aborted_rounds=(),
        clip_events=0,
        settings=(),
    )
    (collusion,) = [item.text for item in threat_model(summary) if item.title == "Who may collude"]
    assert "up to t - 1 = 6 colluding clients" in collusion and "at most 3 clients collude with it" in collusion
    sparse = [item.text for item in threat_model(dataclasses.replace(summary, graphs=("sparse",)))]
    assert any("does not claim Bell et al." in text for text in sparse)
    (off,) = threat_model(dataclasses.replace(summary, enabled=False))
    assert "in the clear" in off.text


def test_rounds_taken_part_in_are_written_as_all_or_ranges():
    assert round_ranges(range(1, 41), 40) == "all 40"
    assert round_ranges([*range(1, 13), *range(14, 41)], 40) == "1-12, 14-40 (39 of 40)"
    assert round_ranges([3, 1, 2, 7], 8) == "1-3, 7 (4 of 8)"
    assert round_ranges([], 40) == "none"
    assert round_ranges([1, 2, None], 2) == "all 2; 1 without a round number"


def test_what_is_not_protected_names_the_projection_and_its_picture(private_run, files):
    # Client 1's five prototypes became three distinct training segments.
    arrays = files.projection(private_run, 1)
    np.savez(private_run / client_file(1, PROJECTION_FILE), **{**arrays, "segment_index": np.array([4, 4, 4, 7, 9])})
    report = build_report(open_run(private_run))
    (item,) = [item for item in report.statement if item.title == "What is not protected"]
    assert "clients/<id>/projection.npz" in item.text and "clients/<id>/prototypes.png" in item.text
    assert "clients/<id>/explanations/" in item.text and "clients/<id>/training_curves.jsonl" in item.text
    assert "Distinct training segments each client's files hold: client 0: 5, client 1: 3, client 2: 5." in item.text


def test_the_plot_draws_every_client_and_recomputation_visibly(private_run):
    """The three clients of the synthetic run have identical curves for clients 0 and 1: each
    gets its own panel, with the reported line and the recomputed one dashed with markers."""
    report = build_report(open_run(private_run))
    figure = epsilon_figure(report)
    panels = [axes for axes in figure.axes if axes.get_visible()]
    assert [axes.get_title() for axes in panels] == [f"client {c}" for c in range(CLIENTS)]
    for axes, client in zip(panels, report.clients):
        lines = {line.get_label(): line for line in axes.get_lines()}
        assert set(lines) == {REPORTED, RECOMPUTED, TARGET}
        rounds = [point.round for point in client.history]
        assert list(lines[REPORTED].get_xdata()) == list(lines[RECOMPUTED].get_xdata()) == rounds == [1, 2, 3]
        assert list(lines[REPORTED].get_ydata()) == [point.reported for point in client.history]
        assert lines[RECOMPUTED].get_linestyle() == "--" and lines[RECOMPUTED].get_marker() not in (None, "None", "")
        assert lines[REPORTED].get_linewidth() > lines[RECOMPUTED].get_linewidth()  # visible under the dashes
    (caption,) = [block.caption for block in document(report) if isinstance(block, Figure)]
    assert "one panel per client" in caption and "solid" in caption and "dashed" in caption


def test_the_json_report_carries_the_numbers(private_run):
    report = json.loads(write_report(open_run(private_run), "json", None))
    assert report["private"] and report["privacy_unit"] == "trajectory" and report["delta"] == DELTA
    client = report["clients"][2]
    assert client["rounds"] == [1, 2, 3] and client["steps"] == 60 and client["sample_rate"] == 0.08
    assert client["budget_left"] == pytest.approx(8.0 - max(client["epsilon"], client["epsilon_pld"]))
    assert [point["round"] for point in client["history"]] == [1, 2, 3]
    secagg = report["secagg"]
    assert secagg["instances"] == 6 and secagg["completed"] == 6
    assert {"stage": "masked_input", "dropouts": 1, "survived": 1} in secagg["dropouts"]
    assert [v["passed"] for v in report["verdicts"]] == [True] * 5


def test_the_markdown_report_links_its_plot(private_run, tmp_path):
    out = tmp_path / "report.md"
    text = write_report(open_run(private_run), "md", out)
    assert "![Cumulative epsilon after each round" in text and "(report.png)" in text
    assert (tmp_path / "report.png").read_bytes().startswith(PNG_SIGNATURE)
    assert re.search(r"^\| 2 \| 4\.484 / 4\.484 \| 1e-05 \|", text, re.MULTILINE)


def test_a_non_private_report_states_what_secure_aggregation_does_not_hide(private_run, files, tmp_path):
    def without_dp(entries):
        entries = [e for e in entries if e["kind"] not in ("dp_round", "decomposability_selftest")]
        entries[0]["privacy"] = {key: None for key in entries[0]["privacy"]}
        return entries

    files.rechain(private_run, without_dp)
    text = write_report(open_run(private_run), "md", None)
    assert "No epsilon applies to any client" in text
    assert "does not hide a single prototype" in text and "docs/secure_clustering.md" in text
    assert "![" not in text  # no epsilon, no plot


def test_a_failed_audit_lists_every_finding(plaintext_run):
    text = write_report(open_run(plaintext_run), "md", None)
    assert "| 4 masking | FAIL |" in text
    assert "| 4 masking | server_view/000005.json: plaintext instance" in text


@pytest.mark.skipif(not CHROMIUM.exists(), reason="no /usr/bin/chromium")
def test_chromium_renders_the_html_report(private_run, tmp_path):
    out = tmp_path / "report.html"
    write_report(open_run(private_run), "html", out)
    dom = subprocess.run(
        [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom", out.as_uri()],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    assert "<table>" in dom and "data:image/png;base64," in dom
