"""What makes a directory a run, and the run's files as the audit reads them.

A run directory is a directory holding its configuration or its ledger (``audit.schema``
names every file): training writes the first before anything else and the second from its
first privacy-relevant step. Anything else is not a run (``fedskill-secure audit`` exits
with code 2). A run whose ledger is missing is still a run: its chain check fails, which
is the honest answer for a run whose claims cannot be read. The layout: ``docs/audit.md``.
"""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .findings import AuditDataError, Finding
from .ledger import LedgerEntry, LedgerScan, scan_ledger
from .schema import CONFIG_FILE, DEFAULT_MODEL_KIND, LEDGER_FILE, MODEL_KINDS_WITH_PROTOTYPES, LedgerKind
from .server_view import ServerViewFiles, load_server_view

PROJECTION_ARRAYS = ("prototypes", "segment_index", "segment_windows", "representations")


class NotARunDir(ValueError):
    """The path is not a run directory; the CLI prints this and exits with code 2."""


@dataclass(frozen=True)
class Run:
    """A run directory, read once: the ledger's lines and the server's view."""

    path: Path
    ledger: LedgerScan
    server_view: ServerViewFiles

    @property
    def has_ledger(self) -> bool:
        return (self.path / LEDGER_FILE).is_file()

    def entries(self, *kinds: LedgerKind) -> list[LedgerEntry]:
        """Readable ledger entries of these kinds (all kinds if none given), in file order."""
        return [line for line in self.ledger.entries if not kinds or line.kind in kinds]

    @property
    def run_start(self) -> LedgerEntry | None:
        starts = self.entries(LedgerKind.RUN_START)
        return starts[0] if starts else None

    @property
    def privacy(self) -> dict[str, Any]:
        """run_start's ``privacy`` block ({} if absent); its ``unit`` is null in a non-DP run."""
        start = self.run_start
        privacy = start.entry.get("privacy") if start else None
        return privacy if isinstance(privacy, dict) else {}

    @property
    def model_kind(self) -> str:
        """run_start's ``config.model.kind``; ``DEFAULT_MODEL_KIND`` when the configuration
        names none (it predates the key) or there is no readable run_start (check 1 fails)."""
        start = self.run_start
        config = start.entry.get("config") if start else None
        model = config.get("model") if isinstance(config, dict) else None
        kind = model.get("kind") if isinstance(model, dict) else None
        return kind if isinstance(kind, str) else DEFAULT_MODEL_KIND

    @property
    def has_prototypes(self) -> bool:
        """Whether the run's model has prototypes, and so a projection per client."""
        return self.model_kind in MODEL_KINDS_WITH_PROTOTYPES

    @property
    def is_private(self) -> bool:
        return self.privacy.get("unit") is not None

    def client_file(self, relative: str, where: str) -> Path:
        """A path named in the ledger, refused if it leaves the run directory."""
        path = (self.path / relative).resolve()
        if not path.is_relative_to(self.path.resolve()):
            raise AuditDataError(Finding(where, f"file {relative!r} lies outside the run directory"))
        return path


def open_run(path: str | Path) -> Run:
    path = Path(path)
    if not path.is_dir():
        raise NotARunDir(f"{path} is not a directory")
    if not ((path / CONFIG_FILE).is_file() or (path / LEDGER_FILE).is_file()):
        raise NotARunDir(f"{path} is not a run directory (no {CONFIG_FILE} or {LEDGER_FILE})")
    return Run(path, scan_ledger(path / LEDGER_FILE), load_server_view(path))


def included(round_line: LedgerEntry) -> list[int]:
    """Clients whose uploads are in a round entry's released aggregate (none if skipped)."""
    return [] if round_line.entry.get("skipped") else list(round_line.entry.get("included") or [])


def load_arrays(path: Path, where: str, names: Sequence[str], kind: str) -> dict[str, np.ndarray]:
    """A client's ``kind`` outputs (an .npz holding ``names``); pickle is refused because the
    file is data, not code."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: np.asarray(archive[name]) for name in archive.files}
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise AuditDataError(Finding(where, f"cannot read {kind} outputs ({err})")) from None
    missing = [name for name in names if name not in arrays]
    if missing:
        raise AuditDataError(Finding(where, f"{kind} file lacks {', '.join(missing)}"))
    return arrays


def load_projection(path: Path, where: str) -> dict[str, np.ndarray]:
    """A client's projection outputs (``PROJECTION_ARRAYS``)."""
    return load_arrays(path, where, PROJECTION_ARRAYS, "projection")
