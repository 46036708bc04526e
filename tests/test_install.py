"""The Makefile's checks before it creates .venv: the interpreter must be Python 3.11 or newer,
and its venv module must work (Debian and Ubuntu ship it separately, in python3-venv).

Each test runs the real Makefile in a scratch directory with ``PYTHON=`` pointing at a stub
interpreter, so nothing is installed and no network is used.
"""

import shutil
import stat
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")

# The Debian/Ubuntu message of a venv created without python3-venv (ensurepip is missing).
DEBIAN_VENV_ERROR = """The virtual environment was not created successfully because ensurepip is not
available.  On Debian/Ubuntu systems, you need to install the python3-venv
package using the following command.

    apt install python3.11-venv
"""


def stub_python(directory: Path, version: str, venv_works: bool) -> Path:
    """A shell script that answers the Makefile's version query with ``version`` and, for
    ``-m venv DIR``, either makes DIR/bin/pip or fails the way Debian does without python3-venv
    (it leaves DIR/bin/python behind and exits 1)."""
    venv = 'mkdir -p "$3/bin" && touch "$3/bin/pip" && chmod +x "$3/bin/pip"'
    if not venv_works:
        venv = f'mkdir -p "$3/bin" && touch "$3/bin/python"; cat >&2 <<"EOF"\n{DEBIAN_VENV_ERROR}EOF\nexit 1'
    script = directory / "python-stub"
    script.write_text(
        "#!/bin/sh\n"
        'case "$1 $2" in\n'
        f'  "-c "*version_info*) echo {version} ;;\n'
        f'  "-m venv") {venv} ;;\n'
        '  *) echo "stub: unexpected arguments: $*" >&2; exit 3 ;;\n'
        "esac\n"
    )
    script.chmod(script.stat().st_mode | stat.S_IXUSR)
    return script


def run_make(tmp_path: Path, python: Path | str, target: str = ".venv/bin/pip") -> subprocess.CompletedProcess[str]:
    """The project's Makefile in a scratch copy of the tree's top level (no .venv)."""
    work = tmp_path / "clone"
    work.mkdir()
    shutil.copy(ROOT / "Makefile", work / "Makefile")
    shutil.copy(ROOT / "pyproject.toml", work / "pyproject.toml")
    shutil.copytree(ROOT / "requirements", work / "requirements")
    return subprocess.run(
        ["make", "--no-print-directory", target, f"PYTHON={python}"],
        cwd=work,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_python_older_than_3_11_is_refused_with_one_line_naming_the_fix(tmp_path: Path) -> None:
    result = run_make(tmp_path, stub_python(tmp_path, "3.10", venv_works=True), target="train")
    assert result.returncode != 0
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.stderr
    assert "is Python 3.10" in errors[0]
    assert "needs Python 3.11 or newer" in errors[0]
    assert "make PYTHON=python3.11" in errors[0]
    assert not (tmp_path / "clone" / ".venv").exists()


def test_a_missing_python_is_refused_with_the_same_advice(tmp_path: Path) -> None:
    result = run_make(tmp_path, tmp_path / "no-such-python")
    assert result.returncode != 0
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.stderr
    assert "is not a working Python; fedskill-secure needs Python 3.11 or newer" in errors[0]
    assert "make PYTHON=python3.11" in errors[0]


def test_a_broken_venv_module_is_refused_with_the_package_to_install(tmp_path: Path) -> None:
    result = run_make(tmp_path, stub_python(tmp_path, "3.11", venv_works=False), target="train")
    assert result.returncode != 0
    assert "ensurepip is not" in result.stderr  # the interpreter's own message is shown
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.stderr
    assert "-m venv' failed" in errors[0]
    assert "apt install python3-venv" in errors[0]
    assert "python3.11-venv" in errors[0]
    # The half-made environment is removed, so that the next attempt starts afresh.
    assert not (tmp_path / "clone" / ".venv").exists()


def test_a_supported_python_creates_the_venv_and_says_so(tmp_path: Path) -> None:
    result = run_make(tmp_path, stub_python(tmp_path, "3.12", venv_works=True))
    assert result.returncode == 0, result.stderr
    assert "==> creating .venv with" in result.stdout
    assert (tmp_path / "clone" / ".venv" / "bin" / "pip").exists()


def test_each_install_step_is_announced_and_torch_can_come_from_the_cpu_index() -> None:
    dry = subprocess.run(
        ["make", "-n", "-B", ".venv/.installed", "TORCH_INDEX=https://download.pytorch.org/whl/cpu"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert dry.returncode == 0, dry.stderr
    lines = dry.stdout.splitlines()
    steps = (
        "[1/4] upgrading pip",
        "[2/4] installing torch",
        "[3/4] installing fedskill-secure",
        "[4/4] installing the sepsis",
    )
    for step in steps:
        assert any(step in line and "about" in line for line in lines), step
    torch = [line for line in lines if "pip install" in line and '"torch>=2.3,<2.14"' in line]
    assert len(torch) == 1 and "--index-url https://download.pytorch.org/whl/cpu" in torch[0]
    assert not any("--quiet" in line for line in lines)
    # The sepsis wheel comes without its dependencies (gym), pinned by hash.
    assert any("--no-deps -r requirements/sepsis.txt" in line for line in lines)
