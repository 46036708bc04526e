"""`fedskill-secure explain` on a finished run: the page and its figures, what it writes and
where, the ledger entry the audit accepts, and its refusals (one line, exit code 2, nothing
written)."""

from __future__ import annotations

import base64
import hashlib
import io
import os
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from audit import open_run, run_checks
from audit.ledger import read_entries
from audit.schema import EXPLANATIONS_DIR, LEDGER_FILE, LedgerKind, client_file, explanation_file
from fedskill.config import config_from_dict
from fedskill.explain.curves import training_curves
from fedskill.explain.site import load_site
from fedskill.run_dir import prepare_run_dir
from fedskill.train import train

ROOT = Path(__file__).resolve().parents[2]
EXPLANATIONS = client_file(0, EXPLANATIONS_DIR)  # client 0's explanations folder, in the run
PART_TITLES = ("1. Representation space", "2. Prototypes", "3. Trajectory", "4. Prototype usage", "5. Training curves")
# Grid-world: the representation space, the heat maps, the map, the trajectory, usage, the curves.
GRIDWORLD_FIGURES = 6

# The smallest federation that trains (`_tiny` of test_cli_lifecycle.py), for two rounds.
TINY = {
    "data": {"n_trajectories": 120},
    "model": {"prototypes": 4},
    "federation": {"clients": 3, "rounds": 2, "local_epochs": 1, "batch_size": 64, "clusters": 4},
}


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A finished tiny run; tests explain copies of it."""
    config = config_from_dict(TINY)
    run = prepare_run_dir(config, tmp_path_factory.mktemp("explain") / "run")
    train(config, run, progress=False)
    return run


@pytest.fixture
def run(trained, tmp_path) -> Path:
    return Path(shutil.copytree(trained, tmp_path / "run"))


def _tree(top: Path) -> dict[str, str]:
    """Every path under ``top``: a file's hash, a link's target, "dir" for a folder."""
    return {
        str(path.relative_to(top)): (
            f"link to {os.readlink(path)}"
            if path.is_symlink()
            else "dir"
            if path.is_dir()
            else hashlib.sha256(path.read_bytes()).hexdigest()
        )
        for path in sorted(top.rglob("*"))
    }


def _hashes(top: Path) -> dict[str, str]:
    return {
        str(path.relative_to(top)): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(top.rglob("*"))
        if path.is_file()
    }


class _Page(HTMLParser):
    """The headings and the embedded images of a page."""

    def __init__(self) -> None:
        super().__init__()
        self.headings: list[tuple[str, str]] = []
        self.images: list[str] = []
        self._in: str | None = None

    def handle_starttag(self, tag, attrs):
        if tag in ("h1", "h2"):
            self._in = tag
            self.headings.append((tag, ""))
        if tag == "img":
            self.images.append(dict(attrs)["src"])

    def handle_endtag(self, tag):
        if tag == self._in:
            self._in = None

    def handle_data(self, data):
        if self._in:
            tag, text = self.headings[-1]
            self.headings[-1] = (tag, text + data)


def _decoded(png: bytes) -> np.ndarray:
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    image = matplotlib.image.imread(io.BytesIO(png), format="png")
    assert image.ndim == 3 and min(image.shape[:2]) > 100
    assert image[..., :3].std() > 0.05  # not a blank canvas
    return image


@pytest.mark.slow
def test_the_page_has_the_five_parts_and_its_images_decode(run, run_cli):
    before = _hashes(run)
    result = run_cli("explain", run, "--client", 1)
    assert result.returncode == 0, result.stderr
    page_path = run / explanation_file(1, 1, ".html")
    assert result.stdout.startswith(f"explanation of client 1 written to {page_path}")
    page = _Page()
    page.feed(page_path.read_text())
    assert page.headings[0][0] == "h1" and "client 1" in page.headings[0][1]
    titles = [text for tag, text in page.headings if tag == "h2"]
    assert [title[: len(part)] for title, part in zip(titles, PART_TITLES)] == list(PART_TITLES)
    assert len(page.images) == GRIDWORLD_FIGURES
    for source in page.images:
        prefix, data = source.split(",", 1)
        assert prefix == "data:image/png;base64"
        _decoded(base64.b64decode(data))

    # Written: the page and its data under the client's directory, and one ledger entry.
    after = _hashes(run)
    added = set(after) - set(before)
    assert added == {explanation_file(1, 1, ".html"), explanation_file(1, 1, ".npz")}
    assert [name for name in before if before[name] != after[name]] == [LEDGER_FILE]
    entry = list(read_entries(run / LEDGER_FILE))[-1]
    assert entry["kind"] == LedgerKind.EXPLANATION and entry["client"] == 1
    assert entry["parts"] == ["representation space", "prototypes", "trajectory", "usage", "training curves"]
    assert entry["file"] == explanation_file(1, 1, ".npz") and entry["output"] == explanation_file(1, 1, ".html")
    # The page names the trajectory the default rule chose from the site's data; the ledger does not.
    assert entry["format"] == "html" and entry["trajectory"] is None and titles[2].startswith("3. Trajectory ")
    # Every check passes with the entry after run_end, the data searched for in the server's view.
    results = run_checks(open_run(run))
    assert all(r.passed for r in results), [r.verdict.reason for r in results if not r.passed]
    projection = next(r for r in results if r.name == "projection")
    assert "vectors of 1 explanations absent from" in projection.verdict.reason

    with np.load(run / entry["file"]) as data:
        windows, representations = data["segment_windows"], data["representations"]
    site = load_site(run, 1)
    assert windows.shape[1:] == site.train_windows.shape[1:]
    assert representations.shape[1] == site.train_representations.shape[1]
    # The representation space draws every training segment of this tiny site.
    assert len(representations) >= len(site.train_representations)


@pytest.mark.slow
def test_png_format_writes_the_figures_to_out_and_numbers_explanations(run, run_cli):
    out = run / EXPLANATIONS / "figures"
    result = run_cli("explain", run, "--client", 0, "--format", "png", "--out", out, "--trajectory", 5)
    assert result.returncode == 0, result.stderr
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == GRIDWORLD_FIGURES and pngs[0].name.startswith("1-t-sne-and-pca")
    for path in pngs:
        _decoded(path.read_bytes())
    assert run_cli("explain", run, "--client", 0).returncode == 0  # the next one is number 2
    entries = [e for e in read_entries(run / LEDGER_FILE) if e["kind"] == LedgerKind.EXPLANATION]
    assert [(e["format"], e["file"], e["trajectory"]) for e in entries][0] == (
        "png",
        explanation_file(0, 1, ".npz"),
        5,
    )
    assert entries[0]["output"] == f"{EXPLANATIONS}/figures" and entries[1]["file"] == explanation_file(0, 2, ".npz")


@pytest.mark.slow
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--client", "3"), "error: --client 3: the run has clients 0 to 2"),
        (("--client", "0", "--trajectory", "99999"), "error: client 0 has no trajectory 99999 (its test trajectories"),
        (("--client", "0", "--out", "{run}/server_view/page.html"), "error: --out {run}/server_view/page.html lies in"),
        (("--client", "0", "--out", "{run}/clients/2/page.html"), "error: --out {run}/clients/2/page.html lies in"),
        # Anywhere but the client's own explanations folder: the ledger, the server's files,
        # the client's other files, outside the run, or out of the folder by "..".
        (("--client", "0", "--out", "{run}/ledger.jsonl"), "error: --out {run}/ledger.jsonl lies in {run}, outside"),
        (("--client", "0", "--out", "{run}/checkpoints/x.html"), "error: --out {run}/checkpoints/x.html lies in"),
        (("--client", "0", "--out", "{run}/clients/0/projection.npz"), "error: --out {run}/clients/0/projection.npz"),
        (("--client", "0", "--out", "{run}/../page.html"), "error: --out {run}/../page.html lies in"),
        (
            ("--client", "0", "--out", "{run}/clients/0/explanations/../../../ledger.jsonl"),
            "error: --out {run}/clients/0/explanations/../../../ledger.jsonl lies in {run}, outside",
        ),
        (("--client", "0", "--format", "png", "--out", "{run}/checkpoints/f"), "error: --out {run}/checkpoints/f"),
        # In the folder, but not a page or a folder of its own: the folder itself, or the data's name.
        (
            ("--client", "0", "--format", "png", "--out", "{run}/clients/0/explanations"),
            "error: --out {run}/clients/0/explanations is client 0's explanations folder itself",
        ),
        (
            ("--client", "0", "--out", "{run}/clients/0/explanations/0001.npz"),
            "error: --out {run}/clients/0/explanations/0001.npz: an .npz there",
        ),
    ],
)
def test_a_refusal_is_one_line_with_exit_code_2_and_writes_nothing(run, run_cli, args, message):
    # The run's parent too: an --out outside the run writes nothing there either.
    before, ledger = _tree(run.parent), (run / LEDGER_FILE).read_bytes()
    result = run_cli("explain", run, *(arg.format(run=run) for arg in args))
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.startswith(message.format(run=run)) and result.stderr.count("\n") == 1
    assert _tree(run.parent) == before and (run / LEDGER_FILE).read_bytes() == ledger


@pytest.mark.slow
@pytest.mark.parametrize("link", ["page", "folder"])
def test_a_link_out_of_the_explanations_folder_is_refused(run, run_cli, link):
    """A page that is a link to the ledger, or an explanations folder that is a link into
    the server's checkpoints: refused after resolving the link, nothing written through it."""
    folder = run / EXPLANATIONS
    if link == "page":
        folder.mkdir()
        (folder / "page.html").symlink_to(Path("..", "..", "..", LEDGER_FILE))
        args: tuple[object, ...] = ("--out", folder / "page.html")
        message = f"error: --out {folder / 'page.html'} lies in {run.resolve()}, outside"
    else:
        folder.symlink_to(Path("..", "..", "checkpoints"), target_is_directory=True)
        args = ()
        message = f"error: client 0's explanations folder {folder} is a link to {(run / 'checkpoints').resolve()}"
    before, ledger = _tree(run.parent), (run / LEDGER_FILE).read_bytes()
    result = run_cli("explain", run, "--client", 0, *args)
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.startswith(message) and result.stderr.count("\n") == 1
    assert _tree(run.parent) == before and (run / LEDGER_FILE).read_bytes() == ledger


