"""run_start's software provenance: the installed version, and the git commit only when
the package was imported from a git checkout."""

import importlib.metadata
import shutil
import subprocess
from pathlib import Path

import fedskill
from fedskill import provenance


def _git(*args: str, cwd: Path) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()


def test_the_commit_is_the_checkouts_head():
    package = Path(fedskill.__file__).resolve().parent
    assert provenance.git_commit() == _git("rev-parse", "HEAD", cwd=package)


def test_no_commit_outside_a_checkout(tmp_path, monkeypatch):
    copy = tmp_path / "fedskill"
    copy.mkdir()
    monkeypatch.setattr(provenance, "__file__", str(shutil.copy(provenance.__file__, copy)))
    assert provenance.git_commit() is None


def test_no_commit_for_a_copy_installed_inside_another_checkout(tmp_path, monkeypatch):
    """A venv inside some repository: that repository's HEAD is not the code that ran."""
    _git("init", "-q", cwd=tmp_path)
    _git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty", "-m", "x", cwd=tmp_path)
    installed = tmp_path / "venv" / "site-packages" / "fedskill"
    installed.mkdir(parents=True)
    monkeypatch.setattr(provenance, "__file__", str(shutil.copy(provenance.__file__, installed)))
    assert provenance.git_commit() is None


def test_the_version_is_the_installed_distributions_or_none(monkeypatch):
    assert provenance.software_version() == importlib.metadata.version("fedskill-secure")
    monkeypatch.setattr(provenance, "DISTRIBUTION", "fedskill-secure-not-installed")
    assert provenance.software_version() is None
