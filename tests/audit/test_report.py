"""The privacy-budget report: valid HTML with the plot embedded, JSON with the numbers, Markdown."""

import base64
import json
import re
import struct
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest

from audit.report import write_report
from audit.run_dir import open_run

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
VOID = {"meta", "img", "br", "hr", "link", "input"}
CHROMIUM = Path("/usr/bin/chromium")


class StrictHTML(HTMLParser):
    """Records tags, table cells and images; fails on any tag closed out of order."""

    def __init__(self) -> None:
        super().__init__()
        self.open: list[str] = []
        self.images: list[str] = []
        self.cells: list[str] = []
        self._in_cell = False

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.images.append(dict(attrs)["src"])
        if tag not in VOID:
            self.open.append(tag)
        self._in_cell = tag == "td"

    def handle_endtag(self, tag):
        assert self.open and self.open[-1] == tag, f"</{tag}> closes <{self.open[-1] if self.open else None}>"
        self.open.pop()

    def handle_data(self, data):
        if self._in_cell:
            self.cells.append(data)
            self._in_cell = False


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


def test_the_json_report_carries_the_numbers(private_run):
    report = json.loads(write_report(open_run(private_run), "json", None))
    assert report["private"] and report["privacy_unit"] == "trajectory"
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
    assert "![Cumulative epsilon per round" in text and "(report.png)" in text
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