@pytest.mark.slow
def test_an_out_under_a_file_is_refused(run, run_cli):
    folder = run / EXPLANATIONS
    folder.mkdir()
    (folder / "notes.txt").write_text("the site's own notes")
    before = _tree(run.parent)
    result = run_cli("explain", run, "--client", 0, "--out", folder / "notes.txt" / "page.html")
    assert (result.returncode, result.stdout) == (2, "")
    assert (
        result.stderr
        == f"error: --out {folder / 'notes.txt' / 'page.html'} lies under {folder / 'notes.txt'}, which is a file\n"
    )
    assert _tree(run.parent) == before


@pytest.mark.slow
def test_the_ledger_records_a_given_trajectory_and_never_the_one_the_data_chose(run, run_cli):
    """The default trajectory is picked from the site's data: its id stays off the ledger,
    which says only that the default rule chose it; an id given with --trajectory is the
    user's choice and is recorded."""
    assert run_cli("explain", run, "--client", 2).returncode == 0
    page = _Page()
    page.feed((run / explanation_file(2, 1, ".html")).read_text())
    titles = [text for tag, text in page.headings if tag == "h2"]
    chosen = int(titles[2].split()[2])  # "3. Trajectory N": the one the rule chose
    assert run_cli("explain", run, "--client", 2, "--trajectory", chosen).returncode == 0
    entries = [e for e in read_entries(run / LEDGER_FILE) if e["kind"] == LedgerKind.EXPLANATION]
    assert [e["trajectory"] for e in entries] == [None, chosen]


