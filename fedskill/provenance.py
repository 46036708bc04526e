"""Which code ran: the installed distribution's version and the git commit, for run_start records."""

from __future__ import annotations

import importlib.metadata
import subprocess
from pathlib import Path

DISTRIBUTION = "fedskill-secure"


def software_version() -> str | None:
    """The installed distribution's version, or None when the code runs uninstalled."""
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        return None


def git_commit() -> str | None:
    """HEAD of the git checkout this package was imported from, or None when it was not
    imported from one (an installed copy, or no git)."""
    source_root = Path(__file__).resolve().parent.parent
    try:
        # An installed copy may sit inside some other repository (a venv in a checkout):
        # only a checkout whose top level holds this package describes the code that ran.
        top, head = subprocess.run(
            ["git", "rev-parse", "--show-toplevel", "HEAD"],
            cwd=source_root,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.split()
    except (OSError, subprocess.SubprocessError, ValueError):
        return None
    return head if Path(top).resolve() == source_root else None
