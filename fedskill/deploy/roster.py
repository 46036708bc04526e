"""The roster: every site's name and Ed25519 public key, in client-id order.

The coordinator builds it from the sites' public entries (each site's ``public.json``,
received by a channel it trusts) and sends it to every site. Its file is JSON, a list of
``{"name", "public_key", "fingerprint"}`` objects: ``public_key`` is the raw 32-byte key
in hex, ``fingerprint`` the SHA-256 fingerprint people compare
(:func:`privacy.secagg.crypto.fingerprint`). Entry i is client id i.

A roster is checked whenever one is made or read (:func:`check_roster`): no two sites share
a name or a key, and every fingerprint is its key's. A site then checks that the roster
lists its own key under its own name (:func:`position_of`). Nothing here reads a private key.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from privacy.secagg import crypto
from privacy.secagg.constants import KEY_BYTES

ENTRY_FIELDS = ("name", "public_key", "fingerprint")
# A site's name: what people see in rosters and messages, and safe in a file name.
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
NAME_RULE = "1 to 64 letters, digits, '.', '_' or '-', starting with a letter or digit"


class RosterError(ValueError):
    """A roster or public entry that cannot be trusted or read; the CLI prints it and exits with code 2."""


@dataclass(frozen=True)
class RosterEntry:
    """One site as the others know it: its name and its long-term public key."""

    name: str
    public_key: bytes  # raw Ed25519, KEY_BYTES long

    @property
    def fingerprint(self) -> str:
        return crypto.fingerprint(self.public_key)

    def to_json(self) -> dict[str, str]:
        return {"name": self.name, "public_key": self.public_key.hex(), "fingerprint": self.fingerprint}

    @classmethod
    def from_json(cls, value: Any, where: str) -> RosterEntry:
        """Parse one entry; ``where`` names it in errors (a file, or a file and an index)."""
        if not isinstance(value, dict) or sorted(value) != sorted(ENTRY_FIELDS):
            raise RosterError(f"{where}: expected an object with exactly the fields {', '.join(ENTRY_FIELDS)}")
        if not all(isinstance(value[field], str) for field in ENTRY_FIELDS):
            raise RosterError(f"{where}: {', '.join(ENTRY_FIELDS)} must be strings")
        try:
            public_key = bytes.fromhex(value["public_key"])
        except ValueError:
            raise RosterError(f"{where}: public_key is not hex") from None
        if len(public_key) != KEY_BYTES:
            raise RosterError(f"{where}: public_key must be {KEY_BYTES} bytes ({2 * KEY_BYTES} hex digits)")
        if not NAME_PATTERN.fullmatch(value["name"]):
            raise RosterError(f"{where}: name {value['name']!r} is not {NAME_RULE}")
        entry = cls(value["name"], public_key)
        if value["fingerprint"] != entry.fingerprint:
            raise RosterError(f"{where}: the fingerprint is not its public key's ({entry.fingerprint})")
        return entry


@dataclass(frozen=True)
class Roster:
    """The checked list of sites; build one with :func:`check_roster`."""

    entries: tuple[RosterEntry, ...]

    def public_keys(self) -> dict[int, bytes]:
        """Client id -> public key: what ``SecureAggregator(public_keys=...)`` checks signatures against."""
        return {client: entry.public_key for client, entry in enumerate(self.entries)}


def check_roster(entries: Iterable[RosterEntry], where: str = "roster") -> Roster:
    """The roster of these entries, in this order; refuses none, or a repeated name or key."""
    listed = tuple(entries)
    if not listed:
        raise RosterError(f"{where}: lists no site")
    for field in ("name", "public_key"):
        first: dict[object, int] = {}  # value -> the first entry that has it
        for client, entry in enumerate(listed):
            earlier = first.setdefault(getattr(entry, field), client)
            if earlier == client:
                continue
            if field == "name":
                raise RosterError(f"{where}: entries {earlier} and {client} are both named {entry.name!r}")
            raise RosterError(
                f"{where}: entries {earlier} ({listed[earlier].name!r}) and {client} ({entry.name!r})"
                f" have the same public key (fingerprint {entry.fingerprint})"
            )
    return Roster(listed)


def position_of(roster: Roster, me: RosterEntry, where: str = "roster") -> int:
    """This site's client id in ``roster``; refuses a roster that lacks its key, or names it otherwise."""
    for client, entry in enumerate(roster.entries):
        if entry.public_key == me.public_key:
            if entry.name != me.name:
                raise RosterError(f"{where}: lists this site's key under the name {entry.name!r}, not {me.name!r}")
            return client
    raise RosterError(f"{where}: does not list this site's key (fingerprint {me.fingerprint}); do not use it")


def read_json(path: Path, what: str) -> Any:
    """The parsed JSON of ``path``; a missing or malformed file is a one-line :class:`RosterError`."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RosterError(f"{path}: no such {what}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RosterError(f"{path}: not a readable JSON {what} ({err})") from None


def read_entry(path: Path) -> RosterEntry:
    """A site's public entry (its ``public.json``)."""
    return RosterEntry.from_json(read_json(path, "public entry"), str(path))


def read_roster(path: Path) -> Roster:
    """A roster file, checked (:func:`check_roster`)."""
    listed = read_json(path, "roster")
    if not isinstance(listed, list):
        raise RosterError(f"{path}: a roster is a JSON list of entries")
    entries = (RosterEntry.from_json(value, f"{path}: entry {i}") for i, value in enumerate(listed))
    return check_roster(entries, str(path))


def build_roster(entry_files: Iterable[Path]) -> Roster:
    """The roster of these sites' public entries, in this order (entry i is client id i)."""
    return check_roster((read_entry(path) for path in entry_files), "the entries given")


def write_roster(roster: Roster, path: Path) -> None:
    """Write the roster to ``path``, which must not exist yet (a roster is never silently replaced)."""
    text = json.dumps([entry.to_json() for entry in roster.entries], indent=2) + "\n"
    try:
        with path.open("x", encoding="utf-8") as out:
            out.write(text)
    except FileExistsError:
        raise RosterError(f"{path} already exists; choose another --out or remove it") from None
    except OSError as err:
        raise RosterError(f"cannot write {path}: {err.strerror or err}") from None
