"""A site directory: one site's long-term identity, made and kept at the site.

``fedskill-secure site init`` creates it (:func:`init_site`). It holds

- ``identity.pem`` (:data:`IDENTITY_FILE`): the site's Ed25519 private key, unencrypted
  PKCS#8 PEM (:func:`privacy.secagg.crypto.identity_to_pem`), mode 0600 in a directory of
  mode 0700. It never leaves the site and is never printed.
- ``site.json`` (:data:`SITE_FILE`): the site's own record (:class:`SiteRecord`): its name,
  its data path as given, its public key and fingerprint, when it was made, by which
  version of this software.
- ``public.json`` (:data:`PUBLIC_FILE`): the site's roster entry (name, public key,
  fingerprint), the one file the site sends to the coordinator
  (:mod:`fedskill.deploy.roster`).

:func:`load_site` reads it back and checks that the three agree.
"""

from __future__ import annotations

import json
import os
import stat
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from fedskill.deploy.roster import NAME_PATTERN, NAME_RULE, RosterEntry, read_entry, read_json
from fedskill.provenance import software_version
from privacy.secagg import crypto

IDENTITY_FILE = "identity.pem"
SITE_FILE = "site.json"
PUBLIC_FILE = "public.json"
SITE_DIR_MODE = 0o700
IDENTITY_FILE_MODE = 0o600  # owner read/write: refused on load if anyone else may read it


class SiteError(ValueError):
    """A site directory problem the user can fix; the CLI prints it and exits with code 2."""


@dataclass(frozen=True)
class SiteRecord:
    """``site.json``."""

    name: str
    data: str  # the data path as given to `site init`
    public_key: str  # hex of the raw Ed25519 public key
    fingerprint: str
    created: str  # ISO 8601, UTC
    software_version: str | None  # None when the code runs uninstalled


@dataclass(frozen=True)
class Site:
    """A loaded site directory: its record and its private identity key."""

    path: Path
    record: SiteRecord
    identity: Ed25519PrivateKey = field(repr=False)

    @property
    def entry(self) -> RosterEntry:
        """What the roster must list for this site."""
        return RosterEntry(self.record.name, crypto.public_bytes(self.identity))


def init_site(site_dir: Path, data: Path, name: str | None = None) -> Site:
    """Create a site directory with a fresh identity; refuses, writing nothing, an existing
    ``site_dir`` that holds anything but ``data``, a missing ``data`` path or a bad ``name``
    (default: the directory's name)."""
    name = site_dir.absolute().name if name is None else name
    if not NAME_PATTERN.fullmatch(name):
        raise SiteError(f"site name {name!r} is not {NAME_RULE}; choose one with --name")
    if not data.exists():
        raise SiteError(f"--data {data}: no such file or directory")
    if site_dir.exists() and not site_dir.is_dir():
        raise SiteError(f"--out {site_dir} exists and is not a directory")
    # The one entry a new site directory may already hold is its data (`data` inside it).
    if site_dir.is_dir() and any(entry.resolve() != data.resolve() for entry in site_dir.iterdir()):
        raise SiteError(f"--out {site_dir} exists and is not empty; a site directory is made once, in a new directory")
    identity = crypto.new_identity_key()
    entry = RosterEntry(name, crypto.public_bytes(identity))
    record = SiteRecord(
        name=name,
        data=str(data),
        public_key=entry.public_key.hex(),
        fingerprint=entry.fingerprint,
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        software_version=software_version(),
    )
    try:
        site_dir.mkdir(mode=SITE_DIR_MODE, parents=True, exist_ok=True)
        site_dir.chmod(SITE_DIR_MODE)  # an existing empty directory, or a umask that narrowed mkdir's mode
        _write_private(site_dir / IDENTITY_FILE, crypto.identity_to_pem(identity))
        (site_dir / SITE_FILE).write_text(json.dumps(asdict(record), indent=2) + "\n", encoding="utf-8")
        (site_dir / PUBLIC_FILE).write_text(json.dumps(entry.to_json(), indent=2) + "\n", encoding="utf-8")
    except OSError as err:
        raise SiteError(f"cannot write the site directory {site_dir}: {err.strerror or err}") from None
    return Site(site_dir, record, identity)


def load_site(site_dir: Path) -> Site:
    """Read a site directory back; refuses a key file others may read, or files that disagree."""
    key_file = site_dir / IDENTITY_FILE
    if not key_file.is_file():
        raise SiteError(f"{site_dir} is not a site directory: no {IDENTITY_FILE} (make one with `site init`)")
    mode = stat.S_IMODE(key_file.stat().st_mode)
    if mode & ~IDENTITY_FILE_MODE:
        raise SiteError(f"{key_file} may be read by others (mode {mode:04o}); make it {IDENTITY_FILE_MODE:04o}")
    try:
        identity = crypto.identity_from_pem(key_file.read_bytes())
    except ValueError as err:
        raise SiteError(f"{key_file}: {err}") from None
    stored = read_json(site_dir / SITE_FILE, "site record")
    try:
        record = SiteRecord(**stored)
    except TypeError:
        raise SiteError(f"{site_dir / SITE_FILE}: expected the fields {', '.join(SiteRecord.__dataclass_fields__)}")
    site = Site(site_dir, record, identity)
    if record.public_key != site.entry.public_key.hex():
        raise SiteError(f"{site_dir / SITE_FILE}: its public key is not {IDENTITY_FILE}'s")
    if read_entry(site_dir / PUBLIC_FILE) != site.entry:
        raise SiteError(f"{site_dir / PUBLIC_FILE}: its name or public key is not the site's")
    return site


def public_entry_file(path: Path) -> Path:
    """A site's public entry: ``path`` itself, or ``path/public.json`` for a site directory."""
    return path / PUBLIC_FILE if path.is_dir() else path


def _write_private(path: Path, content: bytes) -> None:
    """Create ``path`` readable by its owner only before a byte is written to it."""
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, IDENTITY_FILE_MODE)
    with os.fdopen(descriptor, "wb") as out:
        os.fchmod(descriptor, IDENTITY_FILE_MODE)  # the umask may only remove bits; this fixes them exactly
        out.write(content)
