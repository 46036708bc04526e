"""What makes a directory a run, and the run's files as the audit reads them.

A run directory is a directory holding its configuration or its ledger (``audit.schema``
names every file): training writes the first before anything else and the second from its
first privacy-relevant step. Anything else is not a run (``fedskill-secure audit`` exits
with code 2). A run whose ledger is missing is still a run: its chain check fails, which
is the honest answer for a run whose claims cannot be read. The layout: ``docs/audit.md``.

Every ledger and file belongs to a :class:`Party`. A simulation's directory is one party
that plays them all: one ledger holds the server's and every client's entries, and
``clients/<id>/`` each client's files. A deployed federation has two directories per audit:
the server's (its ledger, its view; no ``clients/``) and the audited site's (its ledger,
its files). A :class:`Run` is the server's party and the site's, the same one in a
simulation, so every check reads each kind of entry from whoever writes it, whatever the
layout.
"""

from __future__ import annotations

import dataclasses
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .findings import AuditDataError, Finding
from .ledger import LedgerEntry, LedgerScan, scan_ledger
from .schema import (
    CLIENTS_DIR,
    CONFIG_FILE,
    DEFAULT_MODEL_KIND,
    LEDGER_FILE,
    MODEL_KINDS_WITH_PROTOTYPES,
    PARTY_KINDS,
    SITE_CLIENT_KINDS,
    LedgerKind,
    PartyRole,
)
from .server_view import ServerViewFiles, load_server_view

PROJECTION_ARRAYS = ("prototypes", "segment_index", "segment_windows", "representations")


class NotARunDir(ValueError):
    """The path is not a run directory; the CLI prints this and exits with code 2."""


@dataclass(frozen=True)
class Party:
    """One party's directory, read once: its ledger's lines, and the files it names."""

    role: PartyRole
    path: Path
    ledger: LedgerScan
    # What every location in this party's findings starts with: "" when the audit reads one
    # directory (locations are relative to it), the directory when it reads two, so that a
    # finding says whose ledger or file it is.
    prefix: str

    def location(self, relative: str) -> str:
        """``relative`` (to this party's directory) as findings name it."""
        return self.prefix + relative

    @property
    def ledger_file(self) -> str:
        return self.location(LEDGER_FILE)

    @property
    def kinds(self) -> tuple[LedgerKind, ...]:
        """The kinds this party writes (``audit.schema.PARTY_KINDS``)."""
        return PARTY_KINDS[self.role]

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

    @property
    def clients(self) -> set[int]:
        """The client ids its entries name (``SITE_CLIENT_KINDS``): a site's own, which is its
        index in the roster; every client's in a simulation."""
        ids = (line.entry.get("client") for line in self.entries(*SITE_CLIENT_KINDS))
        return {client for client in ids if isinstance(client, int) and not isinstance(client, bool)}

    def file(self, relative: str, where: str) -> Path:
        """A path named in the ledger, refused if it leaves this party's directory."""
        path = (self.path / relative).resolve()
        if not path.is_relative_to(self.path.resolve()):
            raise AuditDataError(Finding(where, f"file {relative!r} lies outside the run directory"))
        return path


@dataclass(frozen=True)
class Run:
    """What one audit reads: the server's party and its view, and the audited site's party
    (the server's own in a simulation; None when a server's directory is audited alone)."""

    server: Party  # run_start, the rounds, the aggregation instances, and server_view/
    site: Party | None  # run_start, the self-test, the DP rounds, the projection and explanations
    server_view: ServerViewFiles

    @property
    def simulation(self) -> bool:
        return self.site is self.server

    @property
    def parties(self) -> tuple[Party, ...]:
        """Every distinct party read: one in a simulation or a server audited alone, else two."""
        return (self.server,) if self.site is None or self.simulation else (self.server, self.site)

    def audited_site(self) -> Party:
        """The site, for the checks that ``run_checks`` runs only when there is one."""
        if self.site is None:
            raise ValueError("this check reads a site's ledger, and the audit was given none")
        return self.site

    def covers(self, client: int) -> bool:
        """Whether the audited site speaks for ``client``: in a simulation for every client, in
        a deployed federation for its own (the server's entries list every client)."""
        return self.simulation or (self.site is not None and client in self.site.clients)

    def server_files(self) -> tuple[Path, ...]:
        """Every file only the server holds, searched byte for byte for a site's outputs
        (check 3). None in a simulation, where the run directory also holds every client's
        files (its server view is searched instead); every file under a deployed server's
        directory, since the server holds nothing else."""
        if self.simulation:
            return ()
        return tuple(path for path in sorted(self.server.path.rglob("*")) if path.is_file())


def open_run(path: str | Path, site: str | Path | None = None) -> Run:
    """A simulation's run directory, or a deployed server's directory (no ``clients/``)
    with, if given, the audited ``site``'s directory."""
    path = Path(path)
    if not path.is_dir():
        raise NotARunDir(f"{path} is not a directory")
    if not ((path / CONFIG_FILE).is_file() or (path / LEDGER_FILE).is_file()):
        raise NotARunDir(f"{path} is not a run directory (no {CONFIG_FILE} or {LEDGER_FILE})")
    if site is None:
        # Audited alone, a directory without clients/ is a deployed server's only if its
        # ledger holds no site's entry either: a run directory made by hand (the DP audit's)
        # may have its clients' entries without their directories. With --site it is the
        # server's, and a site's entry in its ledger is check 1's finding.
        alone = _party(PartyRole.SERVER, path, "")
        if (path / CLIENTS_DIR).is_dir() or any(line.kind in _SITE_ONLY_KINDS for line in alone.ledger.entries):
            run = dataclasses.replace(alone, role=PartyRole.SIMULATION)
            return Run(run, run, load_server_view(path))
        return Run(alone, None, load_server_view(path))
    if (path / CLIENTS_DIR).is_dir():
        raise NotARunDir(
            f"{path} is a simulation's run directory (it has {CLIENTS_DIR}/, every party's files in one): "
            "audit it without --site"
        )
    site = Path(site)
    if not site.is_dir():
        raise NotARunDir(f"--site {site} is not a directory")
    if not (site / LEDGER_FILE).is_file():
        raise NotARunDir(f"--site {site} is not a site's run directory (no {LEDGER_FILE})")
    server_prefix = f"{path}/"
    return Run(
        _party(PartyRole.SERVER, path, server_prefix),
        _party(PartyRole.SITE, site, f"{site}/"),
        load_server_view(path, server_prefix),
    )


_SITE_ONLY_KINDS = frozenset(PARTY_KINDS[PartyRole.SITE]) - frozenset(PARTY_KINDS[PartyRole.SERVER])


def _party(role: PartyRole, path: Path, prefix: str) -> Party:
    return Party(role, path, scan_ledger(path / LEDGER_FILE, prefix + LEDGER_FILE), prefix)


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