def test_a_directory_that_is_not_a_run_is_refused(run_cli, tmp_path):
    result = run_cli("explain", tmp_path, "--client", "0")
    assert (result.returncode, result.stderr) == (2, f"error: {tmp_path} is not a run directory (no config.yaml)\n")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_an_unfinished_run_is_refused(run, run_cli):
    lines = (run / LEDGER_FILE).read_bytes().splitlines(keepends=True)
    (run / LEDGER_FILE).write_bytes(b"".join(line for line in lines if b'"run_end"' not in line))
    result = run_cli("explain", run, "--client", "0")
    assert result.returncode == 2
    assert result.stderr == f"error: {run} holds a run that has not finished; explain it once training has ended\n"


@pytest.mark.slow
def test_the_executable_refuses_a_directory_that_is_not_a_run(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "fedskill.cli", "explain", str(tmp_path), "--client", "0"],
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert (result.returncode, result.stderr) == (2, f"error: {tmp_path} is not a run directory (no config.yaml)\n")


@pytest.mark.slow
def test_a_dp_runs_curves_carry_the_epsilon_of_its_ledger(small_dp_run):
    _config, run_dir, metrics = small_dp_run
    curves = training_curves(load_site(run_dir, 2))
    spent = [
        (e["round"], e["epsilon"])
        for e in read_entries(run_dir / LEDGER_FILE)
        if e["kind"] == LedgerKind.DP_ROUND and e["client"] == 2
    ]
    assert curves.epsilon == spent and len(spent) == 3
    assert curves.epsilon[-1][1] == pytest.approx(metrics["privacy"]["2"]["epsilon"])
    assert [p.round for p in curves.points] == [1, 2, 3]
    assert all(np.isfinite(list(p.loss.values())).all() for p in curves.points)
    assert curves.target_epsilon == 4.0
