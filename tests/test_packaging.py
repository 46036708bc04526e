"""The wheel built from the repository holds everything an installed ``fedskill-secure`` runs:
every module of ``fedskill/``, ``privacy/`` and ``audit/``, and the ``pyproject.toml`` of each
Flower app directory under ``fedskill/deploy/`` (``flwr run`` is given the directory, and
builds the app from that file; ``train --engine flower`` fails without it).

The wheel is built with the venv's pip from a copy of the tree (so that no ``build/`` is left
in the repository, nor a stale one read), without build isolation where setuptools is
installed (no download), with it otherwise.
"""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fedskill", "privacy", "audit")
BUILD_INPUTS = ("pyproject.toml", "README.md", *PACKAGES)  # what pyproject.toml reads to build the wheel


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[Path, set[str]]:
    """(the copy of the tree the wheel was built from, the names of the wheel's files)."""
    source = tmp_path_factory.mktemp("source")
    for name in BUILD_INPUTS:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        else:
            shutil.copy2(ROOT / name, source / name)
    out = tmp_path_factory.mktemp("wheel")
    isolation = [] if importlib.util.find_spec("setuptools") is None else ["--no-build-isolation"]
    command = [sys.executable, "-m", "pip", "wheel", str(source), "--no-deps", *isolation, "-w", str(out), "-q"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"{' '.join(command)} failed:\n{result.stdout}\n{result.stderr}"
    (wheel,) = out.glob("fedskill_secure-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        return source, set(archive.namelist())


def _files(source: Path, pattern: str, *packages: str) -> list[str]:
    return sorted(
        path.relative_to(source).as_posix()
        for package in packages
        for path in (source / package).glob(pattern)
        if "__pycache__" not in path.parts
    )


def test_the_wheel_has_every_flower_apps_pyproject(built):
    source, in_wheel = built
    apps = _files(source, "deploy/*/pyproject.toml", "fedskill")
    assert "fedskill/deploy/train_app_dir/pyproject.toml" in apps, "the scan would miss the training app"
    assert [app for app in apps if app not in in_wheel] == []


def test_the_wheel_has_every_module(built):
    source, in_wheel = built
    modules = _files(source, "**/*.py", *PACKAGES)
    assert len(modules) > 50, "the scan found almost no modules: it would be vacuous"
    assert [module for module in modules if module not in in_wheel] == []
